"""vdse/schema.py: every malformed / wrong / non-finite / out-of-range message is rejected with its reason."""
import math

import msgpack
import pytest

from services.common import schema
from services.common.logformat import ESTIMATES, MEASURED


def sensors(**over):
    s = {c: 0.0 for c in MEASURED}
    s.update({"t": 0.01, "omega_fl": 30.0, "omega_fr": 30.0, "omega_rl": 30.0, "omega_rr": 30.0})
    s.update(over)
    return s


def packed(msg):
    return msgpack.packb(msg, use_bin_type=True)


def good_msg(**over):
    m = schema.make_message("sensors", sensors(), seq=3, stage="sensor_sim", run="r1")
    m.update(over)
    return m


def reason(topic, payload):
    with pytest.raises(schema.SchemaError) as ei:
        schema.decode(topic, payload)
    return ei.value.reason, ei.value.field


def test_round_trip_is_exact():
    s = sensors(ax=0.1 + 0.2, steer=1 / 3)
    m = schema.decode("sensors", schema.encode("sensors", s, seq=7, stage="sensor_sim", impl="x"))
    assert m["seq"] == 7 and m["stage"] == "sensor_sim" and m["schema"] == schema.SCHEMA_VERSION
    assert m["impl"] == "x" and "run" not in m
    for c in MEASURED:
        assert m[c] == s[c] and type(m[c]) is float


def test_state_and_mu_round_trip():
    st = {c: 0.5 for c in ESTIMATES if not c.startswith("mu")}
    st.update({f"fy_{w}": 1.0 for w in ("fl", "fr", "rl", "rr")})
    st["cov"] = [1e-3] * 9
    m = schema.decode("state", schema.encode("state", st, seq=0, stage="state_ckf"))
    assert m["cov"] == [1e-3] * 9 and m["fy_fl"] == 1.0
    mu = {"t": 0.0, **{f"mu_{w}": 0.85 for w in "fl fr rl rr".split()},
          **{f"mu_valid_{w}": 1.0 for w in "fl fr rl rr".split()}}
    assert schema.decode("mu", schema.encode("mu", mu, seq=0, stage="mu_sp"))["mu_rr"] == 0.85


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x92\x01", b"\x81\x01\x02", b"\xdd\x00"])
def test_malformed(payload):
    r, _ = reason("sensors", payload)
    assert r in ("malformed", "not_a_map")


def test_not_a_map():
    assert reason("sensors", packed([1, 2, 3])) == ("not_a_map", None)
    assert reason("sensors", packed(1.5))[0] == "not_a_map"


def test_bad_version_and_missing():
    assert reason("sensors", packed(good_msg(schema=99)))[0] == "bad_version"
    m = good_msg()
    del m["schema"]
    assert reason("sensors", packed(m)) == ("missing_field", "schema")
    for f in ("seq", "stage", "ax", "torque_rr", "t"):
        m = good_msg()
        del m[f]
        assert reason("sensors", packed(m)) == ("missing_field", f)


@pytest.mark.parametrize("field,value", [("ax", "1.0"), ("ax", None), ("ax", True), ("seq", 1.0),
                                         ("seq", "3"), ("stage", 3), ("run", 5), ("omega_fl", [1.0])])
def test_wrong_type(field, value):
    assert reason("sensors", packed(good_msg(**{field: value}))) == ("wrong_type", field)


def test_ints_accepted_as_floats():
    m = schema.decode("sensors", packed(good_msg(ax=1)))
    assert m["ax"] == 1.0 and type(m["ax"]) is float


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_not_finite(value):
    assert reason("sensors", packed(good_msg(yaw_rate=value))) == ("not_finite", "yaw_rate")


@pytest.mark.parametrize("field,value", [("ax", 50.5), ("ay", -51.0), ("steer", 1.2), ("yaw_rate", -5.5),
                                         ("omega_rl", -6.0), ("torque_fl", 5001.0), ("seq", -1)])
def test_out_of_range(field, value):
    assert reason("sensors", packed(good_msg(**{field: value}))) == ("out_of_range", field)


