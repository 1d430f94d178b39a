"""The simulator's ECU (services/sensor_sim/ecu.py): speed reference, 3-phase ABS, TCS, on their own and
in the plant's scenarios. Seeded, clean sensors where the plant is checked, no wall clock."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.common.logformat import MEASURED, TRUTH, read_log, write_csv
from services.common.params import WHEELS, ConfigError
from services.sensor_sim.core import load_scenario, run_plant, simulate
from services.sensor_sim.ecu import (DUMP, FOLLOW, HOLD, REBUILD, AbsParams, Ecu, EcuParams, SpeedReference,
                                     TcsParams)

R = 0.29
ABS_SCENARIOS = ("abs_split_mu_brake", "abs_curve_low_mu_patch", "mu_step_braking")
NEW = ABS_SCENARIOS + ("tcs_ice_pull_away", "wet_limit_cornering")


def _w(log, prefix):
    return np.stack([log[f"{prefix}_{w}"] for w in WHEELS], axis=-1)


# ------------------------------------------------------------------ speed reference
def test_reference_bounded_by_accelerometer_while_all_wheels_slip():
    """Braking with every wheel 20 % slow: the reference falls only ref_margin_brake faster than a_x."""
    p = EcuParams()
    ref = SpeedReference(p, 20.0)
    h, ax = 0.001, -3.0
    v = 20.0
    for _ in range(500):
        v += ax * h
        ref.update([0.8 * v] * 4, ax, braking=True, driving=False, h=h)
    assert ref.v == pytest.approx(20.0 + (ax - p.ref_margin_brake) * 0.5, abs=1e-9)
    # one wheel back at the vehicle speed pulls the reference up (trusted direction), at most ref_margin_fast
    before = ref.v
    ref.update([v, 0.8 * v, 0.8 * v, 0.8 * v], ax, True, False, h)
    assert ref.v == pytest.approx(min(v, before + (ax + p.ref_margin_fast) * h))


def test_reference_driving_and_free_rolling_wheels():
    p = EcuParams()
    ref = SpeedReference(p, 5.0)
    # four spinning wheels: the reference rises with a_x + ref_margin_drive only
    ref.update([9.0] * 4, 1.0, braking=False, driving=True, h=0.01)
    assert ref.v == pytest.approx(5.0 + (1.0 + p.ref_margin_drive) * 0.01)
    # a free-rolling wheel is trusted both ways (a reference left too high comes down to it)
    ref = SpeedReference(p, 10.0)
    v = ref.update([5.0, 3.0, 3.0, 3.0], 0.0, braking=True, driving=False, h=0.01, free=[True, False, False, False])
    assert v == pytest.approx(10.0 - p.ref_margin_fast * 0.01)
    for _ in range(300):
        v = ref.update([5.0, 3.0, 3.0, 3.0], 0.0, True, False, 0.01, [True, False, False, False])
    assert v == pytest.approx(5.0)


# ------------------------------------------------------------------ ABS state machine, synthetic wheel
def _ecu(**abs_kw):
    return Ecu(EcuParams(), AbsParams(**abs_kw), None, R, 1.0, [20.0 / R] * 4)


def test_abs_phases_hold_dump_and_rebuild():
    """One wheel (fl) decelerates past -a (hold), then its slip passes lambda_1 (dump at dump_rate), then it
    recovers (hold, then rebuild); the other wheels roll with the car and stay in phase 1."""
    a = AbsParams()
    e = _ecu()
    h = 0.001
    dem = np.array([-800.0, -800.0, -400.0, -400.0])
    v, w = 20.0, 20.0
    seen = []
    torque = []
    for k in range(400):
        v -= 5.0 * h
        if k < 120:
            w -= 25.0 * h                     # wheel decelerating at 25 m/s^2 > -a (16)
        else:
            w = min(v, w + 30.0 * h)          # re-accelerates to the vehicle speed
        out = e.step(np.array([w, v, v, v]) / R, -5.0, dem, h)
        seen.append(e.phase[0])
        torque.append(-out[0])
    seen = np.array(seen)
    torque = np.array(torque)
    first = {ph: int(np.argmax(seen == ph)) for ph in (HOLD, DUMP, REBUILD)}
    assert first[HOLD] < first[DUMP] < first[REBUILD]          # 2 -> 3 -> (4) -> 7
    # slip at the dump onset is past lambda_1 (the reference is the fastest wheel, the car)
    assert np.all(torque[:first[HOLD]] == 800.0)               # phase 1: the driver's demand
    assert np.all(torque[first[HOLD]:first[DUMP]] == 800.0)    # phase 2: held
    d = np.diff(torque[first[DUMP]:first[DUMP] + 5])
    np.testing.assert_allclose(d, -a.dump_rate * h, rtol=1e-9)  # phase 3: dump_rate
    assert e.cycles[0] == 1 and e.cycles[1:] == [0, 0, 0]
    assert all(ph == FOLLOW for ph in e.phase[1:])


def test_abs_rear_select_low_and_release():
    e = _ecu()
    h = 0.001
    dem = np.array([-800.0, -800.0, -400.0, -400.0])
    v, w = 20.0, 20.0
    for k in range(60):
        v -= 5.0 * h
        w -= 40.0 * h
        out = e.step(np.array([v, v, w, v]) / R, -5.0, dem, h)    # only the rear left locks up
    assert e.phase[2] != FOLLOW and e.phase[3] == FOLLOW
    assert out[2] == out[3] > -400.0                             # both rears at the lower torque
    out = e.step(np.array([v, v, w, v]) / R, -5.0, np.zeros(4), h)   # driver releases: no brake at all
    np.testing.assert_array_equal(out, np.zeros(4))
    assert e.phase == [FOLLOW] * 4


def test_abs_below_v_off_hands_back_to_driver():
    e = Ecu(EcuParams(), AbsParams(), None, R, 1.0, [1.0 / R] * 4)
    out = None
    for _ in range(50):
        out = e.step(np.array([0.0, 1.0, 1.0, 1.0]) / R, -3.0, np.full(4, -500.0), 0.001)   # locked at 1 m/s
    np.testing.assert_array_equal(out, np.full(4, -500.0))


# ------------------------------------------------------------------ TCS, synthetic wheel
def test_tcs_cuts_a_spinning_wheel_and_lets_go():
    t = TcsParams()
    e = Ecu(EcuParams(), None, t, R, 1.0, [5.0 / R] * 4)
    h = 0.001
    dem = np.full(4, 300.0)
    v = 5.0
    outs = []
    for k in range(300):
        v += 1.0 * h
        w = v + 2.0 if k < 150 else v            # fl spins 2 m/s too fast, then grips again
        outs.append(e.step(np.array([w, v, v, v]) / R, 1.0, dem, h))
    outs = np.array(outs)
    lim = outs[:, 0]
    assert np.all(outs[:, 1:] == 300.0) and e.tcs_active[1:] == [False, False, False]   # only fl is cut
    assert lim[149] < 300.0 - 0.1 * t.gain_i * (2.0 - t.dv_target)   # cut at gain_i x excess (150 ms)
    assert np.all(np.diff(lim[:150]) <= 1e-9)                 # monotone cut while spinning
    assert np.all(np.diff(lim[150:]) >= -1e-9)                # restored once it grips
    e2 = Ecu(EcuParams(), None, t, R, 1.0, [5.0 / R] * 4)     # a wheel within the thresholds: untouched
    out = e2.step(np.array([5.3, 5.0, 5.0, 5.0]) / R, 1.0, dem, h)
    np.testing.assert_array_equal(out, dem)


# ------------------------------------------------------------------ the ECU in the plant
@pytest.fixture(scope="module")
def split_abs():
    sc = dataclasses.replace(load_scenario("abs_split_mu_brake"), duration=4.0)
    return run_plant(sc, rate_hz=1000.0, clean_sensors=True)


def test_ecu_sees_only_wheel_speeds_accelerometer_and_demand(split_abs):
    """Replaying the ECU on the logged wheel speeds, the accelerometer (one sub-step old, as in the plant)
    and the driver's demand reproduces every logged torque exactly: it used nothing else (no vx, no slip,
    no mu). And the logged torque_* is that command, not the driver's demand."""
    log, it, sc = split_abs.log, split_abs.internals, split_abs.scenario
    assert float(it["substep"]) == pytest.approx(0.001)        # one ECU step per 1 kHz sample
    om, ax, dem = _w(log, "omega"), log["ax"], it["demand"]
    e = Ecu(sc.ecu, sc.abs, sc.tcs, split_abs.config.vehicle.wheel_radius, 1.0, om[0])
    h = float(it["substep"])
    out = np.array([e.step(om[k], ax[k - 1] if k else 0.0, dem[k], h) for k in range(len(ax))])
    np.testing.assert_array_equal(out, it["torque_command"])
    np.testing.assert_array_equal(_w(log, "torque"), it["torque_command"])
    assert np.abs(it["torque_command"] - dem).max() > 300.0     # ABS did modulate


