"""The simulated cars (services/sensor_sim/cars.py), the SUV and the held-out sedan, their estimator files, the rig."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from services.common.params import WHEELS, ConfigError, load_vehicle
from services.sensor_sim.cars import apply_car, list_cars, load_car
from services.sensor_sim.core import load_scenario, run_plant, simulate
from services.sensor_sim.tire import PlantTire
from services.sensor_sim.tire_rig import main as rig_main
from services.sensor_sim.tire_rig import pure_slip_samples
from vdse.cli import main as vdse_main


def test_shipped_cars_and_their_estimator_files():
    cars = {c.name: c for c in list_cars()}
    assert list(cars)[0] == "paper_car" and "suv" in cars
    for c in cars.values():
        cfg = load_vehicle(c.estimator_vehicle_file)          # exists and loads
        assert cfg.vehicle == c.vehicle, c.name                # the estimator's [vehicle] is the data sheet
    paper = cars["paper_car"]
    assert paper.vehicle == load_vehicle().vehicle and paper.tire == load_vehicle().tire
    assert paper.torque_scale == 1.0


def test_suv_is_a_different_car():
    suv, paper = load_car("suv"), load_car("paper_car")
    v = suv.vehicle
    assert 1800 <= v.mass <= 2200 and 0.36 <= v.wheel_radius <= 0.38
    assert v.wheel_inertia > 2 * paper.vehicle.wheel_inertia and v.yaw_inertia > 3 * paper.vehicle.yaw_inertia
    assert v.cg_height > 2 * paper.vehicle.cg_height
    assert suv.torque_scale == pytest.approx(v.mass * v.wheel_radius / (812.0 * 0.29), rel=0.02)
    # its own tire: peak slip and shape differ from the paper car's
    fz = suv.tire.nominal_load

    ts, tp = PlantTire(suv.tire, suv.plant_tire), PlantTire(paper.tire, paper.plant_tire)
    s_suv, mu_suv, slide_suv = _peak(ts, fz, False)
    s_pap, _, slide_pap = _peak(tp, 2000.0, False)
    assert s_suv == pytest.approx(0.10, abs=0.003) and s_pap == pytest.approx(0.158, abs=0.003)
    assert mu_suv == pytest.approx(0.95, abs=0.005) and slide_suv < slide_pap - 0.1
    a_suv, _, _ = _peak(ts, fz, True)
    a_pap, _, _ = _peak(tp, 2000.0, True)
    assert a_suv == pytest.approx(0.127, abs=0.003) and a_pap > a_suv + 0.02


def _peak(tire, fz, lateral):
    """A plant tire's peak (slip or slip angle, mu) and its force at slip 1 (slip angle 0.5) over the peak."""
    f = (lambda x: -abs(tire.forces(0.0, x, fz, 1.0)[1])) if lateral else (lambda x: -tire.forces(x, 0.0, fz, 1.0)[0])
    x = minimize_scalar(f, bounds=(1e-4, 1.0), method="bounded").x
    return x, -f(x) / fz, -f(1.0 if not lateral else 0.5) / -f(x)


def test_the_held_out_sedan_is_a_third_car():
    """The sedan (the held-out car, docs/evaluation.md) is neither of the other two: between them in size, its
    own tire (peak slip 0.117, 6.4 deg, 0.675 of the peak at slip 1: the steepest fall of the three)."""
    cars = {n: load_car(n) for n in ("paper_car", "suv", "sedan")}
    v = cars["sedan"].vehicle
    assert cars["paper_car"].vehicle.mass < v.mass < cars["suv"].vehicle.mass
    assert cars["sedan"].torque_scale == pytest.approx(v.mass * v.wheel_radius / (812.0 * 0.29), rel=0.02)
    tires = {n: PlantTire(c.tire, c.plant_tire) for n, c in cars.items()}
    loads = {"paper_car": 2000.0, "suv": 5000.0, "sedan": 3500.0}
    lon = {n: _peak(tires[n], loads[n], False) for n in cars}
    lat = {n: _peak(tires[n], loads[n], True) for n in cars}
    assert lon["sedan"][0] == pytest.approx(0.117, abs=0.003) and lon["sedan"][1] == pytest.approx(1.02, abs=0.01)
    assert lon["sedan"][2] < min(lon["suv"][2], lon["paper_car"][2]) - 0.04
    assert lat["sedan"][0] == pytest.approx(0.111, abs=0.003)
    assert all(abs(lat["sedan"][0] - lat[n][0]) > 0.01 for n in ("paper_car", "suv"))