def test_limits_inclusive():
    schema.decode("sensors", packed(good_msg(ax=50.0, ay=-50.0, steer=1.0, yaw_rate=-5.0, omega_fl=-5.0,
                                             torque_rr=-5000.0)))


def test_state_cov_checks():
    st = {c: 0.5 for c in ESTIMATES if not c.startswith("mu")}
    st.update({f"fy_{w}": 1.0 for w in ("fl", "fr", "rl", "rr")}, cov=[0.0] * 9)
    m = schema.make_message("state", st, seq=0, stage="state_ckf")
    m["cov"] = [0.0] * 8
    assert reason("state", packed(m)) == ("wrong_type", "cov")
    m["cov"] = [0.0] * 8 + [math.nan]
    assert reason("state", packed(m)) == ("not_finite", "cov")
    m["cov"] = [0.0] * 9
    m["mu_fl"] = "x"   # extra fields are ignored
    schema.decode("state", packed(m))


def test_mu_range():
    mu = {"t": 0.0, **{f"mu_{w}": 0.85 for w in "fl fr rl rr".split()},
          **{f"mu_valid_{w}": 1.0 for w in "fl fr rl rr".split()}}
    m = schema.make_message("mu", mu, seq=0, stage="mu_sp")
    m["mu_valid_fl"] = 2.0
    assert reason("mu", packed(m)) == ("out_of_range", "mu_valid_fl")


def test_keys():
    assert schema.key("ego", "sensors") == "vdse/ego/sensors"
    assert schema.alive_key("car7", "mu_sp") == "vdse/car7/alive/mu_sp"
    assert schema.stats_key("car7", "mu_sp") == "vdse/car7/stats/mu_sp"
    assert schema.vehicle_of("vdse/car7/state") == "car7" and schema.vehicle_of("other/x") == ""


def test_schema_table_lists_every_field():
    table = schema.schema_table_markdown()
    for topic, fields in schema.FIELDS.items():
        for f in fields:
            assert f"| {topic} | `{f.name}` |" in table


def test_docs_describe_the_schema():
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[1] / "docs" / "pipeline.md").read_text()
    for topic in schema.TOPICS:
        assert f"vdse/<id>/{topic}" in doc
    for r in schema.REASONS:
        assert f"`{r}`" in doc
    for f in schema.ENVELOPE_FIELDS:
        assert f"`{f.name}`" in doc
    for text in ("\\|steer\\| <= 1", "-5 <= omega", "\\|torque\\| <= 5000", "\\|a\\| <= 50", "\\|yaw_rate\\| <= 5"):
        assert text in doc


def _full(topic, msg):
    try:
        return ("ok", schema._full_validate(topic, msg))
    except schema.SchemaError as e:
        return ("err", e.reason)


def _fast(topic, msg):
    try:
        return ("ok", schema.decode(topic, packed(msg)))
    except schema.SchemaError as e:
        return ("err", e.reason)


def test_fast_path_agrees_with_the_full_check():
    """decode's fast path (one loop over precomputed bounds) gives what the field-by-field check gives, on
    valid messages of every topic and on 2000 seeded random corruptions of them."""
    import random
    rng = random.Random(7)
    bases = {"sensors": good_msg(),
             "state": schema.make_message("state", {**{f.name: 0.5 for f in schema.FIELDS["state"]},
                                                    **{f"fy_{w}": 1.0 for w in ("fl", "fr", "rl", "rr")},
                                                    "t": 1.0, "cov": [0.1] * 9}, seq=1, stage="state_ckf"),
             "mu": schema.make_message("mu", {**{f"mu_{w}": 0.8 for w in ("fl", "fr", "rl", "rr")},
                                              **{f"mu_valid_{w}": 1.0 for w in ("fl", "fr", "rl", "rr")},
                                              "t": 1.0}, seq=1, stage="mu_sp", run="r", impl="mu_sp:sp")}
    bad_values = [float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 2, True, None, "x", [1.0], 0, -1,
                  1.0, 5.0, 5.000001, -0.0]
    for topic, base in bases.items():
        assert _fast(topic, base) == _full(topic, base) and _fast(topic, base)[0] == "ok"
        names = list(base)
        for _ in range(700):
            m = dict(base)
            for _ in range(rng.choice((1, 1, 2))):
                name = rng.choice(names)
                r = rng.random()
                if r < 0.15:
                    m.pop(name, None)
                elif name == "cov" and r < 0.5:
                    cov = list(base["cov"])
                    cov[rng.randrange(9)] = rng.choice(bad_values)
                    m[name] = cov
                else:
                    m[name] = rng.choice(bad_values)
            try:
                packed(m)
            except Exception:  # noqa: BLE001 - not representable in msgpack at all
                continue
            assert _fast(topic, m) == _full(topic, m), (topic, m)


