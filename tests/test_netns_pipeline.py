"""Several hosts: the router and the stages in separate Linux network namespaces joined by veth pairs,
with the shipped multi-host deployment (deploy/secure: the router listens on every interface, so it
authenticates; credentials made by make_credentials.py in a temporary folder, each process its own user).

    ns A (router, deploy/router.py + secure router.json5)   10.77.1.1 / 10.77.2.1 / 10.77.3.1
    ns B (tire_force_rls, state_ckf; their user's config)    10.77.1.2  --veth-->  A
    ns C (mu_sp, sensor_sim; their user's config)            10.77.2.2  --veth-->  A
    this test's namespace (recorder, vdse status; monitor)   10.77.3.2  --veth-->  A

B and C have no route to each other: every message crosses the router. The lockstep run must give the
same estimates as the replay with no gap. Needs root (CAP_SYS_ADMIN/CAP_NET_ADMIN) and `ip`; skipped with
the reason otherwise. The namespaces (and with them the veth ends) are deleted in a finally.
"""
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from services.common.logformat import read_log
from vdse.pipeline import supervisor
from vdse.pipeline.recorder import Recorder
from vdse.pipeline.status import collect
from vdse.pipeline.testing import max_abs_diff, replay_columns, short_log, wait_alive

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
sys.path.insert(0, str(DEPLOY / "secure"))
import make_credentials  # noqa: E402
STAGES = ("tire_force_rls", "state_ckf", "mu_sp")
TAG = f"{os.getpid() % 100000}"
NS = {"A": f"vdseA{TAG}", "B": f"vdseB{TAG}", "C": f"vdseC{TAG}"}


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def _veth(a_ns, a_if, a_addr, b_ns, b_if, b_addr):
    """A veth pair a_if (in a_ns, None = this namespace) <-> b_if (in b_ns), both /24, up."""
    _ip("link", "add", a_if, "type", "veth", "peer", "name", b_if)
    for ns, ifc, addr in ((a_ns, a_if, a_addr), (b_ns, b_if, b_addr)):
        pre = ["-n", ns] if ns else []
        if ns:
            _ip("link", "set", ifc, "netns", ns)
        _ip(*pre, "addr", "add", f"{addr}/24", "dev", ifc)
        _ip(*pre, "link", "set", ifc, "up")


def _make_topology():
    for ns in NS.values():
        _ip("netns", "add", ns)
        _ip("-n", ns, "link", "set", "lo", "up")
    _veth(NS["A"], f"ab{TAG}", "10.77.1.1", NS["B"], f"ba{TAG}", "10.77.1.2")
    _veth(NS["A"], f"ac{TAG}", "10.77.2.1", NS["C"], f"ca{TAG}", "10.77.2.2")
    _veth(NS["A"], f"ar{TAG}", "10.77.3.1", None, f"ra{TAG}", "10.77.3.2")


def _cleanup():
    for ns in NS.values():
        _ip("netns", "del", ns, check=False)
    _ip("link", "del", f"ra{TAG}", check=False)     # gone with ns A already; just in case


def _can_make_namespaces() -> str:
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    probe = f"vdseprobe{TAG}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"cannot create network namespaces here (`ip netns add` failed: {r.stderr.strip()})"
    _ip("netns", "del", probe, check=False)
    return ""


def _start_in(ns, name, argv, logs):
    logs.mkdir(parents=True, exist_ok=True)
    path = logs / f"{name}.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    with open(path, "ab") as fh:     # `ip netns exec` execs the command: the pid is the python process
        p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], stdout=fh,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=str(ROOT))
    return supervisor.Proc(name, p, path, argv)


def _client(cfg, user, router_addr):
    return ["--config", str(cfg[user]), "--connect", f"tcp/{router_addr}:7447"]


def test_pipeline_across_network_namespaces(tmp_path):
    why = _can_make_namespaces()
    if why:
        pytest.skip(why)
    log = short_log(tmp_path / "log.csv", "serpentine", duration=1.0)
    n = len(read_log(log)["t"])
    logs = tmp_path / "logs"
    cfg = make_credentials.make(tmp_path / "secure", "tcp/10.77.3.1:7447")
    procs = []
    try:
        _make_topology()
        # B cannot reach C directly (no forwarding, no route): only through the router's application
        assert _ip("netns", "exec", NS["B"], "ping", "-c1", "-W1", "10.77.2.2", check=False).returncode != 0
        router = _start_in(NS["A"], "router", [str(DEPLOY / "router.py"), "--config", str(cfg["router"])],
                           logs)
        procs.append(router)
        for s, ns, addr in (("tire_force_rls", "B", "10.77.1.1"), ("state_ckf", "B", "10.77.1.1"),
                            ("mu_sp", "C", "10.77.2.1")):
            procs.append(_start_in(NS[ns], s, ["-m", supervisor.MODULES[s], *_client(cfg, s, addr)], logs))
        conf = zenoh.Config.from_file(str(cfg["monitor"]))
        with zenoh.open(conf) as session:
            rec = Recorder(session)
            try:
                assert wait_alive(session, "ego", STAGES, 60), [p.tail() for p in procs]
                sim = _start_in(NS["C"], "sensor_sim", ["-m", "services.sensor_sim", *_client(cfg, "sensor_source", "10.77.2.1"),
                                                        "--log", str(log), "--resend-timeout", "0.5",
                                                        "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], logs)
                procs.append(sim)
                assert sim.popen.wait(180) == 0, sim.tail()
                assert rec.wait_complete(n, 15), f"gaps: {rec.gaps(n)}"
                est, ref = rec.estimates(), replay_columns(rec.log_columns())
                end = time.monotonic() + 20
                while True:      # a stats reply can miss one query's timeout on a loaded host: retry
                    st = collect(session, "ego", 2.0).get("ego", {})
                    if all("processed" in st.get(s, {}) for s in STAGES) or time.monotonic() > end:
                        break
                where = {p.name: _ip("netns", "identify", str(p.popen.pid)).stdout.strip()
                         for p in procs if p.alive()}
            finally:
                rec.close()
    finally:
        supervisor.stop_all(procs)
        _cleanup()
    assert max(max_abs_diff(est, ref).values()) <= 1e-9
    assert all(st[s]["processed"] == n for s in STAGES), {s: st[s]["processed"] for s in STAGES}
    assert where == {"router": NS["A"], "tire_force_rls": NS["B"], "state_ckf": NS["B"], "mu_sp": NS["C"]}, where
    assert not [ns for ns in NS.values() if ns in _ip("netns", "list").stdout]