@pytest.mark.parametrize("car, nominal_load", [("suv", "5000"), ("sedan", "3500")])
def test_fitted_estimator_tire_is_what_the_documented_commands_make(tmp_path, capsys, car, nominal_load):
    """The committed services/common/vehicles/<car>.toml is reproduced by the commands in its header."""
    csv, sheet, out = tmp_path / f"{car}_tire.csv", tmp_path / f"{car}_datasheet.toml", tmp_path / f"{car}.toml"
    assert rig_main(["--car", car, "--out", str(csv), "--datasheet", str(sheet), "--noise", "20", "--seed", "1"]) == 0
    assert vdse_main(["fit-tire", "--input", str(csv), "--vehicle", str(sheet), "--nominal-load", nominal_load,
                      "--theta", "peaks", "--out", str(out)]) == 0
    made, shipped = load_vehicle(out), load_vehicle(load_car(car).estimator_vehicle_file)
    assert made.vehicle == shipped.vehicle == load_car(car).vehicle
    header = load_car(car).estimator_vehicle_file.read_text().splitlines()[:6]
    assert any(f"--nominal-load {nominal_load} --theta peaks" in line for line in header)
    # the same curves: the fit converges to its tolerance, and along the objective's flat directions the
    # coefficients move with the last bits of the Magic Formula's rounding (another CPU, another libm), so
    # the curves are compared, to 1e-4 of the peak force, not the coefficients
    from services.common.tire import MagicFormulaTire
    s = np.linspace(-1.0, 1.0, 81)
    for fz in (2500.0, 5000.0, 8000.0):
        for a in (0.0, 0.05, 0.2):
            f1 = np.array(MagicFormulaTire(made.tire).combined_forces(s, np.full_like(s, a), fz, 1.0))
            f2 = np.array(MagicFormulaTire(shipped.tire).combined_forces(s, np.full_like(s, a), fz, 1.0))
            assert np.max(np.abs(f1 - f2)) < 1e-4 * fz, (fz, a, np.max(np.abs(f1 - f2)))
    for k in ("nominal_load", "theta_x", "theta_y"):
        assert getattr(made.tire, k) == pytest.approx(getattr(shipped.tire, k), rel=1e-4)
    text = capsys.readouterr().out
    assert "fitted peaks" in text and "vdse convention" in text


def test_apply_car_scales_torques_and_layers_plant_parameters():
    sc = load_scenario("split_accel_brake")
    assert apply_car(sc, load_car("paper_car")) is sc            # the paper car changes nothing
    suv = load_car("suv")
    s2 = apply_car(sc, suv)
    k = suv.torque_scale
    assert s2.car == "suv" and s2.overrides[1].torque == tuple(t * k for t in sc.overrides[1].torque)
    assert s2.driver.max_brake_torque == pytest.approx(sc.driver.max_brake_torque * k)
    assert s2.plant == suv.plant and s2.plant_tire == suv.plant_tire
    assert apply_car(s2, suv) is s2
    with pytest.raises(ConfigError, match="already made for car suv"):
        apply_car(s2, load_car("paper_car"))


