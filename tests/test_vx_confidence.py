"""v_X says how much it knows where the wheels only bound it (state_ckf's module docstring, "Beyond the road's
peak"): restarts after gaps while TCS holds every wheel beyond its peak on ice. The figures over every failing
case of the gap sweep are analysis/gap_confidence.py's."""
import numpy as np
import pytest

from vdse import evaluation as ev
from vdse.estimator import Estimator
from vdse.pipeline.faults import with_gap

SCENARIO = "tcs_ice_pull_away"
SETTLE = 2.0        # s after the gap's end, as the gap sweep counts
Z_MAX = 3.0         # |error| / vx_std beyond which a consistent filter's sample is rare (0.3 %)
Z_SHARE = 0.02      # ... the share of samples allowed beyond it (the first samples after v_X is measured again)


@pytest.fixture(scope="module", params=["paper_car", "suv"])
def car_log(request):
    car = request.param
    return ev.shipped_cars()[car], ev.simulate_cached(SCENARIO, seed=0, rate_hz=100.0, car=car)


@pytest.mark.parametrize("t0, gap", [(6.0, 0.8), (1.0, 2.0), (4.0, 10.0)])
def test_a_restart_while_tcs_holds_every_wheel_beyond_its_peak_states_its_error(car_log, t0, gap):
    """Restarted from a wheel at 13 % slip that the curve reads at 0.3 %, v_X is up to 1.1 m/s high until a
    wheel rolls freely again. Its standard deviation must cover its largest error (before: 0.03 m/s with 0.6
    to 0.8 m/s off, z 17-26), and few samples may lie beyond 3 of it (before: 5-35 %)."""
    vehicle_file, log = car_log
    gapped, keep = with_gap(log, t0, gap)
    est = Estimator(vehicle_file=vehicle_file).replay(gapped)
    late = np.asarray(est["t"]) > t0 + gap + SETTLE
    err = np.abs(np.asarray(est["vx"]) - np.asarray(log["true_vx"])[keep])[late]
    z = err / np.asarray(est["vx_std"])[late]
    k = int(np.argmax(err))
    assert err[k] > 0.5                              # the case is one v_X does not recover from
    assert z[k] <= Z_MAX, f"the largest error, {err[k]:.3f} m/s, is {z[k]:.1f} standard deviations"
    assert np.mean(z > Z_MAX) <= Z_SHARE, f"{100 * np.mean(z > Z_MAX):.1f} % of the samples beyond {Z_MAX:g} sd"
