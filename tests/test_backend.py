"""The numba backend through the product paths: `vdse replay --backend numba` equals the numpy reference
to 1e-9, and a distributed lockstep run on the numba backend equals its replay exactly."""
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("numba")

from services.sensor_sim.core import load_scenario, simulate  # noqa: E402
from services.common.logformat import ESTIMATES, MEASURED, TRUTH, read_log, write_csv  # noqa: E402


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    log = simulate(load_scenario("split_accel_brake"), rate_hz=100.0, seed=3)
    n = 700                                     # through the hard braking and the locked wheel
    p = tmp_path_factory.mktemp("log") / "log.csv"
    write_csv(p, {c: log[c][:n] for c in MEASURED + TRUTH}, MEASURED + TRUTH)
    return p


def _replay(log, out, backend, *extra):
    r = subprocess.run([sys.executable, "-m", "vdse", "replay", "--input", str(log), "--out", str(out),
                        "--backend", backend, *extra], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return read_log(out / "estimates.csv", required=ESTIMATES)


@pytest.mark.parametrize("extra", [(), ("--state-filter", "srckf", "--mu-method", "ss")])
def test_numba_replay_equals_numpy_reference(short_log, tmp_path, extra):
    a = _replay(short_log, tmp_path / "np", "numpy", *extra)
    b = _replay(short_log, tmp_path / "nb", "numba", *extra)
    for c in ESTIMATES:
        np.testing.assert_allclose(b[c], a[c], rtol=1e-9, atol=1e-9, err_msg=c)


def test_distributed_numba_run_equals_its_replay(short_log, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "vdse", "run", "--log", str(short_log), "--out", str(out),
                        "--backend", "numba"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    dist = read_log(out / "estimates.csv", required=ESTIMATES)
    rep = _replay(short_log, tmp_path / "rep", "numba")
    assert len(dist["t"]) == len(rep["t"])
    for c in ESTIMATES:
        np.testing.assert_allclose(dist[c], rep[c], rtol=1e-9, atol=1e-9, err_msg=c)
