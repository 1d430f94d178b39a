"""Crashes and hangs, as real processes over loopback Zenoh.

* a stage killed with SIGKILL mid-run: the others keep running, ``vdse status`` (``status.collect``) no
  longer lists it within 1 s; restarted, it is alive again and its outputs are back within 1 s of that,
  re-initialised from the latest estimates on the bus (``resumed_from``), and no seq is lost (lockstep);
* a hung stage (SIGSTOP) is noticed within 1 s with the shipped configs' lease;
* the router of the multi-host config restarted mid-run: the clients reconnect and the run completes.

Only the functional deadlines are asserted (1 s); everything else has generous timeouts.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.common.zconfig import free_ports
from services.common.logformat import read_log
from vdse.pipeline import supervisor
from vdse.pipeline.recorder import Recorder
from vdse.pipeline.status import collect
from vdse.pipeline.testing import Mesh, replay_columns, seconds_until_unlisted, short_log, wait_alive, wait_until

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
STAGES = ("tire_force_rls", "state_ckf", "mu_sp")
OUTPUT = {"tire_force_rls": "tire_force", "state_ckf": "state", "mu_sp": "mu"}
DEADLINE = 1.0




def _alive_stages(session, vid="ego", timeout=0.5):
    return {str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(f"vdse/{vid}/alive/*", timeout=timeout) if r.ok is not None}


def _stats(session, stage, vid="ego", timeout=20.0):
    """The stage's stats, retrying (a reply can miss one query's timeout on a loaded host)."""
    end = time.monotonic() + timeout
    while True:
        st = collect(session, vid, 2.0).get(vid, {}).get(stage, {})
        if "processed" in st or time.monotonic() > end:
            return st


class OutputWatch:
    """Arrival times of every message on vdse/ego/<topic> (valid ones), by seq."""

    def __init__(self, session, topics):
        from services.common import schema
        self.msgs = {t: [] for t in topics}
        self._subs = []
        for t in topics:
            def cb(sample, t=t):
                try:
                    m = schema.decode(t, sample.payload.to_bytes())
                except schema.SchemaError:
                    return
                self.msgs[t].append((time.monotonic(), m))
            self._subs.append(session.declare_subscriber(f"vdse/ego/{t}", cb))

    def close(self):
        for s in self._subs:
            s.undeclare()


@pytest.mark.parametrize("victim", STAGES)
def test_sigkill_restart_resumes_from_bus(victim, tmp_path):
    log = short_log(tmp_path / "log.csv", "serpentine", duration=5.0)
    n = len(read_log(log)["t"])
    mesh = Mesh(["test", *STAGES, "sensor_sim", "restarted"])
    logs = tmp_path / "logs"
    own = {"tire_force_rls": [], "state_ckf": [], "mu_sp": []}
    procs = {s: supervisor.start(s, mesh.args(s) + own[s], logs) for s in STAGES}
    extra = []
    try:
        with zenoh.open(mesh.config("test")) as session:
            rec = Recorder(session)
            watch = OutputWatch(session, list(OUTPUT.values()))
            try:
                assert wait_alive(session, "ego", STAGES, 60)
                sim = supervisor.start("sensor_sim", mesh.args("sensor_sim") + [
                    "--log", str(log), "--resend-timeout", "0.3",
                    "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], logs)
                extra.append(sim)
                assert wait_until(lambda: rec.count("mu") >= 100, 60, procs.values())
                # -- kill -------------------------------------------------------------------------
                procs[victim].popen.kill()
                t_kill = time.monotonic()
                procs[victim].popen.wait(10)
                seen_gone_at = None
                while time.monotonic() - t_kill < 10:
                    t_q = time.monotonic()
                    st = collect(session, "ego", 0.5).get("ego", {})
                    if victim not in st:
                        seen_gone_at = t_q - t_kill
                        break
                assert seen_gone_at is not None, "killed stage still listed after 10 s"
                print(f"killed stage gone from status after {seen_gone_at:.3f} s")
                assert seen_gone_at <= DEADLINE, f"status listed the killed stage {seen_gone_at:.2f} s after SIGKILL"
                others = [s for s in STAGES if s != victim]
                assert set(others) <= set(st), st.keys()        # the others keep running and answer
                assert all(procs[s].alive() for s in others) and sim.alive()
                last_out = watch.msgs[OUTPUT[victim]][-1][1]
                n_before = len(watch.msgs[OUTPUT[victim]])
                time.sleep(0.5)                                  # the pipeline stalls (lockstep), re-sends
                # -- restart ----------------------------------------------------------------------
                new = supervisor.start(victim, mesh.args("restarted") + own[victim], logs / "restarted")
                extra.append(new)
                assert wait_until(lambda: victim in _alive_stages(session, timeout=0.3), 60, [new])
                t_alive = time.monotonic()
                assert wait_until(lambda: len(watch.msgs[OUTPUT[victim]]) > n_before, 10, [new]), "no output after restart"
                t_first, first = watch.msgs[OUTPUT[victim]][n_before]
                print(f"outputs back {t_first - t_alive:.3f} s after alive")
                assert t_first - t_alive <= DEADLINE, f"outputs back {t_first - t_alive:.2f} s after the stage was alive"
                st = _stats(session, victim)
                assert st["pid"] == new.popen.pid
                # re-initialised from the latest estimate on the bus, not from zero. The victim's last put goes
                # to each peer over its own link, and a SIGKILL can land between the two: the stage whose cache
                # answers the restarted stage's query may hold one seq less than this watcher, or one more, so
                # "latest" is the watcher's last seq give or take one.
                resumed = st["resumed_from"].get(OUTPUT[victim])
                assert resumed is not None and abs(resumed - last_out["seq"]) <= 1, \
                    (st["resumed_from"], last_out["seq"])
                assert first["seq"] >= last_out["seq"]
                # the run completes with no gap
                assert wait_until(lambda: not sim.alive(), 120, [new]), "run did not finish after the restart"
                assert sim.popen.returncode == 0, sim.tail()
                assert rec.wait_complete(n, 10), f"gaps: {rec.gaps(n)}"
                est = rec.estimates()
                ref = replay_columns(rec.log_columns())
            finally:
                watch.close()
                rec.close()
    finally:
        supervisor.stop_all(list(procs.values()) + extra)
    assert all(np.all(np.isfinite(est[c])) for c in est)
    # continuity: after the restart the estimates stay close to the uninterrupted replay
    k = first["seq"]
    assert np.max(np.abs(est["vx"][k:] - ref["vx"][k:])) < 0.5
    assert np.max(np.abs(est["mu_fl"][k:] - ref["mu_fl"][k:])) < 0.2
    if victim == "tire_force_rls":       # fresh RLS would start from fx = 0 (theta = 0)
        assert abs(first["fx_fl"] - last_out["fx_fl"]) < 0.5 * abs(last_out["fx_fl"]) + 200.0
    if victim == "mu_sp":
        assert abs(first["mu_fl"] - last_out["mu_fl"]) < 0.05


def _client_args(port):
    return ["--config", str(DEPLOY / "client.json5"), "--connect", f"tcp/127.0.0.1:{port}"]


def _start_router(port, logf):
    return subprocess.Popen([sys.executable, str(DEPLOY / "router.py"), "--config", str(DEPLOY / "router.json5"),
                             "--listen", f"tcp/127.0.0.1:{port}"], stdout=logf, stderr=subprocess.STDOUT)


def _stop_router(r):
    if r.poll() is None:
        r.send_signal(signal.SIGINT)
        try:
            r.wait(5)
        except subprocess.TimeoutExpired:
            r.kill()
            r.wait(5)


def _client_conf(port):
    conf = zenoh.Config.from_file(str(DEPLOY / "client.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return conf


def test_sigstop_noticed_within_lease_shipped_config(tmp_path):
    """deploy/router.json5 + client.json5 (their lease): a SIGSTOP'd stage disappears within 1 s."""
    (port,) = free_ports(1)
    logf = open(tmp_path / "router.log", "wb")
    router = _start_router(port, logf)
    procs = []
    try:
        procs = [supervisor.start(s, _client_args(port), tmp_path / "logs") for s in STAGES]
        with zenoh.open(_client_conf(port)) as session:
            assert wait_alive(session, "ego", STAGES, 60)
            time.sleep(0.5)
            victim = procs[1]
            os.kill(victim.popen.pid, signal.SIGSTOP)
            t_stop = time.monotonic()
            try:
                gone_at = seconds_until_unlisted(session, "ego", "state_ckf", t_stop)
                assert gone_at is not None, "hung stage still listed after 10 s"
                print(f"hung stage noticed after {gone_at:.3f} s")
                assert gone_at <= DEADLINE, f"hung stage noticed after {gone_at:.2f} s"
                assert {"tire_force_rls", "mu_sp"} <= _alive_stages(session)
            finally:
                os.kill(victim.popen.pid, signal.SIGCONT)
    finally:
        supervisor.stop_all(procs)
        _stop_router(router)
        logf.close()


