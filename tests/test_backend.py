"""The numba backend through the product paths: the replay on the compiled kernels (what `vdse replay`
always runs) equals the numpy reference to 1e-9, and a distributed lockstep run (compiled stages) equals
its `vdse replay` exactly."""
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


def _replay(log, out, *extra):
    r = subprocess.run([sys.executable, "-m", "vdse", "replay", "--input", str(log), "--out", str(out), *extra],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return read_log(out / "estimates.csv", required=ESTIMATES)


@pytest.mark.parametrize("methods", [("asrckf", "sp"), ("srckf", "ss")])
def test_numba_replay_equals_numpy_reference(short_log, tmp_path, methods):
    from vdse.commands.replay import replay_log
    log = read_log(short_log)
    a = replay_log(log, None, *methods, backend="numpy")
    b = replay_log(log, None, *methods, backend="numba")
    for c in ESTIMATES:
        np.testing.assert_allclose(b[c], a[c], rtol=1e-9, atol=1e-9, err_msg=c)
    # and the command line runs the compiled kernels, whatever --backend says
    cli = _replay(short_log, tmp_path / "cli", "--state-filter", methods[0], "--mu-method", methods[1],
                  "--backend", "numpy")
    for c in ESTIMATES:
        assert np.array_equal(cli[c], b[c]), c


def test_distributed_numba_run_equals_its_replay(short_log, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "vdse", "run", "--input", str(short_log), "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    dist = read_log(out / "estimates.csv", required=ESTIMATES)
    rep = _replay(short_log, tmp_path / "rep")
    assert len(dist["t"]) == len(rep["t"])
    for c in ESTIMATES:
        np.testing.assert_allclose(dist[c], rep[c], rtol=1e-9, atol=1e-9, err_msg=c)
