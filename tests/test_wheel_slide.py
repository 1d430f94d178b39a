"""A wheel that locks stays out of v_X until it turns with the road again (services/state_ckf/core.py, "spin-up",
the slide latch), and a braked wheel held near rest takes the body's force, not its brake's command
(services/tire_force_rls/core.py, "Locked wheels")."""
from __future__ import annotations

import dataclasses

import numpy as np

from services.common.layout import new_record
from services.common.params import WHEELS, load_vehicle
from services.state_ckf import core as ckf
from services.state_ckf.model import MODEL_INPUTS
from services.tire_force_rls.core import RLSConfig, TireForceRLS


def _records(**overrides):
    filt = ckf.make_state_filter("asrckf", load_vehicle(), dataclasses.replace(ckf.StateFilterConfig(), **overrides))
    st = filt.initial_state()
    u = new_record(MODEL_INPUTS)
    u[0]["fx"][:] = -1500.0                                   # every wheel brakes
    u[0]["fz"][:] = 3000.0
    return filt.params[0], st[0], u[0]


def _slide(par, st, u, t, ref, wheels, excess):
    st["ref"][0] = ref
    u["wheel_speed"][:] = wheels
    st["wheel_excess"][:] = excess
    ckf.wheel_slide_update(par, st, u, st["wheel_excess"], t, False)
    return st["wheel_slide"].copy()


def test_a_locked_wheel_stays_out_until_its_offset_from_the_reference_is_back():
    par, st, u = _records(slip_excess_std=False)     # the latch alone (the dip's sigma term: the next test)
    # t = 0: the right rear wheel drops 0.9 m/s behind the body in a step (the gate's e_i = -0.9)
    assert list(_slide(par, st, u, 0.0, 10.0, [10.0, 10.0, 10.0, 9.1], [0, 0, 0, -0.9])) == [0, 0, 0, -1]
    # its offset before the slide: -0.9 - (-0.9) = 0
    assert abs(st["wheel_slide_offset"][3]) < 1e-12
    # 0.3 s on, its slip holds (0.6 m/s behind the reference) while the gate's high-pass has forgotten it
    assert _slide(par, st, u, 0.3, 9.0, [9.0, 9.0, 9.0, 8.4], [0, 0, 0, -0.2])[3] == -1
    # ... so the wheel stays out of z_4 although its e_i is inside the gate and its speed inside the prior's
    z4, _ = ckf.wheel_speed_measurement(par, u, st["wheel_excess"], st["wheel_slide"], 9.0, 1.0, 0.01)
    assert u["speed_weights"][3] == 0.0 and u["speed_weights"][0] > 0.0 and abs(z4 - 9.0) < 1e-9
    # without the latch it enters and pulls the measurement down
    st_off = st.copy()
    st_off["wheel_slide"][:] = 0.0
    z4_off, _ = ckf.wheel_speed_measurement(par, u, st_off["wheel_excess"], st_off["wheel_slide"], 9.0, 1.0, 0.01)
    assert u["speed_weights"][3] > 0.0 and z4_off < 8.99
    # back within wheel_drift_gate (0.15 m/s) of the reference, as before the slide: released
    assert _slide(par, st, u, 0.4, 8.7, [8.7, 8.7, 8.7, 8.6], [0, 0, 0, 0.3])[3] == 0


