"""The distributed pipeline as real processes over loopback Zenoh (no mocks). Every wait has a timeout."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from services.common.logformat import ESTIMATES, MEASURED, read_log
from vdse.pipeline import supervisor
from vdse.pipeline.recorder import Recorder
from vdse.pipeline.testing import Mesh, max_abs_diff, replay_columns, short_log, wait_alive, wait_until

TOL = 1e-9
STAGES = ("tire_force_rls", "state_ckf", "mu_sp")


@pytest.fixture(scope="module")
def log2s(tmp_path_factory):
    return short_log(tmp_path_factory.mktemp("logs") / "serp2s.csv", "serpentine", duration=2.0)


def vdse(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "vdse.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_lockstep_run_matches_replay(log2s, tmp_path):
    out = tmp_path / "run"
    r = vdse("run", "--log", str(log2s), "--out", str(out))
    assert r.returncode == 0, r.stderr
    est = read_log(out / "estimates.csv", ESTIMATES)
    log = read_log(out / "log.csv")
    src = read_log(log2s)
    assert all(np.array_equal(log[c], src[c]) for c in MEASURED)        # published log == input log
    ref = replay_columns(log)
    assert len(est["t"]) == len(src["t"])
    diff = max_abs_diff(est, ref)
    assert max(diff.values()) <= TOL, {k: v for k, v in diff.items() if v > TOL}
    run = json.loads((out / "run.json").read_text())
    assert run["gaps"] == [] and run["estimated"] == len(src["t"])
    assert (out / "metrics.json").exists()
    # the CLI replay gives the same file, bit for bit
    r = vdse("replay", "--input", str(out / "log.csv"), "--out", str(tmp_path / "replay"))
    assert r.returncode == 0, r.stderr
    rep = read_log(tmp_path / "replay" / "estimates.csv", ESTIMATES)
    assert max(max_abs_diff(est, rep).values()) <= TOL


def test_lockstep_srckf_ss_options(log2s, tmp_path):
    out = tmp_path / "run"
    r = vdse("run", "--log", str(log2s), "--out", str(out), "--filter", "srckf", "--method", "ss",
             "--max-samples", "80")
    assert r.returncode == 0, r.stderr
    est = read_log(out / "estimates.csv", ESTIMATES)
    log = read_log(out / "log.csv")
    assert len(log["t"]) == 80
    diff = max_abs_diff(est, replay_columns(log, "srckf", "ss"))
    assert max(diff.values()) <= TOL
    prov = (out / "provenance.csv").read_text()
    assert "state_ckf:srckf" in prov and "mu_sp:ss" in prov


def test_realtime_500hz_10s_loses_no_sample(tmp_path):
    """500 Hz real time needs the compiled stages: the numpy state filter alone costs ~1.6 ms a sample, so
    its stage falls > 2 s behind within 10 s and (rightly, in real time) skips to the newest inputs."""
    pytest.importorskip("numba", reason="real time at 500 Hz needs --backend numba (pip install -e '.[fast]')")
    log = short_log(tmp_path / "rt.csv", "serpentine", duration=10.0, rate_hz=500.0)
    out = tmp_path / "run"
    r = vdse("run", "--log", str(log), "--out", str(out), "--realtime", "--rate", "500", "--backend", "numba",
             timeout=400)
    assert r.returncode == 0, r.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["mode"] == "realtime" and run["samples"] == 5001
    assert run["gaps"] == [], f"lost samples: {run['gaps'][:20]}"
    assert run["estimated"] == 5001


def _start_chain(mesh, log_dir, mu_method="sp", names=("tire_force_rls", "state_ckf", "mu_sp")):
    own = {"tire_force_rls": [], "state_ckf": [], "mu_sp": ["--method", mu_method]}
    return [supervisor.start(n, mesh.args(n) + own[n], log_dir) for n in names]




def test_swap_mu_sp_for_ss_mid_run(log2s, tmp_path):
    from services.mu_sp.core import make_friction_estimator
    from services.state_ckf.core import make_state_filter
    from services.tire_force_rls.core import TireForceRLS
    from services.common.logformat import per_wheel
    MU_KEYS = per_wheel("mu") + per_wheel("mu_lo") + per_wheel("mu_hi")
    from services.common.params import load_vehicle

    mesh = Mesh(["test", "tire_force_rls", "state_ckf", "mu_sp", "mu_ss", "sensor_sim"])
    logs = tmp_path / "logs"
    procs = _start_chain(mesh, logs)
    try:
        with zenoh.open(mesh.config("test")) as session:
            rec = Recorder(session)
            try:
                assert wait_alive(session, "ego", STAGES, 30)
                sim = supervisor.start("sensor_sim", mesh.args("sensor_sim") + [
                    "--log", str(log2s), "--resend-timeout", "0.3",
                    "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], logs)
                procs.append(sim)
                assert wait_until(lambda: rec.count("mu") >= 60, 60, procs[:3])
                old = procs[2]
                assert supervisor.stop(old) == 0
                procs.append(supervisor.start("mu_sp", mesh.args("mu_ss") + ["--method", "ss"], logs / "ss"))
                assert wait_until(lambda: not sim.alive(), 120, [procs[0], procs[1], procs[4]]), "run did not finish"
                assert sim.popen.returncode == 0, sim.tail()
                n = len(read_log(log2s)["t"])
                assert rec.wait_complete(n, 10), f"gaps: {rec.gaps(n)}"
                prov = rec.provenance()
                est = rec.estimates()
                log = rec.log_columns()
            finally:
                rec.close()
    finally:
        supervisor.stop_all(procs)
    impls = [p["mu_impl"] for p in prov]
    s = impls.index("mu_sp:ss")
    assert s >= 60 and set(impls[:s]) == {"mu_sp:sp"} and set(impls[s:]) == {"mu_sp:ss"}
    assert [p["seq"] for p in prov] == list(range(n))
    # reference: the cores chained in-process, SP until sample s, a fresh SS estimator from sample s on
    veh = load_vehicle()
    rls, ckf = TireForceRLS(veh), make_state_filter("asrckf", veh)
    sp, ss = make_friction_estimator("sp", veh), make_friction_estimator("ss", veh)
    rs, cs, ms = rls.initial_state(), ckf.initial_state(), sp.initial_state()
    from vdse.estimator import estimates_from_messages
    last = None
    states, mus = [], []
    for k in range(n):
        sensors = {c: float(log[c][k]) for c in MEASURED}
        rs, f = rls.step(rs, sensors)
        cin = {**sensors, **f, **({m: last[m] for m in MU_KEYS} if last else {})}
        cs, st = ckf.step(cs, cin)
        if k == s:
            ms = ss.initial_state()
        ms, mu = (sp if k < s else ss).step(ms, st)
        last = mu
        states.append(st)
        mus.append(mu)
    ref = estimates_from_messages(states, mus)
    diff = max_abs_diff(est, {c: np.array(v) for c, v in ref.items()})
    first = int(np.argmax(np.abs(est["vx"] - np.array(ref["vx"])) > TOL))
    assert max(diff.values()) <= TOL, (s, first, {k: v for k, v in diff.items() if v > TOL})


def test_external_source_drives_the_estimator_stages(log2s, tmp_path):
    """A source written here with plain zenoh + msgpack, vehicle id 'car7', waits for each mu (lockstep).
    Bad messages injected between the good ones are rejected and counted and change nothing."""
    mesh = Mesh(["test", "tire_force_rls", "state_ckf", "mu_sp"])
    procs = [supervisor.start(n, mesh.args(n) + ["--vehicle-id", "*"], tmp_path / "logs") for n in STAGES]
    log = read_log(log2s)
    n = 60
    mus = {}
    try:
        with zenoh.open(mesh.config("test")) as session:
            got = []
            sub = session.declare_subscriber("vdse/car7/mu", lambda s: got.append(s.payload.to_bytes()))
            pub = session.declare_publisher("vdse/car7/sensors", encoding=zenoh.Encoding("application/msgpack"),
                                            congestion_control=zenoh.CongestionControl.BLOCK,
                                            reliability=zenoh.Reliability.RELIABLE)
            assert wait_alive(session, "car7", STAGES, 30)   # matches the tokens vdse/*/alive/<stage>
            time.sleep(0.3)
            for k in range(n):
                msg = {c: float(log[c][k]) for c in MEASURED}
                msg.update(seq=k, schema=1, stage="external")
                if k % 10 == 5:   # invalid variants of the same sample first
                    pub.put(b"\xc1garbage")
                    pub.put(msgpack.packb({**msg, "ax": float("nan")}))
                    pub.put(msgpack.packb({**msg, "steer": 3.0}))
                    pub.put(msgpack.packb({**msg, "yaw_rate": "fast"}))
                pub.put(msgpack.packb(msg))
                end, resend = time.monotonic() + 20, time.monotonic() + 1.0
                while k not in mus:
                    assert time.monotonic() < end, f"no mu for sample {k}"
                    if time.monotonic() > resend:    # lockstep source: re-send the pending sample
                        pub.put(msgpack.packb(msg))
                        resend = time.monotonic() + 1.0
                    while got:
                        m = msgpack.unpackb(got.pop(0))
                        mus[m["seq"]] = m
                    time.sleep(0.002)
            from vdse.pipeline.status import collect
            # the bad messages are checked by the stage's main thread after the good ones (a flood must not
            # delay valid samples: docs/reliability.md), so their counts may trail the last mu by a little
            deadline = time.monotonic() + 10.0
            while True:
                st = collect(session, "*", 2.0)
                rej = st.get("car7", {}).get("tire_force_rls", {}).get("rejected", {})
                if sum(rej.values()) >= 24 or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            sub.undeclare()
            pub.undeclare()
    finally:
        codes = supervisor.stop_all(procs)
    assert sorted(mus) == list(range(n))
    assert all(m["stage"] == "mu_sp" and m["impl"] == "mu_sp:sp" for m in mus.values())
    ref = replay_columns({c: log[c][:n] for c in log})
    for c in [c for c in ESTIMATES if c.startswith("mu")]:
        assert np.max(np.abs(np.array([mus[k][c] for k in range(n)]) - ref[c])) <= TOL
    rls = st["car7"]["tire_force_rls"]
    assert rls["rejected"] == {"malformed": 6, "not_finite": 6, "out_of_range": 6, "wrong_type": 6}
    assert rls["processed"] == n and rls["published"] >= n
    assert set(st["car7"]) >= set(STAGES) and st["car7"]["mu_sp"]["processed"] == n
    assert all(c == 0 for c in codes.values()), codes


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_every_process_exits_when_asked(sig, log2s, tmp_path):
    mesh = Mesh(["test", *STAGES, "sensor_sim"])
    procs = [supervisor.start(n, mesh.args(n), tmp_path / "logs") for n in STAGES]
    # the simulator alone in lockstep, waiting forever for a mu that never comes (mu_sp not started yet)
    procs.append(supervisor.start("sensor_sim", mesh.args("sensor_sim") + ["--log", str(log2s)], tmp_path / "logs"))
    with zenoh.open(mesh.config("test")) as session:
        assert wait_alive(session, "ego", STAGES + ("sensor_sim",), 30)
    time.sleep(0.5)   # let samples flow (the chain runs, the sim waits/re-sends)
    for p in procs:
        t0 = time.monotonic()
        p.popen.send_signal(sig)
        try:
            rc = p.popen.wait(2.0)
        except subprocess.TimeoutExpired:
            p.popen.kill()
            p.popen.wait(5)
            pytest.fail(f"{p.name} did not exit within 2 s of {sig.name}")
        assert time.monotonic() - t0 <= 2.0
        assert rc in (0, 130), (p.name, rc, p.tail())


def test_status_lists_stages(log2s, tmp_path):
    mesh = Mesh(["test", "mu_sp", "status"])
    procs = [supervisor.start("mu_sp", mesh.args("mu_sp") + ["--vehicle-id", "v1", "--method", "ss"], tmp_path)]
    try:
        with zenoh.open(mesh.config("test")) as session:
            assert wait_alive(session, "v1", ["mu_sp"], 30)
        r = vdse("status", "--connect", f"tcp/127.0.0.1:{mesh.port['mu_sp']}", timeout=60)
        assert r.returncode == 0, r.stderr
        assert "vehicle v1" in r.stdout and "mu_sp:ss" in r.stdout
    finally:
        supervisor.stop_all(procs)


def test_stage_reports_bad_vehicle_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nmass = -1\n")
    r = subprocess.run([sys.executable, "-m", "services.tire_force_rls", "--vehicle", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "vehicle.mass" in r.stderr


def test_run_scenario_through_the_simulator_service(tmp_path):
    out = tmp_path / "run"
    r = vdse("run", "--scenario", "split_accel_brake", "--max-samples", "150", "--seed", "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    log = read_log(out / "log.csv")
    assert len(log["t"]) == 150 and "true_vx" in log
    est = read_log(out / "estimates.csv", ESTIMATES)
    assert max(max_abs_diff(est, replay_columns(log)).values()) <= TOL
    metrics = json.loads((out / "metrics.json").read_text())
    assert "state" in metrics and metrics["state"]["vx_rmse"] >= 0
    # the summary table, not the metrics JSON
    assert "vx [m/s]" in r.stdout and f"{metrics['state']['vx_rmse']:.4g}" in r.stdout and "{" not in r.stdout


def test_run_fails_loudly_naming_a_dead_stage(log2s, tmp_path):
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "vdse.cli", "run", "--input", str(log2s), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: (out / "pids.json").exists(), 60), "the stages did not start"
        pid = json.loads((out / "pids.json").read_text())["tire_force_rls"]
        os.kill(pid, signal.SIGKILL)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1
    assert f"stage tire_force_rls died (exit code {-signal.SIGKILL})" in err, err


@pytest.mark.parametrize("toml,key", [("[vehicle]\nmass = -3\n", "vehicle.mass"),
                                      ("[rls]\nforgetting = 5.0\n", "rls.forgetting")])
def test_run_rejects_bad_vehicle_file_upfront(log2s, tmp_path, toml, key):
    """Every section a stage reads is checked before any stage starts (no output folder, exit 2)."""
    veh = tmp_path / "veh.toml"
    veh.write_text(toml)
    r = vdse("run", "--log", str(log2s), "--out", str(tmp_path / "run"), "--vehicle", str(veh), timeout=60)
    assert r.returncode == 2 and key in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_vdse_run_stops_its_stages_when_asked(sig, tmp_path):
    log = short_log(tmp_path / "long.csv", duration=20.0)
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "vdse.cli", "run", "--log", str(log), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 180      # an empty compile cache on a loaded 2-core machine: 60 s measured
        while time.monotonic() < end:
            pids = json.loads((out / "pids.json").read_text()) if (out / "pids.json").exists() else {}
            if "sensor_sim" in pids:
                break
            time.sleep(0.1)
        assert "sensor_sim" in pids, "the run did not start"
        time.sleep(1.0)
        t0 = time.monotonic()
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
        # stopping is bounded by the escalation (the simulator SIGINT/SIGTERM/SIGKILL 1 s apart, then every stage
        # 2 s apart: ~10 s); 20 s is the margin of a loaded 2-core machine, where 4.2 s was measured
        assert time.monotonic() - t0 <= 20.0, err
        assert p.returncode == 130, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    for name, pid in pids.items():
        try:
            os.kill(pid, 0)
            alive = not open(f"/proc/{pid}/stat").read().split()[2] == "Z"
        except (ProcessLookupError, FileNotFoundError):
            alive = False
        assert not alive, f"{name} (pid {pid}) still running after vdse run stopped"


@pytest.mark.parametrize("script,opt", [("vdse-sensor-sim", "--scenario"), ("vdse-tire-force-rls", "--vehicle-id"),
                                        ("vdse-state-ckf", "--filter"), ("vdse-mu-sp", "--method")])
def test_console_scripts(script, opt):
    exe = Path(sys.executable).parent / script
    if not exe.exists():
        pytest.skip(f"{script} not installed next to {sys.executable}")
    r = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for flag in ("--mode", "--connect", "--listen", "--config", "--vehicle-id", "--vehicle", opt):
        assert flag in r.stdout


@pytest.mark.parametrize("poll", [[], ["--poll-ms", "5"]], ids=["callbacks", "poll-5ms"])
def test_one_process_per_stage_serves_two_vehicles(poll, log2s, tmp_path):
    """Wildcard stages ('*') keep one core state per vehicle; two simulators drive car1 and car2 at once
    (car2 with another seed's log); each vehicle's estimates equal its own replay. The same with the
    stages in poll mode (inputs drained in bursts by the main thread instead of Zenoh's callbacks)."""
    log_b = short_log(tmp_path / "b.csv", "lane_change", duration=1.0, seed=5)
    mesh = Mesh(["test", *STAGES, "sim1", "sim2"])
    logs = tmp_path / "logs"
    procs = [supervisor.start(n, mesh.args(n) + ["--vehicle-id", "*"] + poll, logs) for n in STAGES]
    try:
        with zenoh.open(mesh.config("test")) as session:
            recs = {v: Recorder(session, v) for v in ("car1", "car2")}
            try:
                assert wait_alive(session, "car1", STAGES, 30)
                for v, name, lg in (("car1", "sim1", log2s), ("car2", "sim2", log_b)):
                    procs.append(supervisor.start("sensor_sim", mesh.args(name) + [
                        "--vehicle-id", v, "--log", str(lg), "--resend-timeout", "0.5",
                        "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], logs / v))
                for p in procs[3:]:
                    assert p.popen.wait(120) == 0, p.tail()
                for v, lg in (("car1", log2s), ("car2", log_b)):
                    n = len(read_log(lg)["t"])
                    assert recs[v].wait_complete(n, 10), recs[v].gaps(n)
                    est = recs[v].estimates()
                    assert max(max_abs_diff(est, replay_columns(recs[v].log_columns())).values()) <= TOL, v
                from vdse.pipeline.status import collect
                st = collect(session, "*", 2.0)
            finally:
                for r in recs.values():
                    r.close()
    finally:
        supervisor.stop_all(procs)
    assert {"car1", "car2"} <= set(st)
    assert st["car2"]["state_ckf"]["processed"] == len(read_log(log_b)["t"])
    if poll:
        assert "polled every 5 ms" in (logs / "state_ckf.log").read_text()


@pytest.mark.parametrize("value", ["-1", "1001", "fast"])
def test_stage_rejects_a_bad_poll_period(value):
    r = subprocess.run([sys.executable, "-m", "services.state_ckf", "--poll-ms", value],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--poll-ms" in r.stderr, r.stderr


def test_core_plugin_option(log2s, tmp_path):
    mesh = Mesh(["test", *STAGES, "sensor_sim"])
    logs = tmp_path / "logs"
    procs = [supervisor.start(n, mesh.args(n), logs) for n in STAGES[:2]]
    procs.append(supervisor.start("mu_sp", mesh.args("mu_sp") + ["--core", "vdse.pipeline.testing:constant_mu_core"],
                                  logs))
    try:
        with zenoh.open(mesh.config("test")) as session:
            rec = Recorder(session)
            try:
                assert wait_alive(session, "ego", STAGES, 30)
                sim = supervisor.start("sensor_sim", mesh.args("sensor_sim") + [
                    "--log", str(log2s), "--max-samples", "30",
                    "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], logs)
                procs.append(sim)
                assert sim.popen.wait(60) == 0, sim.tail()
                assert rec.wait_complete(30, 10)
                est, prov = rec.estimates(), rec.provenance()
            finally:
                rec.close()
    finally:
        supervisor.stop_all(procs)
    assert np.all(est["mu_fl"] == 0.5) and np.all(est["mu_valid_rr"] == 1.0)
    assert prov[0]["mu_impl"] == "mu_sp:sp:vdse.pipeline.testing:constant_mu_core"
