"""MCAP files: schemas from the wire schema, exact floats, export -> replay bit for bit, recovery of a
truncated file. Files are read here with the `mcap` library and checked with `jsonschema`, not with
vdse's reader, wherever the point is that other tools can read them."""
import json
import math
import random
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mcap", reason="MCAP support is an extra: pip install -e '.[mcap]'")
jsonschema = pytest.importorskip("jsonschema", reason="the schema checks need jsonschema: pip install -e '.[mcap]'")

from mcap.reader import make_reader  # noqa: E402

from services.common import schema as wire  # noqa: E402
from services.common.logformat import ESTIMATES, MEASURED, TRUTH, LogError, read_log  # noqa: E402
from vdse.pipeline.testing import short_log  # noqa: E402
from vdse.recording import schemas  # noqa: E402
from vdse.recording.mcapfile import McapLog, read_sensor_log, recover  # noqa: E402


def vdse(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "vdse.cli", *args], capture_output=True, text=True, timeout=timeout)


def read_all(path):
    """(schema name -> validator, list of (topic, schema name, log_time, publish_time, sequence, msg)),
    with the mcap library only; every message checked against its channel's JSON schema."""
    out = []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        validators = {}
        for sch, ch, m in reader.iter_messages():
            assert ch.message_encoding == "json" and sch.encoding == "jsonschema"
            v = validators.get(sch.id)
            if v is None:
                s = json.loads(sch.data)
                jsonschema.Draft202012Validator.check_schema(s)
                v = validators[sch.id] = jsonschema.Draft202012Validator(s)
            msg = json.loads(m.data)
            v.validate(msg)
            out.append((ch.topic, sch.name, m.log_time, m.publish_time, m.sequence, msg))
    return out


@pytest.fixture(scope="module")
def log1s(tmp_path_factory):
    return short_log(tmp_path_factory.mktemp("mcaplogs") / "serp1s.csv", "serpentine", duration=1.0)


def test_schema_has_every_wire_field_with_unit_and_range():
    for topic, flds in wire.FIELDS.items():
        s = schemas.topic_schema(topic)
        jsonschema.Draft202012Validator.check_schema(s)
        assert s["title"] == f"vdse.{topic}"
        for f in flds + wire.ENVELOPE_FIELDS:
            p = s["properties"][f.name]
            assert (f.name in s["required"]) == f.required
            if f.kind == "float":
                assert p["type"] == "number"
                assert p.get("minimum") == (None if f.lo is None else float(f.lo))
                assert p.get("maximum") == (None if f.hi is None else float(f.hi))
                if f.unit and f.unit != "-":
                    assert p["unit"] == f.unit and f"[{f.unit}]" in p["description"]
    state = schemas.topic_schema("state")
    assert state["properties"]["vx"]["description"] == "longitudinal velocity [m/s]"
    assert state["properties"]["cov"]["minItems"] == 9 == state["properties"]["cov"]["maxItems"]
    assert "mu_lo_fl" in schemas.topic_schema("mu")["properties"]         # declared, optional
    assert "mu_lo_fl" not in schemas.topic_schema("mu")["required"]


def test_schema_rejects_what_the_wire_rejects():
    msg = wire.make_message("state", wire.synthetic_inputs(["state"]), seq=3, stage="state_ckf")
    v = jsonschema.Draft202012Validator(schemas.topic_schema("state"))
    v.validate(json.loads(schemas.encode_message(msg)))
    for bad in ({"vx": 500.0}, {"cov": [0.0] * 8}, {"seq": -1}, {"schema": 2}):
        assert not v.is_valid({**msg, **bad}), bad
    assert not v.is_valid({k: x for k, x in msg.items() if k != "yaw_rate"})


def test_floats_survive_json_bit_for_bit():
    rng = random.Random(17)
    xs = [rng.uniform(-1, 1) * 10.0 ** rng.randint(-320, 307) for _ in range(20000)]
    xs += [0.1, 1 / 3, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, -0.0, 1e22, 1e16, 123456789.123]
    xs += [np.nextafter(1.0, 2.0), np.nextafter(1.0, 0.0)]
    msg = {"t": 0.0, "seq": 1, "values": [float(x) for x in xs]}
    back = json.loads(schemas.encode_message(msg))["values"]
    assert len(back) == len(xs)
    for a, b in zip(xs, back):
        assert math.copysign(1.0, a) == math.copysign(1.0, b)
        assert float(a).hex() == float(b).hex()


def test_non_finite_extras_become_null():
    out = json.loads(schemas.encode_message({"t": 1.0, "mu_lo_fl": float("nan"), "x": float("inf")}))
    assert out == {"t": 1.0, "mu_lo_fl": None, "x": None}


def test_export_log_every_message_fits_its_schema(log1s, tmp_path):
    out = tmp_path / "log.mcap"
    r = vdse("export", "--input", str(log1s), "--out", str(out))
    assert r.returncode == 0, r.stderr
    msgs = read_all(out)
    log = read_log(log1s)
    n = len(log["t"])
    by_topic = {}
    for topic, name, lt, pt, seq, msg in msgs:
        by_topic.setdefault(topic, []).append((lt, pt, seq, msg))
    assert set(by_topic) == {"/vdse/ego/sensors", "/vdse/ego/truth"}
    sens = by_topic["/vdse/ego/sensors"]
    assert [m["seq"] for *_, m in sens] == list(range(n))
    for k, (lt, pt, seq, m) in enumerate(sens):
        assert seq == k and pt == lt == round(log["t"][k] * 1e9)
        assert all(m[c] == log[c][k] for c in MEASURED)                  # exact
    assert all(m[c] == log[c][k] for k, (*_, m) in enumerate(by_topic["/vdse/ego/truth"]) for c in TRUTH)