def test_abs_split_mu_stays_straight_and_no_wheel_locks(split_abs):
    log, it = split_abs.log, split_abs.internals
    t = log["t"]
    ph = it["abs_phase"]
    sl = _w(log, "true_slip")
    braking = t > 1.6
    assert np.all(ph[braking][:, [0, 2]] != FOLLOW)             # both low-mu wheels under ABS control
    assert it["abs_cycles"][0] >= 8                              # cycling, 4-10 Hz
    assert sl[braking].min() > -0.35                             # never locked (-1)
    assert np.percentile(sl[braking, 0], 50) < -0.02             # held at a real slip, not rolling free
    assert abs(it["psi"][-1]) < math.radians(5) and np.abs(it["Y"]).max() < 1.0   # driver holds the lane
    assert np.abs(it["ecu_vref"] - log["true_vx"]).max() < 0.8   # the ECU's own reference
    assert log["ax"][braking].mean() < -3.0


def test_tcs_holds_spinning_wheels_on_ice():
    sc = dataclasses.replace(load_scenario("tcs_ice_pull_away"), duration=6.0)
    with_tcs = run_plant(sc, clean_sensors=True)
    no_tcs = run_plant(dataclasses.replace(sc, tcs=dataclasses.replace(sc.tcs, enabled=False)), clean_sensors=True)
    t = with_tcs.log["t"]
    late = t > 2.5
    s1, s0 = _w(with_tcs.log, "true_slip")[late], _w(no_tcs.log, "true_slip")[late]
    assert s1.max() < 0.3 and s1.mean() > 0.02                   # controlled, but driving
    assert s0.min() > 0.8                                        # without TCS the wheels spin freely
    assert np.all(with_tcs.internals["tcs_active"][late])
    assert with_tcs.log["true_vx"][-1] > 3.0


