"""The compile cache follows edits: a kernel that calls a function of another module is compiled anew when
that callee's source changes (numba's own file cache checks only the caller's file; services/common/jit.py
puts a hash of the caller's whole import closure into the cache key)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.common import jit

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
from services.tire_force_rls.core import TireForceRLS
rls = TireForceRLS()
st = rls.initial_state()
_, out = rls.step(st, {"t": 0.0, "steer": 0.0, "ax": 0.0, "ay": 0.0, "yaw_rate": 0.0,
                       **{f"omega_{w}": 30.0 for w in ("fl", "fr", "rl", "rr")},
                       **{f"torque_{w}": 0.0 for w in ("fl", "fr", "rl", "rr")}})
print(repr(out["fz_fl"]))
"""


def _run(tree: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR="")
    env.pop("NUMBA_DISABLE_JIT", None)
    r = subprocess.run([sys.executable, "-c", PROBE], cwd=tree, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return float(r.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not jit.COMPILED, reason="the cache exists only for compiled kernels")
def test_editing_a_callee_in_another_module_recompiles_its_caller(tmp_path):
    tree = tmp_path / "tree"
    for pkg in ("services",):
        shutil.copytree(ROOT / pkg, tree / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    before = _run(tree)
    assert _run(tree) == before                       # second run: loaded from the cache, same result
    cached = list((tree / "services" / "tire_force_rls" / "__pycache__").glob("core.rls_step_*.nbi"))
    assert cached, "rls_step was not cached"
    # edit the callee (vertical_load, in services/common/vehicle.py), not the caller (rls_step)
    vehicle = tree / "services" / "common" / "vehicle.py"
    src = vehicle.read_text()
    edited = src.replace("    return static + long_transfer + lat_transfer\n",
                         "    return static + long_transfer + lat_transfer + 1000.0\n")
    assert edited != src
    vehicle.write_text(edited)
    after = _run(tree)
    assert after == pytest.approx(before + 1000.0, abs=1e-9), (before, after)


def test_source_hash_covers_the_import_closure():
    """The hash of a stage core changes with any module it imports, directly or not."""
    closure = jit._imports("services.tire_force_rls.core",
                           (ROOT / "services" / "tire_force_rls" / "core.py").read_text())
    assert "services.common.vehicle" in closure and "services.common.layout" in closure
    assert jit.source_hash("services.tire_force_rls.core") != jit.source_hash("services.common.vehicle")


UNCOMPILED = """
import sys, numpy as np
from services.sensor_sim.core import load_scenario, simulate
from vdse.estimator import Estimator
import dataclasses
log = simulate(dataclasses.replace(load_scenario("split_accel_brake"), duration=6.0), rate_hz=100.0, seed=1)
np.savez(sys.argv[1], **Estimator().replay(log))
"""


def test_uncompiled_run_equals_compiled(tmp_path):
    """NUMBA_DISABLE_JIT=1 runs the same code as plain Python (for debugging): over 600 samples of hard
    acceleration and braking the estimates agree with the compiled run to rounding (libm and LLVM may round
    a transcendental function differently in the last bit; the filter is stable, so that does not grow).
    Bound: 1e-9 relative, and the same validity flags."""
    import numpy as np
    from vdse.pipeline.testing import compiled_and_uncompiled
    out = compiled_and_uncompiled(UNCOMPILED, tmp_path)
    a, b = out["compiled"], out["plain"]
    for c in a.files:
        if c.startswith("mu_valid"):
            np.testing.assert_array_equal(a[c], b[c], err_msg=c)
        else:
            np.testing.assert_allclose(a[c], b[c], rtol=1e-9, atol=1e-9, err_msg=c)
