"""The steering angle over a predicted step (services/state_ckf/core.py, "The steering angle over the step"):
linear between delta(k-1) and delta(k), not delta(k-1) held (Table 2)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.sensor_sim import core as sim
from vdse.estimator import Estimator


@pytest.fixture(scope="module")
def continuous_steering_log():
    """serpentine (10 s) with the simulator's driver updating at 1 kHz, a nearly continuous steering, logged
    at 1 kHz and kept every 10 ms: a 100 Hz log whose samples do not fall on the driver's steps."""
    sc = sim.load_scenario("serpentine")
    sc = dataclasses.replace(sc, duration=10.0, driver=dataclasses.replace(sc.driver, control_rate=1000.0))
    fast = sim.simulate(sc, rate_hz=1000.0, seed=0)
    return {k: np.asarray(v)[::10] for k, v in fast.items()}


def _beta_rmse_deg(log, hold):
    est = Estimator(state_filter_overrides={"steer_hold": hold}).replay(log)
    moving = np.abs(log["true_vx"]) >= 1.0
    return float(np.degrees(np.sqrt(np.mean((np.asarray(est["beta"]) - log["true_beta"])[moving] ** 2))))


def test_the_first_order_hold_follows_a_continuous_steering(continuous_steering_log):
    """The zero-order hold lags the steering by half a step (5 ms at 100 Hz): sideslip RMSE 0.038 deg on
    these 10 s against 0.023 with the first-order hold."""
    first = _beta_rmse_deg(continuous_steering_log, "first_order")
    zero = _beta_rmse_deg(continuous_steering_log, "zero_order")
    assert first < 0.75 * zero, (first, zero)


def test_the_hold_is_the_default_and_changes_nothing_while_the_steering_holds():
    """first_order is the default; where the measured steering does not change (the straight first 1.5 s of
    serpentine, clean sensors) both holds give the same estimate, bit for bit."""
    from services.state_ckf.core import StateFilterConfig
    assert StateFilterConfig().steer_hold == "first_order"
    sc = sim.load_scenario("serpentine")
    log = sim.simulate(dataclasses.replace(sc, duration=1.5), rate_hz=100.0, seed=0, clean_sensors=True)
    assert np.ptp(log["steer"]) == 0.0
    a = Estimator(state_filter_overrides={"steer_hold": "first_order"}).replay(log)
    b = Estimator(state_filter_overrides={"steer_hold": "zero_order"}).replay(log)
    for k in ("vx", "vy", "yaw_rate", "beta"):
        np.testing.assert_array_equal(a[k], b[k])