@pytest.mark.parametrize("name", ["mu_step_braking", "abs_curve_low_mu_patch"])
def test_abs_scenarios_every_wheel_regulated_none_locked(name):
    r = run_plant(name, clean_sensors=True)
    log, it = r.log, r.internals
    sl = _w(log, "true_slip")
    moving = log["true_vx"] > 3.0
    assert sl[moving].min() > -0.4
    active = (it["abs_phase"] != FOLLOW).any(axis=0)
    assert active.all(), active
    assert np.abs(it["ecu_vref"] - log["true_vx"]).max() < 0.8
    assert np.degrees(np.abs(log["true_beta"][moving]).max()) < 3.0


def test_new_scenarios_in_evaluation_set_and_short():
    for name in NEW:
        sc = load_scenario(name)
        assert sc.set == "evaluation" and sc.duration <= 30.0 and sc.description
        assert sc.abs is not None and sc.tcs is not None and sc.has_ecu
    for name in ("clothoid_split_mu", "serpentine", "split_accel_brake"):
        assert not load_scenario(name).has_ecu                   # the paper's scenarios are unchanged


def test_ecu_plant_independent_of_sensor_seed(tmp_path):
    sc = dataclasses.replace(load_scenario("mu_step_braking"), duration=4.0)
    a, b, c = simulate(sc, seed=3), simulate(sc, seed=3), simulate(sc, seed=4)
    pa, pb = tmp_path / "a.csv", tmp_path / "b.csv"
    write_csv(pa, a, (*MEASURED, *TRUTH)); write_csv(pb, b, (*MEASURED, *TRUTH))
    assert pa.read_bytes() == pb.read_bytes()
    np.testing.assert_array_equal(a["true_vx"], c["true_vx"])    # the ECU saw no sensor noise
    assert not np.array_equal(a["torque_fl"], c["torque_fl"])
    assert read_log(pa)["t"][-1] == pytest.approx(4.0)


GOOD = """
name = "t"
set = "calibration"
duration = 1.0
"""


@pytest.mark.parametrize("text, needle", [
    (GOOD + "[abs]\nslip_treshold = 0.1\n", "abs.slip_treshold"),
    (GOOD + "[abs]\ndump_rate = -5\n", "abs.dump_rate"),
    (GOOD + "[abs]\nenabled = 1\n", "abs.enabled"),
    (GOOD + "[abs]\nslip_deep = 0.05\n", "slip_deep"),
    (GOOD + "[tcs]\nslip_target = 0.2\n", "tcs.slip_target"),
    (GOOD + "[ecu]\ntorque_report = \"bus\"\n", "ecu.torque_report"),
    (GOOD + "abs = 3\n", "abs"),
])
def test_bad_ecu_sections_name_the_key(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_scenario(str(p))
    assert str(p) in str(ei.value) and needle in str(ei.value)


def test_abs_section_switch_and_actual_torque_report(tmp_path):
    base = load_scenario("mu_step_braking")
    p = tmp_path / "s.toml"
    p.write_text(GOOD + "[abs]\nenabled = false\n")
    assert not load_scenario(str(p)).has_ecu
    sc = dataclasses.replace(base, duration=4.5, ecu=dataclasses.replace(base.ecu, torque_report="actual"))
    r = run_plant(sc, clean_sensors=True)
    np.testing.assert_array_equal(_w(r.log, "torque"), r.internals["torque"])   # the actuator's torque
    assert np.abs(r.internals["torque_command"] - r.internals["torque"]).max() > 1.0
