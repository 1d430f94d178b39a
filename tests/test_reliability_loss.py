"""Lost, late and missing samples (real processes over loopback Zenoh, except the output-format test).

* real time, a source (plain zenoh + msgpack, here) that drops 10 % of the samples at random and
  delivers some out of order: the estimates stay finite and vx within a few m/s of truth, the stages
  count the loss (``lost``/``late`` in their stats, exactly as the sequencer predicts for the first stage),
  and the gaps the recorder sees are exactly the dropped and late samples;
* real time, a stage that cannot keep up says so (``behind`` counter, "falling behind" log line);
* ``vdse run``: in lockstep every seq comes out (estimates.csv row k is sample k); in real time the
  seqs without an estimate are listed in its output and run.json.
"""
import argparse
import json
import os
import random
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zenoh

from services.common.sequencer import VehicleSequencer
from services.common import schema
from services.common.logformat import ESTIMATES, MEASURED, TRUTH, read_log
from vdse.pipeline import faults, supervisor
from vdse.pipeline.recorder import Recorder
from vdse.pipeline.status import collect
from vdse.pipeline.testing import Mesh, short_log, wait_alive

STAGES = ("tire_force_rls", "state_ckf", "mu_sp")


class _Echo:
    def initial_state(self, from_outputs=None):
        return 0

    def step(self, state, inputs):
        return state, {}