def test_a_wheel_dipping_behind_its_force_weighs_less_in_z4_and_one_coming_back_does_not():
    """``slip_excess_std``: above ``low_speed`` a braked wheel whose speed fell behind what a_X explains (e_i < 0,
    an ABS dip) gets that excess beyond the noise band (3 x 0.03 m/s) in its sigma_i; one coming back from its
    dip (e_i > 0 while braking) and a driven one that fell behind (against its force) keep theirs; with every
    wheel dipping, R_4 says so; below ``low_speed`` the term fades out (the rim-motion term takes over)."""
    par, st, u = _records()
    u["wheel_speed"][:] = [9.0, 9.0, 8.8, 9.05]
    excess = np.array([0.0, 0.0, -0.2, 0.2])
    ckf.wheel_speed_measurement(par, u, excess, np.zeros(4), 9.0, 1.0, 0.01)
    w = u["speed_weights"].copy()
    assert w[2] < 0.2 * w[0]                               # sigma 0.03 + ... + (0.2 - 0.09): ~ (0.14 / 0.03)^2 less
    assert abs(w[3] - w[0]) < 1e-12 and w[0] > 0.0         # coming back: unchanged
    off = _records(slip_excess_std=False)[0]
    ckf.wheel_speed_measurement(off, u, excess, np.zeros(4), 9.0, 1.0, 0.01)
    assert np.allclose(u["speed_weights"], 0.25)           # the term off: the same weight for all four
    _, r_none = ckf.wheel_speed_measurement(par, u, np.zeros(4), np.zeros(4), 9.0, 1.0, 0.01)
    _, r_all = ckf.wheel_speed_measurement(par, u, np.full(4, -0.2), np.zeros(4), 9.0, 1.0, 0.01)
    assert r_all > 10.0 * r_none                           # all four dip: z_4 is as unsure as the best of them
    u["fx"][:] = 1500.0                                    # driving: behind the body is against the force
    ckf.wheel_speed_measurement(par, u, np.array([0.0, 0.0, -0.2, 0.0]), np.zeros(4), 9.0, 1.0, 0.01)
    assert abs(u["speed_weights"][2] - u["speed_weights"][0]) < 1e-12
    u["fx"][:] = -1500.0                                   # at rest the rim-motion term alone, both directions
    u["wheel_speed"][:] = 0.0
    _, r_rest = ckf.wheel_speed_measurement(par, u, np.full(4, -0.2), np.zeros(4), 0.0, 1.0, 0.01)
    _, r_rest_up = ckf.wheel_speed_measurement(par, u, np.full(4, 0.2), np.zeros(4), 0.0, 1.0, 0.01)
    assert r_rest == r_rest_up                             # (the dip's term, one-sided, would tell them apart)


def test_a_slide_is_held_at_most_wheel_slide_time():
    par, st, u = _records()
    _slide(par, st, u, 0.0, 10.0, [10.0, 10.0, 10.0, 9.1], [0, 0, 0, -0.9])
    assert _slide(par, st, u, 0.9, 7.3, [7.3, 7.3, 7.3, 6.4], [0, 0, 0, -0.1])[3] == -1
    assert _slide(par, st, u, 1.01, 7.0, [7.0, 7.0, 7.0, 6.1], [0, 0, 0, -0.1])[3] == 0
    # a spin while the wheel drives latches the other way; wheel_slide_time = 0 turns the latch off
    u["fx"][:] = 1500.0
    assert _slide(par, st, u, 2.0, 5.0, [5.0, 5.0, 5.0, 5.9], [0, 0, 0, 0.9])[3] == 1
    par0, st0, u0 = _records(wheel_slide_time=0.0)
    assert _slide(par0, st0, u0, 0.0, 10.0, [10.0, 10.0, 10.0, 9.1], [0, 0, 0, -0.9])[3] == 0


def _held_rls(hold_speed):
    veh = load_vehicle()
    rls = TireForceRLS(veh, RLSConfig(brake_hold_speed=hold_speed))
    st = rls.initial_state()
    ax = -0.4                                                 # the body rocking back on its tires
    for k in range(50):                                       # 0.5 s at rest, every brake held at -1000 N m
        row = {"t": 0.01 * k, "ax": ax, "ay": 0.0, "steer": 0.0, "yaw_rate": 0.0}
        for w in WHEELS:
            row[f"omega_{w}"] = 0.0
            row[f"torque_{w}"] = -1000.0
        st, out = rls.step(st, row)
    return veh, ax, out


def test_a_braked_wheel_held_at_rest_carries_the_bodys_force_not_the_brakes():
    veh, ax, out = _held_rls(1.0)
    fx = np.array([out[f"fx_{w}"] for w in WHEELS])
    fz = np.array([out[f"fz_{w}"] for w in WHEELS])
    assert abs(fx.sum() - veh.vehicle.mass * ax) < 1e-6 * veh.vehicle.mass
    assert np.allclose(fx / fx.sum(), fz / fz.sum())          # shared by the loads
    # the share is a guess, and fx_std says so
    assert all(out[f"fx_std_{w}"] >= abs(out[f"fx_{w}"]) for w in WHEELS)
    # without the rule Eq. 10 reads the command: -1000 N m / R on every wheel
    _, _, off = _held_rls(0.0)
    fx_off = np.array([off[f"fx_{w}"] for w in WHEELS])
    assert np.all(fx_off < -0.9 * 1000.0 / veh.vehicle.wheel_radius)