def test_synthetic_inputs_are_schema_valid():
    for topic in schema.TOPICS:
        m = {**schema.synthetic_inputs([topic]), "seq": 0, "schema": 1, "stage": "x"}
        assert schema.decode(topic, packed(m))["seq"] == 0


@pytest.mark.parametrize("topic", ["sensors", "tire_force", "state", "mu"])
def test_codec_speaks_plain_msgpack(topic):
    """The shipped codec (msgspec) writes the bytes msgpack-python writes and reads what it writes: a stage
    swapped for another msgpack implementation sees the same wire."""
    import msgpack
    fields = schema.synthetic_inputs([topic])
    msg = schema.make_message(topic, fields, seq=7, stage="x", run="r1", impl="x:y")
    data = schema.encode(topic, fields, seq=7, stage="x", run="r1", impl="x:y")
    assert data == msgpack.packb(msg, use_bin_type=True, use_single_float=False)
    assert schema.decode(topic, data) == msgpack.unpackb(data, raw=False) == msg
    assert schema.decode(topic, msgpack.packb(msg)) == msg


def test_a_map_with_a_non_string_key_is_malformed():
    import msgpack
    msg = schema.make_message("mu", schema.synthetic_inputs(["mu"]), seq=0, stage="mu_sp")
    msg[3] = 1.0
    assert reason("mu", msgpack.packb(msg))[0] == "malformed"


def test_seq_is_bounded_to_int64_and_src_is_an_optional_string():
    base = {"seq": 0, "schema": 1, "stage": "x", "t": 0.0, "steer": 0.0, "ax": 0.0, "ay": 0.0, "yaw_rate": 0.0,
            **{f"omega_{w}": 0.0 for w in ("fl", "fr", "rl", "rr")},
            **{f"torque_{w}": 0.0 for w in ("fl", "fr", "rl", "rr")}}
    assert schema.decode("sensors", packed({**base, "seq": schema.MAX_SEQ}))["seq"] == schema.MAX_SEQ
    for seq in (schema.MAX_SEQ + 1, 2**64 - 1):
        with pytest.raises(schema.SchemaError) as e:
            schema.decode("sensors", packed({**base, "seq": seq}))
        assert e.value.reason == "out_of_range" and e.value.field == "seq"
    assert schema.decode("sensors", packed({**base, "src": "p1"}))["src"] == "p1"
    assert schema.decode("sensors", packed({**base, "src": "p1", "extra": 1.0}))["src"] == "p1"
    with pytest.raises(schema.SchemaError) as e:
        schema.decode("sensors", packed({**base, "src": 5}))
    assert e.value.reason == "wrong_type"
    assert "src" not in schema.payload_fields({**base, "src": "p1"})


def test_unknown_fields_are_accepted_up_to_max_extra_fields_then_too_large():
    """Small extra fields cost ~100 B each once decoded: their number is capped, so what a stage buffers per
    message is bounded in memory, not only on the wire."""
    base = {"seq": 0, "schema": 1, "stage": "x", "run": "r", "impl": "i", "src": "s", "t": 0.0, "steer": 0.0,
            "ax": 0.0, "ay": 0.0, "yaw_rate": 0.0,
            **{f"omega_{w}": 0.0 for w in ("fl", "fr", "rl", "rr")},
            **{f"torque_{w}": 0.0 for w in ("fl", "fr", "rl", "rr")}}
    most = {**base, **{f"x{j}": 1 for j in range(schema.MAX_EXTRA_FIELDS)}}
    assert len(packed(most)) < schema.max_payload("sensors")
    assert schema.decode("sensors", packed(most))["x0"] == 1
    assert schema.validate("sensors", most)["x0"] == 1
    one_more = {**most, "y": 1}
    for check in (lambda: schema.decode("sensors", packed(one_more)), lambda: schema.validate("sensors", one_more)):
        with pytest.raises(schema.SchemaError) as e:
            check()
        assert e.value.reason == "too_large" and f"{schema.MAX_EXTRA_FIELDS} others" in str(e.value)


