"""v_X says how much it knows where the wheels only bound it (state_ckf's module docstring, "Beyond the road's
peak"): restarts after gaps while TCS holds every wheel beyond its peak on ice, replayed and measured as
analysis/gap_confidence.py does over every failing case of the gap sweep."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCENARIO = "tcs_ice_pull_away"
Z_SHARE = 0.02      # the share of samples allowed beyond Z_BOUND (the first samples after v_X is measured again)


@pytest.fixture(scope="module")
def gc():
    path = Path(__file__).resolve().parents[1] / "analysis" / "gap_confidence.py"
    spec = importlib.util.spec_from_file_location("gap_confidence", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module", params=["paper_car", "suv"])
def car_log(request, gc):
    car = request.param
    return gc.ev.shipped_cars()[car], gc.ev.simulate_cached(SCENARIO, seed=0, rate_hz=100.0, car=car)


@pytest.mark.parametrize("t0, gap", [(6.0, 0.8), (1.0, 2.0), (4.0, 10.0)])
def test_a_restart_while_tcs_holds_every_wheel_beyond_its_peak_states_its_error(gc, car_log, t0, gap):
    """Restarted from a wheel at 13 % slip that the curve reads at 0.3 %, v_X is up to 1.1 m/s high until a
    wheel rolls freely again. Its standard deviation must cover its largest error (before: 0.03 m/s with 0.6
    to 0.8 m/s off, z 17-26), and few samples may lie beyond 3 of it (before: 5-35 %)."""
    vehicle_file, log = car_log
    est, keep = gc.gapped_replay(log, vehicle_file, t0, gap)
    truth = np.asarray(log["true_vx"])[keep]
    err, std, z = gc.worst_z(est, truth, t0 + gap)
    assert err > 0.5                              # the case is one v_X does not recover from
    assert z <= gc.Z_BOUND, f"the largest error, {err:.3f} m/s, is {z:.1f} standard deviations"
    errs, stds = gc.settled_errors(est, truth, t0 + gap)
    beyond = np.mean(errs > gc.Z_BOUND * stds)
    assert beyond <= Z_SHARE, f"{100 * beyond:.1f} % of the samples beyond {gc.Z_BOUND:g} sd"