def test_the_end_of_a_split_mu_abs_stop_follows_the_car_not_its_locked_wheels():
    """abs_split_mu_brake, paper car, 100 Hz: ABS hands over at walking speed and every wheel locks while the
    car still moves at 1.2 m/s. v_X where the car is faster than 0.9 m/s stays within 0.15 m/s of it (on the
    code before the hold, the latch and the low-speed Q's removal it fell 0.4 m/s below), and further off
    without the latch (0.185 m/s when this was written: a wheel whose slip holds came back in)."""
    from services.sensor_sim import core as sim
    from vdse.estimator import Estimator
    log = sim.simulate(sim.load_scenario("abs_split_mu_brake"), rate_hz=100, seed=0)
    late = (np.asarray(log["t"]) > 7.0) & (np.asarray(log["true_vx"]) > 0.9)

    def worst(**kw):
        est = Estimator(state_filter_overrides=kw).replay(log)
        return float(np.max(np.abs(np.asarray(est["vx"]) - log["true_vx"])[late]))

    assert worst() < 0.15
    assert worst(wheel_slide_time=0.0) > worst()


def test_at_the_end_of_a_hard_stop_vx_std_counts_the_tires_unwinding():
    """abs_split_mu_brake, 100 Hz, seed 0: below ``low_speed`` a wheel's speed measures its rim, which runs
    ahead of the body while the deflection the stop stored in the tire is released (services/state_ckf/core.py,
    "low speed"); a wheel whose speed changed by more than a_X and its noise explain counts that change in its
    standard deviation. Where the outputs say ``low_speed``, |v_X error| / vx_std stays under 4.5 (SUV) and 6.5
    (paper car), and the error under 0.17 m/s: without the term (``low_speed_rim_motion = false``), 7.1 and
    9.1, 0.197 and 0.188 m/s."""
    from services.sensor_sim import core as sim
    from vdse import evaluation as ev
    from vdse.estimator import Estimator

    def worst(log, car, **overrides):
        est = Estimator(vehicle_file=ev.shipped_cars()[car], state_filter_overrides=overrides).replay(log)
        err = np.abs(np.asarray(est["vx"]) - log["true_vx"])
        low = np.asarray(est["low_speed"]) > 0.5
        assert low.sum() > 20, car
        return np.max(err[low] / np.asarray(est["vx_std"])[low]), np.max(err[low])

    for car, z_bar in (("suv", 4.5), ("paper_car", 6.5)):
        log = sim.simulate(sim.load_scenario("abs_split_mu_brake"), rate_hz=100, seed=0, car=car)
        z, err = worst(log, car)
        assert z < z_bar and err < 0.17, (car, z, err)
        z_off, err_off = worst(log, car, low_speed_rim_motion=False)
        assert z_off > z_bar and err_off > 0.17, (car, z_off, err_off)


def test_four_wheel_abs_at_a_few_m_s_keeps_vx_above_the_wheels_dips():
    """mu_step_braking, paper car, 100 Hz, seed 0: at 4-7 m/s on 0.3 ABS works all four wheels, and in each dip
    they fall together 0.2-0.3 m/s behind the car, inside the gates. With the dip's excess in each wheel's sigma
    (``slip_excess_std``, services/state_ckf/core.py, "Slip the force does not explain") the v_X RMSE over the
    run is under 0.045 m/s and the largest error in 7-8 s under 0.22 m/s; without it 0.0505 and 0.281 (when
    this was written; the bounds 0.048 and 0.25 leave room for rounding, not for the failure)."""
    from services.sensor_sim import core as sim
    from vdse.estimator import Estimator
    log = sim.simulate(sim.load_scenario("mu_step_braking"), rate_hz=100, seed=0)
    t = np.asarray(log["t"])
    window = (t >= 7.0) & (t < 8.0)

    def errors(**kw):
        e = np.asarray(Estimator(state_filter_overrides=kw).replay(log)["vx"]) - log["true_vx"]
        return float(np.sqrt(np.mean(e ** 2))), float(np.max(np.abs(e[window])))

    rmse, worst = errors()
    assert rmse < 0.045 and worst < 0.22, (rmse, worst)
    rmse_off, worst_off = errors(slip_excess_std=False)
    assert rmse_off > 0.048 and worst_off > 0.25, (rmse_off, worst_off)