def test_a_payload_over_the_topic_cap_is_too_large_and_every_valid_message_is_far_below():
    for topic, cap in schema.MAX_PAYLOAD.items():
        f = {x.name: 1.0 for x in schema.FIELDS[topic]}
        f.update({x.name: [1.0] * 9 for x in schema.FIELDS[topic] if x.kind == "floats9"})
        data = schema.encode(topic, f, seq=schema.MAX_SEQ, stage="s" * 20, run="r" * 32, impl="i" * 64,
                             src="p" * 32)
        assert 4 * len(data) < cap
        schema.check_size(topic, data)
        with pytest.raises(schema.SchemaError) as e:
            schema.check_size(topic, data + b"\0" * cap)
        assert e.value.reason == "too_large"


def test_encode_gives_the_bytes_of_make_message():
    """encode's typed path (msgspec's conversion into the topic's output struct) writes the bytes of
    make_message's map, and hands whatever it refuses to make_message (the same bytes, the same errors): on
    the cores' outputs of every topic and on 3000 seeded random changes of them."""
    import random

    import numpy as np
    rng = random.Random(11)
    odd = [3, -7, 2**63 + 1, 10**400, True, np.float64(1.5), np.int64(2), "1.5", None, float("nan"),
           float("inf"), -0.0, 5e-324, [1.0] * 9, [1] * 9, (0.5,) * 9, [1.0] * 3, [True] * 9]
    envelopes = [dict(seq=1, stage="x", run="r", impl="i", src="s"), dict(seq=schema.MAX_SEQ, stage="x"),
                 dict(seq=np.int64(3), stage=None, run=5), dict(seq="7", stage="y", src=""), dict(seq=1.5, stage="z")]

    def both(topic, fields, kw):
        out = []
        for f in (lambda: schema.encode(topic, fields, **kw),
                  lambda: schema._ENCODER.encode(schema.make_message(topic, fields, **kw))):
            try:
                out.append(f())
            except Exception as e:  # noqa: BLE001 - the same exception, the same text
                out.append((type(e), str(e)))
        return out

    for topic in schema.TOPICS:
        base = {f.name: rng.uniform(-1, 1) for f in schema.FIELDS[topic]}
        base.update({f.name: [rng.uniform(-1, 1) for _ in range(9)]
                     for f in schema.FIELDS[topic] if f.kind == "floats9"})
        a, b = both(topic, base, envelopes[0])
        assert a == b and isinstance(a, bytes)
        for _ in range(600):
            fields = dict(base)
            for _ in range(rng.choice((1, 1, 2))):
                r = rng.random()
                name = rng.choice(list(base))
                if r < 0.15:
                    fields.pop(name, None)
                elif r < 0.25:
                    fields[rng.choice(["extra", "seq", "run", "impl", "stage", "src", 5])] = rng.choice(odd[:10])
                else:
                    fields[name] = rng.choice(odd)
            a, b = both(topic, fields, rng.choice(envelopes))
            assert a == b, (topic, fields)


def test_vehicle_of_memo_is_bounded():
    for i in range(3 * schema._VEHICLE_OF_KEYS):
        assert schema.vehicle_of(f"vdse/car{i}/state") == f"car{i}"
    assert len(schema._VEHICLE_OF) <= schema._VEHICLE_OF_KEYS
    long_key = "vdse/" + "x" * 500 + "/state"
    assert schema.vehicle_of(long_key) == "x" * 500 and long_key not in schema._VEHICLE_OF
    assert schema.vehicle_of("vdse/car7/state") == "car7" and schema.vehicle_of("other/x") == ""
    assert schema.vehicle_of("vdse/only") == "" and schema.vehicle_of("vdse/only") == ""