def test_router_restart_is_survived(tmp_path):
    """Router restarted mid-run (lockstep, shipped client config): the clients reconnect, the simulator
    re-sends the pending sample, the run completes and every seq comes out."""
    (port,) = free_ports(1)
    logf = open(tmp_path / "router.log", "ab")
    router = _start_router(port, logf)
    log = short_log(tmp_path / "log.csv", "serpentine", duration=4.0)
    n = len(read_log(log)["t"])
    procs = []
    try:
        procs = [supervisor.start(s, _client_args(port), tmp_path / "logs") for s in STAGES]
        with zenoh.open(_client_conf(port)) as session:
            rec = Recorder(session)
            try:
                assert wait_alive(session, "ego", STAGES, 60)
                sim = supervisor.start("sensor_sim", _client_args(port) + [
                    "--log", str(log), "--resend-timeout", "0.3",
                    "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], tmp_path / "logs")
                procs.append(sim)
                assert wait_until(lambda: rec.count("mu") >= 50, 60, procs)
                router.kill()                      # a crash, not a clean stop
                router.wait(10)
                at = rec.count("mu")
                time.sleep(1.0)
                assert all(p.alive() for p in procs), [p.tail() for p in procs if not p.alive()]
                router = _start_router(port, logf)
                assert wait_until(lambda: rec.count("mu") > at + 20, 60, procs[:3]), "pipeline did not continue"
                assert wait_until(lambda: not sim.alive(), 120, procs[:3])
                assert sim.popen.returncode == 0, sim.tail()
                assert rec.wait_complete(n, 15), f"gaps: {rec.gaps(n)}"
                assert STAGES[0] in _alive_stages(session)
            finally:
                rec.close()
    finally:
        supervisor.stop_all(procs)
        _stop_router(router)
        logf.close()
