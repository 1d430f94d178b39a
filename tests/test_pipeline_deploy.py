"""deploy/: the json5 configs load; a Python router with the stages as clients runs the pipeline;
a hung (SIGSTOP'd) stage is noticed through its liveliness token within a few lease periods."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from services.common.zconfig import free_ports
from services.common.logformat import read_log
from vdse.pipeline import supervisor
from vdse.pipeline.recorder import Recorder
from vdse.pipeline.testing import max_abs_diff, replay_columns, short_log, wait_alive, wait_listening

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
STAGES = ("tire_force_rls", "state_ckf", "mu_sp")


@pytest.mark.parametrize("name", ["single-host", "router", "client"])
def test_configs_load_with_short_lease(name):
    c = zenoh.Config.from_file(str(DEPLOY / f"{name}.json5"))
    assert json.loads(c.get_json("transport/link/tx/lease")) <= 1000
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def test_systemd_units_reference_console_scripts():
    unit = (DEPLOY / "systemd" / "vdse-stage@.service").read_text()
    assert "ExecStart=/opt/vdse/venv/bin/vdse-%i" in unit and "KillSignal=SIGINT" in unit


def client_args(port):
    return ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--cfg", "transport/link/tx/lease:1000"]


def test_router_with_client_stages(tmp_path):
    (port,) = free_ports(1)
    router = subprocess.Popen([sys.executable, str(DEPLOY / "router.py"), "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = short_log(tmp_path / "log.csv", duration=0.8)
    procs = []
    try:
        # the test's own session is a client without retry: it must not come before the router listens
        assert wait_listening(port, 60), "the router never listened"
        procs = [supervisor.start(s, client_args(port), tmp_path / "logs") for s in STAGES]
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        with zenoh.open(conf) as session:
            rec = Recorder(session)
            try:
                assert wait_alive(session, "ego", STAGES, 30)
                sim = supervisor.start("sensor_sim", client_args(port) + [
                    "--log", str(log), "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], tmp_path / "logs")
                procs.append(sim)
                assert sim.popen.wait(120) == 0, sim.tail()
                n = len(read_log(log)["t"])
                assert rec.wait_complete(n, 10), rec.gaps(n)
                est = rec.estimates()
                ref = replay_columns(rec.log_columns())
                assert max(max_abs_diff(est, ref).values()) <= 1e-9

                # a hung stage: SIGSTOP -> its token is gone after the (1 s) lease
                ckf = procs[1]
                os.kill(ckf.popen.pid, signal.SIGSTOP)
                t0 = time.monotonic()
                try:
                    gone = False
                    while time.monotonic() - t0 < 8:
                        keys = {str(r.ok.key_expr) for r in session.liveliness().get("vdse/ego/alive/*", timeout=0.5)
                                if r.ok is not None}
                        if "vdse/ego/alive/state_ckf" not in keys:
                            gone = True
                            break
                        time.sleep(0.1)
                    assert gone, "hung stage still alive after 8 s"
                    assert time.monotonic() - t0 < 4.0     # lease 1 s (+ detection and query latency)
                finally:
                    os.kill(ckf.popen.pid, signal.SIGCONT)
            finally:
                rec.close()
    finally:
        supervisor.stop_all(procs)
        router.send_signal(signal.SIGINT)
        try:
            out, _ = router.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            router.kill()
            out, _ = router.communicate()
        assert router.returncode == 0, out
        assert "router stopped" in out
