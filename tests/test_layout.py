"""The named layouts at the stage cores' call boundary (services/common/layout.py): packing a message into a
record's buffer and back, and :class:`KernelStep` against the kernel called on records directly."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.layout import WireLayout, as_kernel_arg, new_record
from services.mu_sp import core as mu_sp
from services.state_ckf import core as state_ckf
from services.tire_force_rls import core as rls

WHEELS = ("fl", "fr", "rl", "rr")
LAYOUT = WireLayout([("t", 0), ("fx", 4), ("cov", 3), ("low_speed", 0), ("mu", 4)],
                    optional={"cov": 0.5, "mu": 1.0})


def _message():
    m = {"t": 1.5, "low_speed": 0.0, "cov": [1.0, 2.0, 3.0], "extra": 9.0}
    m.update({f"fx_{w}": 10.0 * (i + 1) for i, w in enumerate(WHEELS)})
    m.update({f"mu_{w}": 0.1 * (i + 1) for i, w in enumerate(WHEELS)})
    return m


def test_pack_writes_every_slot_in_the_records_order():
    buf = np.full(LAYOUT.width, np.nan)
    LAYOUT.pack_into(_message(), buf)
    rec = buf.view(LAYOUT.dtype)[0]
    assert rec["t"] == 1.5 and list(rec["fx"]) == [10.0, 20.0, 30.0, 40.0]
    assert list(rec["cov"]) == [1.0, 2.0, 3.0] and rec["low_speed"] == 0.0
    assert list(rec["mu"]) == [_message()[f"mu_{w}"] for w in WHEELS]
    assert rec["has_cov"] == 1.0 and rec["has_mu"] == 1.0
    assert LAYOUT.pack(_message()).tobytes() == buf.tobytes()


def test_missing_optional_fields_take_their_default_per_key_and_clear_the_flag():
    m = _message()
    del m["cov"], m["mu_fl"]
    rec = LAYOUT.pack(m)[0]
    assert list(rec["cov"]) == [0.5, 0.5, 0.5] and rec["has_cov"] == 0.0
    # the flag follows the group's first wheel; the other wheels keep their values
    assert rec["mu"][0] == 1.0 and rec["mu"][1] == 0.2 and rec["has_mu"] == 0.0
    m2 = _message()
    del m2["mu_rr"]
    rec2 = LAYOUT.pack(m2)[0]
    assert rec2["mu"][3] == 1.0 and rec2["has_mu"] == 1.0


def test_a_missing_required_field_raises_and_numbers_convert_as_numpy_does():
    m = _message()
    del m["fx_rl"]
    with pytest.raises(KeyError):
        LAYOUT.pack(m)
    m = _message()
    m.update(t=None, low_speed=True, fx_fl=3)       # numpy's float conversion: None -> nan, True -> 1
    rec = LAYOUT.pack(m)[0]
    assert math.isnan(rec["t"]) and rec["low_speed"] == 1.0 and rec["fx"][0] == 3.0
    m["cov"] = [1.0, 2.0]                            # a list of another length
    with pytest.raises(ValueError):
        LAYOUT.pack(m)


def test_unpack_gives_the_wire_keys_in_order_with_python_floats_and_lists():
    d = LAYOUT.unpack(LAYOUT.pack(_message()))
    assert list(d) == list(LAYOUT.names)
    assert d["cov"] == [1.0, 2.0, 3.0] and type(d["cov"]) is list and type(d["t"]) is float
    assert d["fx_rr"] == 40.0 and d["mu_fr"] == 0.2
    into = {"keep": 1}
    assert LAYOUT.unpack_buffer(np.frombuffer(LAYOUT.pack(_message()), np.float64), into) is into
    assert into["keep"] == 1 and into["t"] == 1.5


CORES = [
    (rls.make_tire_force_estimator, rls.rls_step, rls, {"t": 0.01, "steer": 0.02, "ax": -1.0, "ay": 0.5,
                                                        "yaw_rate": 0.05, **{f"omega_{w}": 40.0 for w in WHEELS},
                                                        **{f"torque_{w}": -50.0 for w in WHEELS}}),
    (state_ckf.make_state_filter, state_ckf.filter_step, state_ckf,
     {"t": 0.01, "steer": 0.02, "ax": -1.0, "ay": 0.5, "yaw_rate": 0.05, **{f"omega_{w}": 40.0 for w in WHEELS},
      **{f"fx_{w}": -300.0 for w in WHEELS}, **{f"mu_{w}": 0.8 for w in WHEELS}}),
    (mu_sp.make_friction_estimator, mu_sp.friction_step, mu_sp,
     {"t": 0.01, "vx": 12.0, "yaw_rate": 0.05, "ay": 0.5, **{f"slip_{w}": -0.03 for w in WHEELS},
      **{f"alpha_{w}": 0.01 for w in WHEELS}, **{f"fx_{w}": -900.0 for w in WHEELS},
      **{f"fz_{w}": 4000.0 for w in WHEELS}, **{f"fx_std_{w}": 30.0 for w in WHEELS}, "cov": [1e-3] * 9}),
]


@pytest.mark.parametrize("make,kernel,mod,inputs", CORES, ids=["rls", "state_ckf", "mu_sp"])
def test_core_step_equals_the_kernel_on_records_and_leaves_the_callers_state(make, kernel, mod, inputs):
    core = make()
    state = core.initial_state()
    ref = state.copy()
    for k in range(5):
        m = {**inputs, "t": inputs["t"] * (k + 1)}
        before = np.asarray(state).tobytes()
        new, out = core.step(state, m)
        assert np.asarray(state).tobytes() == before                       # the caller's state is kept
        assert new.dtype == mod.STATE and new.shape == (1,) and type(new) is type(state)
        # the reference: the kernel on records, as the state and a fresh output record
        rec_out = new_record(mod.OUTPUTS.dtype)
        kernel(core.params[0], as_kernel_arg(ref)[0], mod.INPUTS.pack(m)[0], rec_out[0])
        assert np.asarray(new).tobytes() == np.asarray(ref).tobytes()
        assert out == mod.OUTPUTS.unpack(rec_out) and list(out) == list(mod.OUTPUTS.names)
        new2, out2 = core.step(new, m)                                      # buffers held by the core are reused:
        assert out2 is not out and np.shares_memory(new2, new) is False     # nothing returned is shared
        state = new
