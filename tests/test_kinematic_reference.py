"""The state filter's kinematic reference (services/state_ckf/core.py, "Kinematic reference"): at a stop it
learns the accelerometer's offset, and four wheels that hold a steady slip together (TCS on ice) stay out of
the v_X measurement, which they pulled along without it."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.common.params import WHEELS, load_vehicle
from services.state_ckf import core as ckf

DT = 0.01                 # [s], 100 Hz
OFFSET = 0.08             # [m/s^2], the accelerometer's offset (1.6 x the shipped 1-sigma)
ACCEL = 0.8               # [m/s^2], the pull-away's acceleration (ice: mu 0.1 carries ~1 m/s^2)
SLIP = 0.12               # every wheel's slip while it pulls away (TCS holding 12 %)
REST = 1.0                # [s] at a stop before it


def _pull_away(duration=6.0, seed=3, dt=DT):
    """Sensor and force rows: REST s at a stop, then ACCEL with every wheel at SLIP; the truth v_X."""
    veh = load_vehicle()
    m, radius = veh.vehicle.mass, veh.vehicle.wheel_radius
    rng = np.random.default_rng(seed)
    rows, truth = [], []
    for k in range(int(round(duration / dt))):
        t = k * dt
        a = ACCEL if t >= REST else 0.0
        v = ACCEL * max(t - REST, 0.0)
        row = {"t": t, "ax": a + OFFSET + rng.normal(0.0, 0.08), "ay": rng.normal(0.0, 0.08),
               "yaw_rate": rng.normal(0.0, 0.005), "steer": 0.0}
        for w in WHEELS:
            row[f"omega_{w}"] = (1.0 + SLIP) * v / radius + rng.normal(0.0, 0.05)
            row[f"fx_{w}"] = m * a / 4.0
        rows.append(row)
        truth.append(v)
    return rows, np.array(truth)


def _run(rows, **overrides):
    filt = ckf.make_state_filter("asrckf", load_vehicle(), dataclasses.replace(ckf.StateFilterConfig(), **overrides))
    st = filt.initial_state()
    vx, bias, ref_rows = [], [], 0
    for row in rows:
        st, out = filt.step(st, row)
        vx.append(out["vx"])
        bias.append(float(st[0]["ref"][1]))
        ref_rows += int(st[0]["u"]["ref_row"])
    return np.array(vx), np.array(bias), ref_rows


def test_at_a_stop_the_reference_learns_the_accelerometers_offset():
    rows, _ = _pull_away(duration=REST)
    _, bias, _ = _run(rows)
    # 1 s of samples with 0.08 m/s^2 of noise each: the mean to ~0.01 (the prior at 0 +- 0.05 pulls a little)
    assert abs(bias[-1] - OFFSET) < 0.025, bias[-1]


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_standing_the_accelerometer_reads_its_bias_alone(dt):
    """At a stop a_X = b + noise (a zero-acceleration update beside v = 0): after REST s the bias is known to
    about the accelerometer's noise over the samples, sigma_a sqrt(tau_m / REST) (per sample R = sigma_a^2
    tau_m / T, so the same at 100 Hz and 1 kHz), not to the ~0.02 m/s^2 that v = 0 alone teaches in 1 s."""
    rows, _ = _pull_away(duration=REST, dt=dt)
    filt = ckf.make_state_filter("asrckf", load_vehicle())
    st = filt.initial_state()
    for row in rows:
        st, out = filt.step(st, row)
    config = ckf.StateFilterConfig()
    floor = config.accel_noise_std * np.sqrt(config.measurement_correlation_time / REST)       # 0.008
    assert out["ax_bias_std"] < 1.3 * floor, out["ax_bias_std"]
    assert abs(out["ax_bias"] - OFFSET) < 3.0 * floor, out["ax_bias"]


def test_four_wheels_at_a_steady_slip_do_not_carry_v_x_along():
    rows, truth = _pull_away()
    vx, _, ref_rows = _run(rows)
    vx_off, _, ref_rows_off = _run(rows, wheel_drift_gate=0.0)
    end = truth[-1]                                    # 4 m/s; the wheels read 12 % more (0.48 m/s)
    assert abs(vx_off[-1] - end) > 0.3, vx_off[-1]     # without the reference the filter follows them
    assert abs(vx[-1] - end) < 0.1, vx[-1]             # with it, v_X is the integrated acceleration
    assert ref_rows > 0 and ref_rows_off == 0          # no wheel in z_4: the reference was measured instead


def test_on_the_reference_alone_v_x_is_as_uncertain_as_the_reference():
    """The reference's row, per sample, takes its samples as independent, but its error is one slow drift:
    the state message's P_vx is not below the reference's own P_k while v_X rests on it."""
    rows, truth = _pull_away()
    filt = ckf.make_state_filter("asrckf", load_vehicle())
    st = filt.initial_state()
    on_ref = 0
    for k, row in enumerate(rows):
        st, out = filt.step(st, row)
        if st[0]["u"]["ref_row"]:
            on_ref += 1
            assert out["cov"][0] >= st[0]["ref_P"][0, 0] - 1e-15
            assert abs(out["vx"] - truth[k]) < 3.0 * np.sqrt(out["cov"][0])
    assert on_ref > 100


def test_the_state_message_carries_the_bias_and_a_resume_keeps_it():
    """A restarted stage resumes from its last ``state`` message: the accelerometer bias learned at the stop
    (ax_bias, ax_bias_std) comes back with its std grown by the random walk over the time to the first live
    sample; a message without it starts at 0 with the turn-on ``accel_offset_std``."""
    rows, _ = _pull_away(duration=REST + 1.0)
    filt = ckf.make_state_filter("asrckf", load_vehicle())
    st = filt.initial_state()
    for row in rows[:int(REST / DT)]:
        st, out = filt.step(st, row)
    msg = dict(out)
    assert msg["ax_bias"] == float(st[0]["ref"][1]) and abs(msg["ax_bias"] - OFFSET) < 0.025
    config = ckf.StateFilterConfig()
    assert 0.0 < msg["ax_bias_std"] < 0.5 * config.accel_offset_std                  # learned
    later = [dict(r, t=r["t"] + 0.5) for r in rows[int(REST / DT):]]                 # resumed 0.5 s later
    resumed = ckf.make_state_filter("asrckf", load_vehicle())
    st2, out2 = resumed.step(resumed.initial_state(msg), later[0])
    assert abs(out2["ax_bias"] - msg["ax_bias"]) < 0.01
    grown = np.hypot(msg["ax_bias_std"], config.accel_bias_drift * np.sqrt(0.51))
    assert 0.8 * grown < out2["ax_bias_std"] <= grown + 1e-12
    no_bias = {k: v for k, v in msg.items() if not k.startswith("ax_bias")}
    _, out3 = resumed.step(resumed.initial_state(no_bias), later[0])
    assert abs(out3["ax_bias"]) < 0.5 * OFFSET
    assert out3["ax_bias_std"] > 0.8 * config.accel_offset_std


def _cruise(speed, duration, dt, seed=5, t0=0.0):
    """Sensor rows of a car that rolls at a constant speed, its wheels free (no force)."""
    radius = load_vehicle().vehicle.wheel_radius
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(int(round(duration / dt))):
        row = {"t": t0 + k * dt, "ax": rng.normal(0.0, 0.08), "ay": rng.normal(0.0, 0.08),
               "yaw_rate": rng.normal(0.0, 0.005), "steer": 0.0}
        for w in WHEELS:
            row[f"omega_{w}"] = speed / radius + rng.normal(0.0, 0.05)
            row[f"fx_{w}"] = 0.0
        rows.append(row)
    return rows


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_a_reference_locked_out_by_free_rolling_wheels_restarts_from_them(dt):
    """A reference that is wrong and sure of it (restarted from braked wheels after a gap) turns away the
    wheels that roll freely, and its drift gate then keeps every driven wheel out of z_4: v_X followed it
    0.6 m/s below the car for 9 s (the gap sweep, abs_curve_low_mu_patch). Free-rolling wheels in z_4 that
    it turns away for ``reference_restart_time`` restart it; not before, and never with it at 0."""
    speed, wrong = 10.0, 0.6
    rows = _cruise(speed, 2.0, dt)
    config = ckf.StateFilterConfig()
    ends = {}
    for restart_time in (config.reference_restart_time, 0.0):
        filt = ckf.make_state_filter("asrckf", load_vehicle(),
                                     dataclasses.replace(config, reference_restart_time=restart_time))
        st = filt.initial_state()
        for row in rows[:int(round(1.0 / dt))]:
            st, _ = filt.step(st, row)
        assert abs(st[0]["ref"][0] - speed) < 0.05
        st[0]["ref"][0] -= wrong                   # wrong by 0.6 m/s, sure to 0.03
        st[0]["ref_P"][0, 0] = 0.03 ** 2
        refs = []
        for row in rows[int(round(1.0 / dt)):]:
            st, out = filt.step(st, row)
            refs.append(float(st[0]["ref"][0]))
            assert abs(out["vx"] - speed) < 0.1    # the wheels keep v_X, z_4 takes them
        refs = np.array(refs)
        ends[restart_time] = refs
    on = ends[config.reference_restart_time]
    before = int(0.9 * config.reference_restart_time / dt)
    assert np.all(np.abs(on[:before] - speed) > 0.5 * wrong)           # not before the time
    assert np.all(np.abs(on[int(2 * config.reference_restart_time / dt):] - speed) < 0.05)
    assert np.all(np.abs(ends[0.0] - speed) > 0.5 * wrong)           # locked out without it