def test_scenario_plant_keys_go_over_the_car(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('name = "s"\nset = "calibration"\nduration = 1.0\n[plant]\nmotor_lag = 0.03\n')
    s2 = apply_car(load_scenario(str(p)), load_car("suv"))
    assert s2.plant.motor_lag == 0.03 and s2.plant.roll_stiffness == load_car("suv").plant.roll_stiffness


@pytest.mark.parametrize("name", ["serpentine", "split_accel_brake", "abs_split_mu_brake", "tcs_ice_pull_away",
                                  "wet_limit_cornering", "mu_step_braking", "abs_curve_low_mu_patch",
                                  "clothoid_split_mu"])
def test_every_evaluation_scenario_runs_on_the_suv(name):
    sc = load_scenario(name)
    sc = dataclasses.replace(sc, duration=min(sc.duration, 3.0 if name != "abs_split_mu_brake" else 4.0))
    r = run_plant(sc, clean_sensors=True, car="suv")
    log = r.log
    assert all(np.all(np.isfinite(v)) for v in log.values())
    fz = np.stack([log[f"true_fz_{w}"] for w in WHEELS], -1)
    np.testing.assert_allclose(fz.sum(axis=1), 2050.0 * 9.81, rtol=1e-9)     # the SUV's weight
    if name == "abs_split_mu_brake":
        assert abs(r.internals["psi"][-1]) < math.radians(5) and log["ax"][-100:].mean() < -2.5


def test_car_and_vehicle_arguments(tmp_path):
    sc = dataclasses.replace(load_scenario("serpentine"), duration=0.5)
    with pytest.raises(ConfigError, match="either a car"):
        simulate(sc, car="suv", vehicle=load_vehicle())
    with pytest.raises(ConfigError, match="no such car"):
        simulate(sc, car="no_such_car")
    bad = tmp_path / "bad_car.toml"
    bad.write_text('name = "x"\nestimator_vehicle = "paper_car.toml"\n[vehicle]\nmass = -3\n')
    with pytest.raises(ConfigError, match="vehicle.mass") as ei:
        load_car(str(bad))
    assert str(bad) in str(ei.value)
    bad.write_text('name = "x"\nestimator_vehicle = "nope.toml"\n')
    with pytest.raises(ConfigError, match="missing"):
        load_car(str(bad)).estimator_vehicle_file
    a = simulate(sc, clean_sensors=True)
    b = simulate(sc, clean_sensors=True, car="paper_car")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_cli_simulate_with_car(tmp_path, capsys):
    out = tmp_path / "o.csv"
    sc = tmp_path / "s.toml"
    sc.write_text('name = "s"\nset = "calibration"\nduration = 1.0\n[initial]\nspeed_kmh = 30\n[speed]\npoints = [[0, 30]]\n')
    assert vdse_main(["simulate", "--scenario", str(sc), "--car", "suv", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "(suv)" in err and "real-time factor" in err and "suv.toml" in err
    assert vdse_main(["simulate", "--scenario", str(sc), "--car", "truck", "--out", str(out)]) == 2


def test_tire_rig_samples_and_conventions(tmp_path):
    s = pure_slip_samples("suv", loads=(3000.0, 5000.0, 7000.0))
    lon = s["alpha"] == 0
    assert np.all(np.sign(s["fx"][lon]) == np.sign(s["slip"][lon]))
    assert np.all(np.sign(s["fy"][~lon]) == -np.sign(s["alpha"][~lon]))          # vdse: F_y opposite
    iso = pure_slip_samples("suv", loads=(3000.0, 5000.0, 7000.0), alpha_convention="iso")
    np.testing.assert_array_equal(iso["alpha"], -s["alpha"])
    np.testing.assert_array_equal(iso["fy"], s["fy"])
    out = tmp_path / "r.csv"
    assert rig_main(["--car", "suv", "--out", str(out), "--alpha-convention", "iso"]) == 0
    assert out.read_text().splitlines()[0] == "# alpha_convention = iso"
    assert rig_main(["--car", "suv", "--out", str(out), "--loads", "3000,x"]) == 2
    with pytest.raises(ConfigError):
        pure_slip_samples("suv", loads=(-1.0,))