def _publisher(session, key):
    return session.declare_publisher(key, encoding=zenoh.Encoding(schema.ENCODING),
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


@pytest.mark.parametrize("poll", [[], ["--poll-ms", "5"]], ids=["callbacks", "poll-5ms"])
def test_realtime_drops_and_reorders_are_counted_and_bounded(poll, tmp_path):
    """The same in poll mode (ring channels drained in bursts, outputs put together at a burst's end)."""
    vid, rate = "rt1", 100.0
    log = read_log(short_log(tmp_path / "log.csv", "serpentine", duration=4.0, rate_hz=rate))
    n = len(log["t"])
    order, dropped, delayed = faults.lossy_order(n, drop=0.10, reorder=0.05, rng=random.Random(7))
    assert 0.05 * n < len(dropped) < 0.15 * n and len(delayed) >= 5
    # what the first stage must count: the sequencer fed in the delivery order
    ref = VehicleSequencer(_Echo, ("sensors",), realtime=True)
    for k in order:
        ref.feed("sensors", {"seq": k, "schema": 1, "stage": "x", "run": "lossy", "t": 0.0})
    mesh = Mesh(["test", *STAGES])
    procs = [supervisor.start(s, mesh.args(s) + ["--vehicle-id", vid, "--realtime"] + poll, tmp_path / "logs")
             for s in STAGES]
    try:
        with zenoh.open(mesh.config("test")) as session:
            rec = Recorder(session, vid)
            try:
                pub = _publisher(session, schema.key(vid, "sensors"))
                assert wait_alive(session, vid, STAGES, 60)
                time.sleep(0.3)
                t0 = time.monotonic()
                for i, k in enumerate(order):          # paced by the wall clock, never waits
                    delay = t0 + i / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    msg = {c: float(log[c][k]) for c in MEASURED}
                    msg.update(seq=k, schema=1, stage="lossy_source", run="lossy")
                    pub.put(msgpack.packb(msg))
                last = order[-1]
                assert rec.wait_for(lambda: last in rec.data["mu"], 30), "the last sample never came out"
                time.sleep(0.5)
                end = time.monotonic() + 20
                while True:      # a stats reply can miss one query's timeout on a loaded host: retry
                    st = collect(session, vid, 2.0).get(vid, {})
                    if all("processed" in st.get(s, {}) for s in STAGES) or time.monotonic() > end:
                        break
                gaps = rec.gaps(n)
                est = rec.estimates()
                pub.undeclare()
            finally:
                rec.close()
    finally:
        supervisor.stop_all(procs)
    rls, ckf, mu = (st[s] for s in STAGES)
    assert rls["counters"].get("lost", 0) == ref.counters["lost"] >= len(dropped)
    assert rls["counters"].get("late", 0) == ref.counters["late"] == len(delayed)
    assert rls["processed"] == n - len(dropped) - len(delayed)
    assert ckf["counters"].get("lost", 0) >= len(dropped) and ckf["counters"].get("late", 0) >= 1
    assert ckf["mode"] == "realtime"
    assert set(dropped) <= set(gaps) <= set(dropped) | set(delayed), sorted(set(gaps) ^ set(dropped))
    assert all(np.all(np.isfinite(est[c])) for c in ESTIMATES)
    seqs = est["seq"].astype(int)
    err = np.abs(est["vx"] - log["true_vx"][seqs])
    print(f"dropped {len(dropped)}, delayed {len(delayed)}, gaps {len(gaps)}, max |vx err| {err.max():.3f} m/s, "
          f"rls counters {rls['counters']}, ckf counters {ckf['counters']}")
    assert err.max() < 2.0
    if poll:
        assert "polled every 5 ms" in (tmp_path / "logs" / "state_ckf.log").read_text()


def test_realtime_stage_that_falls_behind_says_so(tmp_path):
    vid, rate, n = "slow1", 200.0, 200
    log = read_log(short_log(tmp_path / "log.csv", "serpentine", duration=1.0, rate_hz=rate))
    mesh = Mesh(["test", "tire_force_rls"])
    env = dict(os.environ, VDSE_SLOW_CORE_S="0.02")       # 50 steps/s for 200 samples/s
    p = supervisor.start("tire_force_rls", mesh.args("tire_force_rls") + [
        "--vehicle-id", vid, "--realtime", "--core", "vdse.pipeline.faults:slow_rls_core"], tmp_path / "logs", env=env)
    try:
        with zenoh.open(mesh.config("test")) as session:
            pub = _publisher(session, schema.key(vid, "sensors"))
            assert wait_alive(session, vid, ["tire_force_rls"], 60)
            t0 = time.monotonic()
            for k in range(n):
                delay = t0 + k / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                msg = {c: float(log[c][k]) for c in MEASURED}
                msg.update(seq=k, schema=1, stage="src", run="slow")
                pub.put(msgpack.packb(msg))
            end = time.monotonic() + 30
            behind = 0
            while time.monotonic() < end:
                s = collect(session, vid, 1.0).get(vid, {}).get("tire_force_rls", {})
                behind = s.get("counters", {}).get("behind", 0)
                if behind > 0 and "falling behind" in p.tail(200):
                    break
                time.sleep(0.2)
            pub.undeclare()
    finally:
        supervisor.stop_all([p])
    assert behind > 0, s
    assert "falling behind: input waited" in p.tail(200)


def test_vdse_run_lockstep_has_no_gap_realtime_lists_them(tmp_path):
    src = short_log(tmp_path / "log.csv", "serpentine", duration=1.5)
    n = len(read_log(src)["t"])
    # lockstep: every seq that enters comes out, in order
    out = tmp_path / "lock"
    r = subprocess.run([sys.executable, "-m", "vdse.cli", "run", "--log", str(src), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    est, lg = read_log(out / "estimates.csv", ESTIMATES), read_log(out / "log.csv")
    assert len(est["t"]) == len(lg["t"]) == n and np.array_equal(est["t"], lg["t"])
    run = json.loads((out / "run.json").read_text())
    assert run["gaps"] == [] and run["estimated"] == run["samples"] == n
    # real time (a real run): the counters are printed per stage and the gaps are in run.json
    out = tmp_path / "rt"
    r = subprocess.run([sys.executable, "-m", "vdse.cli", "run", "--log", str(src), "--out", str(out),
                        "--realtime", "--rate", "100", "--allow-loss"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["mode"] == "realtime" and isinstance(run["gaps"], list)
    assert run["estimated"] == n - len(run["gaps"])
    stats = json.loads((out / "stats.json").read_text())
    header = next(ln for ln in r.stdout.splitlines() if ln.startswith("stage "))
    assert "processed" in header and "lost" in header
    for s in STAGES:       # one row per stage: its processed and lost counters
        row = next(ln for ln in r.stdout.splitlines() if ln.startswith(s + " "))
        assert row.split()[1] == str(stats[s]["processed"])
        assert row.split()[3] == str(stats[s]["counters"].get("lost", 0))
    if run["gaps"]:
        assert f"{len(run['gaps'])} of {n} samples have no estimate" in r.stderr and "--allow-loss" in r.stderr


class _FakeRecorder:
    """What vdse.pipeline.run.write_outputs reads, for samples 0..n-1 of which ``gaps`` have no estimate."""

    def __init__(self, n, gaps):
        self.n, self.rejected = n, {}

    def estimates(self, seqs):
        return {c: np.array([0.01 * k for k in seqs]) for c in ESTIMATES}

    def log_columns(self):
        return {c: np.zeros(self.n) for c in MEASURED}

    def log_seqs(self):
        return list(range(self.n))

    def provenance(self, seqs):
        return [{"seq": k, "state_impl": "s", "mu_impl": "m"} for k in seqs]


class _RecorderMissingASensorRow(_FakeRecorder):
    """The recorder missed the sensors (and truth) message of seq 5; every estimate is the truth."""

    def log_columns(self):
        seqs = self.log_seqs()
        cols = {c: np.zeros(len(seqs)) for c in MEASURED}
        cols.update({c: np.array([0.01 * k for k in seqs]) for c in TRUTH})
        cols["true_mu_fl"] = cols["true_mu_fr"] = cols["true_mu_rl"] = cols["true_mu_rr"] = np.full(len(seqs), 0.8)
        return cols

    def log_seqs(self):
        return [k for k in range(self.n) if k != 5]

    def estimates(self, seqs):
        est = super().estimates(seqs)
        for c in ("vx_std", "vy_std", "yaw_rate_std"):
            est[c] = np.full(len(seqs), 0.1)
        for c in ("cov_vx_vy", "cov_vx_yaw_rate", "cov_vy_yaw_rate"):
            est[c] = np.zeros(len(seqs))
        return est


def test_metrics_join_estimates_and_log_by_seq(tmp_path):
    """A sensors row the recorder missed must not shift the log against the estimates (the metrics would then
    compare sample k's estimate with sample k+1's truth)."""
    from vdse.pipeline.run import write_outputs
    rec = _RecorderMissingASensorRow(20, [])
    args = argparse.Namespace(realtime=True, allow_loss=True)
    write_outputs(tmp_path, rec, 20, [], args)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["state"]["vx_rmse"] == 0.0
    assert m["samples_without_log_row"] == 1


def test_run_output_lists_realtime_gaps_and_fails_lockstep_gaps(tmp_path, capsys):
    """Lost samples: real time exits 1 naming them unless --allow-loss; lockstep gaps always exit 1;
    an interrupted run writes what it has and exits 130."""
    from vdse.pipeline.run import write_outputs
    gaps = [3, 7, 8, 9, 15]
    for d in ("rt", "ok", "ls", "int"):
        (tmp_path / d).mkdir()
    rc = write_outputs(tmp_path / "rt", _FakeRecorder(20, gaps), 20, gaps, argparse.Namespace(realtime=True))
    assert rc == 1
    assert "5 of 20 samples have no estimate (3, 7-9, 15; run.json lists them)" in capsys.readouterr().err
    run = json.loads((tmp_path / "rt" / "run.json").read_text())
    assert run["gaps"] == gaps and run["estimated"] == 15
    rc = write_outputs(tmp_path / "ok", _FakeRecorder(20, gaps), 20, gaps,
                       argparse.Namespace(realtime=True, allow_loss=True))
    assert rc == 0 and "accepted (--allow-loss)" in capsys.readouterr().err
    rc = write_outputs(tmp_path / "ls", _FakeRecorder(20, gaps), 20, gaps, argparse.Namespace(realtime=False))
    assert rc == 1
    assert "lockstep run has gaps: 5 of 20 samples have no estimate (3, 7-9, 15" in capsys.readouterr().err
    rc = write_outputs(tmp_path / "int", _FakeRecorder(20, [19]), 20, [19], argparse.Namespace(realtime=False),
                       interrupted=True, planned=100)
    out = capsys.readouterr()
    assert rc == 130 and "interrupted after 20 of 100 samples" in out.out and "partial results" in out.err
    assert json.loads((tmp_path / "int" / "run.json").read_text())["interrupted"] is True
    # many stretches: the message names the first five, run.json all of them
    many = list(range(0, 40, 2))
    rc = write_outputs(tmp_path / "rt", _FakeRecorder(40, many), 40, many, argparse.Namespace(realtime=True))
    assert rc == 1 and "20 stretches: 0, 2, 4, 6, 8, ..." in capsys.readouterr().err