def test_replay_of_mcap_equals_replay_of_csv_bit_for_bit(log1s, tmp_path):
    mc = tmp_path / "log.mcap"
    assert vdse("export", "--input", str(log1s), "--out", str(mc)).returncode == 0
    for src, d in ((log1s, "csv"), (mc, "mcap")):
        r = vdse("replay", "--input", str(src), "--out", str(tmp_path / d))
        assert r.returncode == 0, r.stderr
    a = (tmp_path / "csv" / "estimates.csv").read_bytes()
    assert a == (tmp_path / "mcap" / "estimates.csv").read_bytes()
    assert (tmp_path / "csv" / "metrics.json").read_bytes() == (tmp_path / "mcap" / "metrics.json").read_bytes()


def test_export_run_folder_adds_estimates(log1s, tmp_path):
    rep = tmp_path / "rep"
    assert vdse("replay", "--input", str(log1s), "--out", str(rep)).returncode == 0
    out = tmp_path / "run.mcap"
    r = vdse("export", "--input", str(rep), "--sensors", str(log1s), "--out", str(out))
    assert r.returncode == 0, r.stderr
    est = read_log(rep / "estimates.csv", ESTIMATES)
    msgs = read_all(out)
    got = {t: [m for tp, _, _, _, _, m in msgs if tp == f"/vdse/ego/{t}"] for t in ("tire_force", "state", "mu")}
    n = len(est["t"])
    assert all(len(v) == n for v in got.values())
    for c in ESTIMATES:
        topic = "mu" if c.startswith("mu") else "state"
        assert [m[c] for m in got[topic]] == list(est[c]), c
    assert [m["fx_fl"] for m in got["tire_force"]] == list(est["fx_fl"])
    assert "cov" not in got["state"][0]          # estimates.csv has none; the schema then does not require it


def test_export_folder_without_log_is_a_clear_error(log1s, tmp_path):
    rep = tmp_path / "rep"
    rep.mkdir()
    r = vdse("export", "--input", str(rep), "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == 2 and "no log.csv" in r.stderr and "Traceback" not in r.stderr


def test_replay_of_bad_mcap_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 40)
    r = vdse("replay", "--input", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "vdse record --recover" in r.stderr and "Traceback" not in r.stderr
    p = tmp_path / "out_of_range.mcap"
    with McapLog(p) as m:
        msg = wire.make_message("sensors", wire.synthetic_inputs(["sensors"]), seq=0, stage="sensor_sim")
        m.write("vdse/ego/sensors", "sensors", schemas.encode_message({**msg, "steer": 3.0}), 0, 0)
    with pytest.raises(LogError, match="steer"):
        read_sensor_log(p)


def test_sensor_log_takes_first_of_each_seq_and_first_run(tmp_path):
    p = tmp_path / "two_runs.mcap"
    base = wire.synthetic_inputs(["sensors"])
    with McapLog(p) as m:
        for run, ks in (("r1", [0, 1, 1, 2]), ("r2", [0, 1])):
            for k in ks:
                msg = wire.make_message("sensors", {**base, "t": 0.01 * k, "ax": float(k)}, seq=k,
                                        stage="sensor_sim", run=run)
                m.write_message("vdse/car7/sensors", "sensors", msg)
    sl = read_sensor_log(p)
    assert sl.vehicle == "car7" and sl.run == "r1" and sl.runs == ["r1", "r2"] and sl.duplicates == 1
    assert list(sl.log["ax"]) == [0.0, 1.0, 2.0]
    assert list(read_sensor_log(p, run="r2").log["t"]) == [0.0, 0.01]


def test_recover_a_truncated_file(tmp_path):
    """What a killed writer leaves: every chunk closed before the kill is recovered, nothing after."""
    p = tmp_path / "rec.mcap"
    m = McapLog(p, flush_s=1e9)
    base = wire.synthetic_inputs(["state"])
    for k in range(300):
        m.write_message("vdse/ego/state", "state", wire.make_message("state", {**base, "t": k * 1e-3}, seq=k,
                                                                      stage="state_ckf"))
        if k == 199:
            m.flush()                       # a chunk with seqs 0..199 is on disk
            size1 = p.stat().st_size
    m.flush()                               # seqs 200..299: a second chunk ...
    data = p.read_bytes()
    p.write_bytes(data[:size1 + 100])       # ... cut in its middle by the kill (no summary, no footer)
    with pytest.raises(Exception):
        list(make_reader(open(p, "rb")).iter_messages())
    fixed = tmp_path / "fixed.mcap"
    info = recover(p, fixed)
    assert info["messages"] == 200 and not info["complete"] and info["stopped_by"]
    msgs = read_all(fixed)
    assert [m[-1]["seq"] for m in msgs] == list(range(200))
    r = vdse("record", "--recover", str(p), "--out", str(tmp_path / "fixed2.mcap"))
    assert r.returncode == 0 and json.loads(r.stdout)["messages"] == 200
