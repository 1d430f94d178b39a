"""Every state filter stays bounded (issue 15, "no method diverges"): the paper-constant SRCKF, whose fixed Q
lets its wheel gate lock itself out, is held by the two rules of state_ckf's module docstring, "bounded":
braking forces do not reverse the car (``forward_only``) and a gate that let no wheel in for
``wheel_gate_timeout`` restarts v_X from the wheels; and by the kinematic reference (``wheel_drift_gate``),
which measures v_X when no wheel does and holds it on its own. Each case also runs with the rules off (the
reference alone must hold it) and with the rules and the reference off, so that the test fails if they stop
acting; in normal driving they do not act at all."""
import numpy as np
import pytest

from vdse import evaluation as ev
from vdse.estimator import Estimator


RULES_OFF = {"forward_only": False, "wheel_gate_timeout": 0.0}


def _replay(log, car, flt, rules, reference=True, rls=None, sf=None):
    off = dict(sf or {}) if rules else dict(RULES_OFF, **({} if reference else {"wheel_drift_gate": 0.0}), **(sf or {}))
    return Estimator(vehicle_file=ev.shipped_cars()[car], state_filter=flt, state_filter_overrides=off or None,
                     rls_overrides=rls).replay(log)


def _vx_rmse(est, log):
    return float(np.sqrt(np.mean((np.asarray(est["vx"]) - np.asarray(log["true_vx"])) ** 2)))


@pytest.mark.parametrize("scenario, car, rate, runaway, rls, sf", [
    # a brake torque held at standstill and read as force (the RLS's hold off, as a tire-force stage of
    # another make may do), with r held by Eq. 18 at rest (no low-speed growth of Q_r), reverses the car
    # without the rules: v_X at -175 m/s by the log's end, its RMSE 29 m/s (1.3 m/s before the yaw rate's
    # low-speed Q went and the brake's hold came; 44 m/s before the gyro-offset state's z_6 row)
    ("abs_split_mu_brake", "paper_car", 1000.0, 1.0, {"brake_hold_speed": 0.0}, {"low_speed_q_r": 0.0}),
    # 1.4 m/s above the wheels once they roll freely (3 m/s with the old low-speed growth of Q_vx, which
    # opened the wheel gate as the wheels spun up); RMSE 0.92 m/s, against 0.10 with the rules
    ("tcs_ice_pull_away", "suv", 100.0, 0.5, None, None),
])
def test_the_paper_constant_srckf_stays_bounded(scenario, car, rate, runaway, rls, sf):
    log = ev.simulate_cached(scenario, 0, rate, None, None, car)
    bounded = _vx_rmse(_replay(log, car, "srckf", True, rls=rls, sf=sf), log)
    reference_only = _vx_rmse(_replay(log, car, "srckf", False, rls=rls, sf=sf), log)
    unbounded = _vx_rmse(_replay(log, car, "srckf", False, reference=False, rls=rls, sf=sf), log)
    assert bounded <= 1.0, bounded              # vdse evaluate's "bounded": v_X RMSE <= 1 m/s
    assert reference_only <= 1.0, reference_only
    assert unbounded > runaway, unbounded       # without them the gate locks itself out


def test_in_normal_driving_the_rules_change_nothing():
    log = ev.simulate_cached("serpentine", 0, 100.0, None, None, "paper_car")
    for flt in ("asrckf", "srckf"):
        on, off = _replay(log, "paper_car", flt, True), _replay(log, "paper_car", flt, False, reference=False)
        for k in ("vx", "vy", "yaw_rate", "mu_fl"):
            assert np.array_equal(np.asarray(on[k]), np.asarray(off[k])), (flt, k)
