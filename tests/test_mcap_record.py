"""`vdse record` attached to a bus, and `vdse run --mcap`: real processes over loopback Zenoh (no mocks).
Every wait has a timeout. Files are read with the `mcap` library and checked with `jsonschema`."""
import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("mcap", reason="MCAP support is an extra: pip install -e '.[mcap]'")
pytest.importorskip("jsonschema", reason="the schema checks need jsonschema: pip install -e '.[mcap]'")

import zenoh  # noqa: E402

from services.common import schema as wire  # noqa: E402
from services.common.logformat import ESTIMATES  # noqa: E402
from test_mcap import read_all  # noqa: E402
from vdse.pipeline.testing import Mesh, short_log, wait_until  # noqa: E402
from vdse.recording.mcapfile import recover  # noqa: E402


def start_recorder(mesh, out, *extra):
    return subprocess.Popen([sys.executable, "-m", "vdse.cli", "record", "--out", str(out), *mesh.args("recorder"),
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)


def wait_matched(pubs, proc, timeout=20.0):
    assert wait_until(lambda: all(p.matching_status.matching for p in pubs) or proc.poll() is not None, timeout)
    assert proc.poll() is None, proc.communicate()


def stop(proc, sig=signal.SIGINT, timeout=20.0):
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def state_msg(k, run="r1"):
    f = {**wire.synthetic_inputs(["state"]), "t": 1e-3 * k, "vx": 10.0 + 1e-3 * k}
    return wire.encode("state", f, seq=k, stage="state_ckf", run=run, impl="state_ckf:asrckf")


def test_record_attached_to_a_bus_writes_what_came(tmp_path):
    mesh = Mesh(["test", "recorder"])
    out = tmp_path / "bus.mcap"
    with zenoh.open(mesh.config("test")) as s:
        pubs = {t: s.declare_publisher(wire.key("car1", t)) for t in ("state", "sensors")}
        diag = s.declare_publisher("vdse/car1/diagnostics/state_ckf")
        tok1 = s.liveliness().declare_token(wire.alive_key("car1", "state_ckf"))   # alive before the start
        proc = start_recorder(mesh, out, "--vehicle-id", "*")
        try:
            wait_matched(list(pubs.values()) + [diag], proc)
            tok2 = s.liveliness().declare_token(wire.alive_key("car1", "mu_sp"))
            sens = wire.synthetic_inputs(["sensors"])
            for k in range(200):
                pubs["state"].put(state_msg(k))
                pubs["sensors"].put(wire.encode("sensors", {**sens, "t": 1e-3 * k}, seq=k, stage="sensor_sim"))
            pubs["state"].put(b"\xc1 not msgpack")                                   # malformed
            pubs["state"].put(wire._ENCODER.encode({"seq": 1, "schema": 1}))         # missing fields
            diag.put(wire._ENCODER.encode({"stage": "state_ckf", "reason": "missing_field", "n": 3}))
            time.sleep(0.3)
            tok2.undeclare()
            time.sleep(0.5)
        finally:
            rc, so, se = stop(proc)
        tok1.undeclare()
    assert rc == 0, se
    counts = json.loads(so.strip().splitlines()[-1])
    assert counts["written"]["state"] == 200 and counts["written"]["sensors"] == 200
    assert counts["rejected"] == {"malformed": 1, "missing_field": 1}
    assert counts["received"]["state"] == 202 and counts["written"]["diagnostics"] == 1
    msgs = read_all(out)                   # a cleanly closed file with a summary; every message fits its schema
    state = [m for tp, _, _, _, _, m in msgs if tp == "/vdse/car1/state"]
    assert [m["seq"] for m in state] == list(range(200))
    assert [m["vx"] for m in state] == [10.0 + 1e-3 * k for k in range(200)]      # exact
    alive = [m for tp, name, *_, m in msgs if name == "vdse.alive"]
    assert [(a["stage"], a["alive"]) for a in alive] == [("state_ckf", True), ("mu_sp", True), ("mu_sp", False)]
    assert [a["alive_count"] for a in alive] == [1, 2, 1]
    diag_msgs = [m for tp, name, *_, m in msgs if name == "vdse.diagnostics"]
    assert diag_msgs == [{"stage": "state_ckf", "reason": "missing_field", "n": 3}]
    lt = [x[2] for x in msgs if x[0] == "/vdse/car1/state"]
    pt = [x[3] for x in msgs if x[0] == "/vdse/car1/state"]
    assert lt == sorted(lt) and abs(lt[0] - time.time_ns()) < 120e9     # receive times on the wall clock
    assert pt == [round(1e-3 * k * 1e9) for k in range(200)]             # the message's own t


def test_record_keys_and_vehicle_filter(tmp_path):
    mesh = Mesh(["test", "recorder"])
    out = tmp_path / "keys.mcap"
    with zenoh.open(mesh.config("test")) as s:
        mine = s.declare_publisher(wire.key("car1", "state"))
        other = s.declare_publisher(wire.key("car2", "state"))
        proc = start_recorder(mesh, out, "--vehicle-id", "car1", "--keys", "state,mu")
        try:
            wait_matched([mine], proc)
            for k in range(20):
                mine.put(state_msg(k))
                other.put(state_msg(k))
            time.sleep(0.5)
        finally:
            rc, so, se = stop(proc, signal.SIGTERM)
    assert rc == 0, se
    assert {tp for tp, *_ in read_all(out)} == {"/vdse/car1/state"}
    bad = subprocess.run([sys.executable, "-m", "vdse.cli", "record", "--out", str(tmp_path / "x.mcap"),
                          "--keys", "state,nope"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown key 'nope'" in bad.stderr


def test_killed_recorder_leaves_a_recoverable_file(tmp_path):
    """SIGKILL at 1 kHz: everything received up to the last chunk closed (every --flush-s 0.5 s) is
    recovered; what is lost is at most the last flush period plus the writer's drain period."""
    mesh = Mesh(["test", "recorder"])
    out = tmp_path / "killed.mcap"
    with zenoh.open(mesh.config("test")) as s:
        pub = s.declare_publisher(wire.key("ego", "state"))
        proc = start_recorder(mesh, out, "--vehicle-id", "ego", "--flush-s", "0.5")
        try:
            wait_matched([pub], proc)
            t0 = time.monotonic()
            k = 0
            while time.monotonic() - t0 < 3.0:          # ~1 kHz for 3 s
                pub.put(state_msg(k))
                k += 1
                time.sleep(max(0.0, t0 + k * 1e-3 - time.monotonic()))
            sent = k
        finally:
            proc.kill()
            proc.communicate(timeout=20)
    info = recover(out, tmp_path / "fixed.mcap")
    assert not info["complete"]
    seqs = [m["seq"] for *_, m in read_all(tmp_path / "fixed.mcap")]
    assert seqs == list(range(len(seqs)))               # a prefix, nothing out of order or doubled
    # at least all but the last 0.5 s (flush) + 0.05 s (drain) + margin for a loaded machine (0.95 s)
    assert len(seqs) >= sent - 1500, (len(seqs), sent)
    print(f"killed recorder: {len(seqs)} of {sent} messages recovered ({sent - len(seqs)} lost)")


def test_run_mcap_records_the_pipeline(tmp_path):
    log = short_log(tmp_path / "serp.csv", "serpentine", duration=1.0)
    out = tmp_path / "run"
    mc = tmp_path / "run.mcap"
    r = subprocess.run([sys.executable, "-m", "vdse.cli", "run", "--log", str(log), "--out", str(out),
                        "--mcap", str(mc)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stderr.splitlines() if ln.startswith("vdse run: recorded"))
    counts = json.loads(line.split(": ", 2)[2])
    n = 101
    # lockstep: one of each per sample, plus what a re-send repeated (the source re-sends a sample whose mu is
    # late, e.g. on a loaded machine, and the stages answer it again); every message that came is written
    assert all(counts["written"][t] >= n for t in wire.TOPICS), counts
    assert counts["received"] == counts["written"] and counts["rejected"] == {}
    msgs = read_all(mc)
    for t in wire.TOPICS:
        assert {m["seq"] for tp, _, _, _, _, m in msgs if tp == f"/vdse/ego/{t}"} == set(range(n)), t
    stages = {m["stage"] for tp, name, _, _, _, m in msgs if name == "vdse.alive" and m["alive"]}
    assert {"tire_force_rls", "state_ckf", "mu_sp", "sensor_sim"} <= stages
    state = {m["seq"]: m for tp, _, _, _, _, m in msgs if tp == "/vdse/ego/state"}
    mu = {m["seq"]: m for tp, _, _, _, _, m in msgs if tp == "/vdse/ego/mu"}
    from services.common.logformat import read_log
    est = read_log(out / "estimates.csv", ESTIMATES)
    cov_std = {"vx_std": 0, "vy_std": 4, "yaw_rate_std": 8}      # derived from the wire's cov, if the CSV has them
    cov_off = {"cov_vx_vy": 1, "cov_vx_yaw_rate": 2, "cov_vy_yaw_rate": 5}
    for c in ESTIMATES:
        src = mu if c.startswith("mu") else state
        if c in src[0]:
            got = [src[k][c] for k in range(n)]
        elif c in cov_std:
            got = [math.sqrt(max(state[k]["cov"][cov_std[c]], 0.0)) for k in range(n)]
        elif c in cov_off:
            got = [state[k]["cov"][cov_off[c]] for k in range(n)]
        else:
            pytest.fail(f"estimates.csv column {c} is in no recorded message")
        assert np.array_equal(got, est[c]), c
    rep = tmp_path / "rep"
    r = subprocess.run([sys.executable, "-m", "vdse.cli", "replay", "--input", str(mc), "--out", str(rep)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    r2 = subprocess.run([sys.executable, "-m", "vdse.cli", "replay", "--input", str(out / "log.csv"), "--out",
                         str(tmp_path / "rep_csv")], capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0, r2.stderr
    assert (rep / "estimates.csv").read_bytes() == (tmp_path / "rep_csv" / "estimates.csv").read_bytes()
