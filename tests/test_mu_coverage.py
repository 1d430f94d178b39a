"""The friction interval covers the road where the wheels sit at their peak under TCS (issue 16's coverage
target on ``tcs_ice_pull_away``, the SUV at 100 Hz, every seed): there v_X is not known well enough for the
similarity relation to tell mu, and the only evidence is the force bound. The interval's lower end is then
the lower bound itself (the likelihood interval's), not the log-uniform prior's 5 % quantile above it, which
had sat 10-14 % above the bound and above the road the wheel held its peak on (worst seed 84.5 %)."""
from __future__ import annotations

import numpy as np
import pytest

from services.common.params import WHEELS
from vdse import evaluation as ev
from vdse.metrics import compute_metrics

SEEDS = range(10)


@pytest.mark.parametrize("seed", SEEDS)
def test_interval_covers_the_road_on_ice_under_tcs(seed):
    car = "suv"
    log = ev.simulate_cached("tcs_ice_pull_away", seed=seed, rate_hz=100.0, car=car)
    est = ev.run_method(log, "ASRCKF+SP", ev.select_cars(car)[car])
    m = compute_metrics(est, log)["mu"]
    cover = {w: m[w]["interval_coverage"] for w in WHEELS}
    assert all(c is not None and c >= 0.90 for c in cover.values()), cover
    assert all(np.isfinite(m[w]["width"]) for w in WHEELS)
