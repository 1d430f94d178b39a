"""The wheel-speed row's slip correction (state_ckf's module docstring, z_4): the tire's pure-slip curve
inverted at the force a wheel carries and the friction fed back (services.common.tire.pure_slip_of_utilization,
state_ckf.core.explained_slip), with a standard deviation from the friction interval."""
import dataclasses

import numpy as np
import pytest

from services.common.params import WHEELS
from services.common.tire import MagicFormulaTire, mu_x0, pure_slip_of_utilization
from services.state_ckf import core as state_ckf

TIRE = MagicFormulaTire(state_ckf.make_state_filter().vehicle.tire)   # the default car's, as the filter's
REC = TIRE.record[0]
PEAK = TIRE.peak_slip()


@pytest.mark.parametrize("mu", [0.1, 0.3, 1.0])
def test_the_inverse_gives_the_slip_that_carries_the_force(mu):
    """On the rising branch the slip is found to 1e-9 (bracketed Newton to 1e-10); at or beyond the road's
    peak it is the peak's slip mu x_peak (the slip is then only bounded below)."""
    for share in (0.0, 0.01, 0.2, 0.5, 0.8, 0.95, 0.999):
        lam = share * mu * PEAK
        util = mu * mu_x0(REC, lam / mu)              # Eq. 4: the force this slip carries on this road
        assert pure_slip_of_utilization(REC, util, mu) == pytest.approx(lam, abs=1e-9)
    top = mu * mu_x0(REC, PEAK)
    for util in (top, 1.5 * top):
        assert pure_slip_of_utilization(REC, util, mu) == pytest.approx(mu * PEAK, rel=1e-12)


def test_the_slip_falls_with_mu_and_bends_beyond_the_linear_slip():
    """For one force the slip is larger on a lower road, and near a road's peak it is well beyond the linear
    F_X / (C_0 F_z) (the first version's correction, which read ABS near the peak of 0.3 at half its slip)."""
    c0 = mu_x0(REC, 1e-7) / 1e-7
    util = 0.27
    slips = [pure_slip_of_utilization(REC, util, mu) for mu in (1.2, 0.6, 0.35, 0.3, 0.28)]
    assert all(a < b for a, b in zip(slips, slips[1:])), slips
    assert slips[0] == pytest.approx(util / c0, rel=0.1)          # far from the peak: nearly linear
    assert slips[-2] > 1.8 * util / c0                            # at 0.9 of the 0.3 road's peak


def _model_inputs(config=None, mu=0.3, lo=0.28, hi=0.32, share=0.9, wheel_speed=15.0):
    """The filter's u(k-1) after two braking samples on a 0.3 road (every wheel carrying ``share`` of that
    road's peak), and the forces. a_X is kept low so that the floor the measured acceleration sets
    (``mu_floor_margin``) stays below the road's mu."""
    core = state_ckf.make_state_filter("asrckf", config=config)
    st = core.initial_state()
    msg = {"t": 0.0, "ax": -1.0, "ay": 0.0, "yaw_rate": 0.0, "steer": 0.0, "recovering": 0.0}
    for w in WHEELS:
        msg.update({f"omega_{w}": wheel_speed / core.vehicle.vehicle.wheel_radius, f"fx_{w}": -1000.0, f"fx_std_{w}": 10.0,
                    f"mu_{w}": mu, f"mu_lo_{w}": lo, f"mu_hi_{w}": hi})
    for k in range(2):
        st, _ = core.step(st, {**msg, "t": 0.01 * k})
    fz = np.array(st[0]["u_prev"]["fz"])
    fx = -share * mu * mu_x0(REC, PEAK) * fz                  # the force at that share of the road's peak
    for i, w in enumerate(WHEELS):
        msg[f"fx_{w}"] = float(fx[i])
    st, _ = core.step(st, {**msg, "t": 0.02})
    return st[0]["u_prev"], fx


def _slips(config=None, mu=0.3, lo=0.28, hi=0.32, share=0.9, wheel_speed=15.0):
    """The filter's explained slip, its sd, the loads and the forces of :func:`_model_inputs`."""
    u, fx = _model_inputs(config, mu, lo, hi, share, wheel_speed)
    return np.array(u["small_slip"]), np.array(u["slip_sd"]), np.array(u["fz"]), fx


def test_the_filter_corrects_by_the_curve_at_the_friction_fed_back():
    lam, sd, fz, fx = _slips()
    util = np.abs(fx) / fz
    for i in range(4):
        want = pure_slip_of_utilization(REC, util[i], 0.3)
        assert lam[i] == pytest.approx(-want, rel=1e-9)          # braking: negative slip, at the estimate
        spread = (pure_slip_of_utilization(REC, util[i], 0.28)
                  - pure_slip_of_utilization(REC, util[i], 0.32)) / (2 * state_ckf.Z90)
        assert sd[i] == pytest.approx(spread, rel=1e-9) and sd[i] > 0.0


def test_without_friction_the_correction_is_the_reference_road_and_exact():
    """``mu_feedback = "off"``: the curve at ``initial_mu`` and no spread."""
    cfg = dataclasses.replace(state_ckf.StateFilterConfig(), mu_feedback="off")
    lam, sd, fz, fx = _slips(cfg)
    for i in range(4):
        want = pure_slip_of_utilization(REC, abs(fx[i]) / fz[i], cfg.initial_mu)
        assert lam[i] == pytest.approx(-want, rel=1e-9)
    assert np.all(sd == 0.0)


def test_the_slip_does_not_fade_at_low_speed():
    """The slip a force explains is the force's, at any wheel speed: a brake held at (near) rest carries its
    force without the rolling slip, but the RLS then reports the body's share of the force, not the brake's
    command (services/tire_force_rls/core.py, "Locked wheels"), so the correction no longer fades with the
    wheel's speed below ``low_speed`` as it did."""
    low = state_ckf.StateFilterConfig().low_speed
    lam, sd, _, _ = _slips()
    lam_slow, sd_slow, _, _ = _slips(wheel_speed=0.5 * low)
    np.testing.assert_allclose(lam_slow, lam, rtol=1e-12)
    np.testing.assert_allclose(sd_slow, sd, rtol=1e-12)
    assert np.all(np.abs(lam) > 0.0)


def test_a_force_the_lowest_road_carries_beyond_its_peak_leaves_the_slip_open_up_to_the_slip_controls_limit():
    """At half of the 0.3 road's peak on [0.28, 0.32] no road of the interval carries the force beyond its
    peak at a slip up to ``slip_control_limit`` (0.28 mu'_0(0.25 / 0.28) is 0.84 of the 0.3 road's peak): the
    curve gives the slip, no range. At 90 % the lowest road carries it beyond its peak too: the slip lies
    between the rising branch's on 0.28 and the limit, sd = (limit - that slip) / (2 x 1.645) ("Beyond the
    road's peak")."""
    below, _ = _model_inputs(share=0.5)
    assert np.all(np.array(below["slip_range_sd"]) == 0.0)
    beyond, fx = _model_inputs(share=0.9)
    limit = state_ckf.StateFilterConfig().slip_control_limit
    fz = np.array(beyond["fz"])
    for i in range(4):
        rising = pure_slip_of_utilization(REC, abs(fx[i]) / fz[i], 0.28)
        assert beyond["slip_range_sd"][i] == pytest.approx((limit - rising) / (2 * state_ckf.Z90), rel=1e-9)
        assert beyond["slip_range_sd"][i] > 0.05
