"""Every estimator recovers from a gap in its input (lost samples, a stopped stage, a jump of t forward or
back), and standstill is handled: v_Y held to 0, beta defined and flagged, no transient when the car leaves.

Bound of the gap test (issue 18): 2 s after the gap v_X is within 0.05 m/s of a run without the gap, and
the friction interval of every wheel has recovered its recovering flag."""
import numpy as np
import pytest

from vdse import evaluation as ev
from vdse.estimator import Estimator

SCENARIO = "clothoid_split_mu"


@pytest.fixture(scope="module")
def log():
    return ev.simulate_cached(SCENARIO, seed=3, rate_hz=100.0, duration=40.0)


@pytest.fixture(scope="module")
def reference(log):
    return Estimator().replay(log)


def _cut(log, t0, gap):
    """The log without the samples in (t0, t0 + gap]: what a stage sees when its input stops for gap s."""
    keep = (log["t"] <= t0) | (log["t"] > t0 + gap)
    return {k: np.asarray(v)[keep] for k, v in log.items()}


@pytest.mark.parametrize("gap", [0.1, 0.8, 2.0, 10.0, 60.0])
def test_a_gap_in_the_input_is_recovered_within_2_s(log, reference, gap):
    t0 = 12.0
    cut = _cut(log, t0, min(gap, 25.0))                       # longer than the log's rest: 25 s of it
    est = Estimator().replay(cut)
    t = cut["t"]
    after = t > t0 + min(gap, 25.0) + 2.0
    ref = np.interp(t[after], reference["t"], reference["vx"])
    err = np.abs(est["vx"][after] - ref)
    assert err.max() <= 0.05, (gap, err.max(), t[after][np.argmax(err)])
    assert np.all(np.isfinite(est["vx"])) and np.all(np.isfinite(est["mu_fl"]))
    first = np.argmax(t > t0)
    if gap > 0.25:          # a gap beyond the stages' gap_time is flagged recovering in estimates.csv
        assert est["recovering"][first] == 1.0 and est["recovering"][first - 1] == 0.0
        assert np.all(est["recovering"][after] == 0.0)
    assert np.all(reference["recovering"] == 0.0)
    assert np.all(est["mu_lo_fl"] <= est["mu_hi_fl"])


@pytest.mark.parametrize("jump", [1.0, -1.0, -20.0])
def test_a_jump_of_t_forward_or_back_is_recovered(log, reference, jump):
    """t jumps by ``jump`` s at 12 s (a source restarted with another clock, or a clock step)."""
    t = np.asarray(log["t"]).copy()
    t[t > 12.0] += jump
    jumped = dict(log, t=t)
    est = Estimator().replay(jumped)
    after = log["t"] > 14.0
    err = np.abs(est["vx"][after] - reference["vx"][after])
    assert err.max() <= 0.05, (jump, err.max())


def test_the_rls_keeps_following_the_force_after_a_long_gap(log):
    """The RLS gain must not collapse after a gap (the printed Eq. 15 froze it for good beyond 0.8 s)."""
    cut = _cut(log, 12.0, 5.0)
    est = Estimator().replay(cut)
    after = cut["t"] > 19.0
    for w in ("fl", "fr", "rl", "rr"):
        err = est[f"fx_{w}"][after] - np.interp(cut["t"][after], log["t"], log[f"true_fx_{w}"])
        assert np.sqrt(np.mean(err ** 2)) < 150.0, w


def test_standstill_holds_vy_and_beta_and_leaves_without_a_transient():
    """parking_slow stops and stands still on 0.85, then moves again: at rest v_Y is held near 0, beta is 0
    to within 1 deg and flagged low_speed; after pulling away, beta and v_Y follow the truth again."""
    log = ev.simulate_cached("parking_slow", seed=0, rate_hz=100.0)
    est = Estimator().replay(log)
    rest = np.abs(log["true_vx"]) < 0.05
    assert rest.sum() > 100
    assert np.all(est["low_speed"][rest] == 1.0)
    assert np.abs(est["vy"][rest]).max() < 0.05
    assert np.degrees(np.abs(est["beta"][rest])).max() < 1.0
    moving = np.abs(log["true_vx"]) > 2.0
    assert moving.sum() > 100 and np.all(est["low_speed"][moving] == 0.0)
    beta_err = np.degrees(np.abs(est["beta"][moving] - log["true_beta"][moving]))
    assert np.percentile(beta_err, 99) < 1.0, np.percentile(beta_err, 99)


def test_at_rest_the_yaw_rate_follows_the_gyro_where_eq18_is_singular():
    """abs_split_mu_brake, paper car: at the end of the split-mu stop the car pivots about its locked wheels
    and then rocks on its tires at rest (the true yaw rate up to 0.49 rad/s). Eq. 18's yaw moment comes from
    slip angles that are singular there; with ``low_speed_q_r`` the filter's r follows the gyro (error within
    2x the gyro's own, 0.010 against 0.0053 rad/s when this was written), without it its model holds r back
    (0.022)."""
    from services.sensor_sim import core as sim
    log = sim.simulate(sim.load_scenario("abs_split_mu_brake"), rate_hz=100, seed=0)
    late = np.asarray(log["t"]) > 8.8
    gyro = np.sqrt(np.mean((np.asarray(log["yaw_rate"]) - log["true_yaw_rate"])[late] ** 2))

    def rms(**kw):
        est = Estimator(state_filter_overrides=kw).replay(log)
        return float(np.sqrt(np.mean((np.asarray(est["yaw_rate"]) - log["true_yaw_rate"])[late] ** 2)))

    assert rms() < 2.0 * gyro
    assert rms(low_speed_q_r=0.0) > 3.0 * gyro
