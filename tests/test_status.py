"""`vdse status` finds the stages of a `vdse run` on its host by itself, answers the same on every call, and
exits 1 when it finds nothing."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time


from vdse.pipeline.status import format_table

STAGES = ("tire_force_rls", "state_ckf", "mu_sp")


def _status(env, *args, timeout=60):
    return subprocess.run([sys.executable, "-m", "vdse", "status", *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_nothing_found_exits_1(tmp_path):
    env = dict(os.environ, VDSE_RUNS_DIR=str(tmp_path / "runs"))
    r = _status(env)
    assert r.returncode == 1
    assert "no live `vdse run`" in r.stderr
    assert "Traceback" not in r.stderr


def test_run_folder_without_endpoints_is_one_line(tmp_path):
    r = _status(dict(os.environ), "--run", str(tmp_path))
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "endpoints.json" in r.stderr


def test_columns_align():
    st = {"ego": {"state_ckf": {"impl": "state_ckf:asrckf", "mode": "realtime", "received": {"sensors": 12},
                                "processed": 12, "published": 12},
                  "mu_sp": {"impl": "mu_sp:sp", "mode": "lockstep", "processed": 123456, "published": 1}}}
    lines = format_table(st).splitlines()
    header, rule, *rows = lines[1:]
    starts = [i for i, c in enumerate(rule) if c == "-" and (i == 0 or rule[i - 1] == " ")]
    for row in rows:       # every column of every row starts where its header's rule starts
        for a in starts[1:]:
            assert row[a - 1] == " ", (row, a)


def test_finds_a_live_run_with_no_flags(tmp_path):
    env = dict(os.environ, VDSE_RUNS_DIR=str(tmp_path / "runs"))
    run = subprocess.Popen([sys.executable, "-m", "vdse", "run", "--scenario", "serpentine", "--realtime",
                            "--out", str(tmp_path / "out"), "--progress", "never"], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        seen = None
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:       # the run's stages take a few s to start on a loaded machine
            r = _status(env, "--json")
            if r.returncode == 0:
                st = json.loads(r.stdout).get("ego", {})
                if all(s in st for s in STAGES):
                    seen = st
                    break
            time.sleep(1.0)
        assert seen is not None, "vdse status never listed the run's three stages"
        again = [set(json.loads(_status(env, "--json").stdout).get("ego", {})) for _ in range(3)]
        for names in again:                       # the same stages on every call
            assert set(STAGES) <= names
        assert (tmp_path / "runs").is_dir() and list((tmp_path / "runs").glob("*.json"))
    finally:
        os.killpg(run.pid, signal.SIGINT)
        run.wait(60)
    assert not list((tmp_path / "runs").glob("*.json")), "the run did not remove its entry"
