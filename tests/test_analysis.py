"""analysis/mu_observability.py: its input model and its recall bound behave as their docstrings say."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from services.common.params import WHEELS
from services.mu_sp import core as mc
from vdse import evaluation as ev

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mo():
    spec = importlib.util.spec_from_file_location("mu_observability", ROOT / "analysis" / "mu_observability.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return ev.simulate_cached("abs_split_mu_brake", seed=0, rate_hz=100.0, duration=6.0,
                              cache_dir=tmp_path_factory.mktemp("sim"))


def test_gauss_markov_has_its_std_and_correlation(mo):
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 400.0, 0.01)
    x = mo.gauss_markov(rng, t, 0.2, 0.5)
    assert abs(x.std() - 0.2) < 0.02
    lag = 50                                    # 0.5 s = one correlation time: exp(-1)
    r = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert abs(r - np.exp(-1.0)) < 0.05


def test_truth_inputs_without_error_are_the_truth(mo, log):
    cols = mo.truth_inputs(log, 0.0, 0.0, 0.5, seed=0)
    moving = np.abs(log["true_vx"]) > 1.0
    for w in WHEELS:
        np.testing.assert_allclose(cols[f"slip_{w}"][moving], log[f"true_slip_{w}"][moving], atol=1e-12)
        np.testing.assert_allclose(cols[f"fx_{w}"], log[f"true_fx_{w}"], atol=1e-9)
    assert np.all(cols["cov"][:, 0] == 0.0)


def test_speed_error_enters_the_slip_as_dv_over_vx(mo, log):
    exact = mo.truth_inputs(log, 0.0, 0.0, 0.5, seed=0)
    noisy = mo.truth_inputs(log, 0.05, 0.0, 0.5, seed=0)
    dv = noisy["vx"] - exact["vx"]
    k = np.argmax(np.abs(log["true_vx"]))
    w = WHEELS[0]
    # slip = (omega r - vx) / vx: a +dv error lowers the slip by about (1 + slip) dv / vx
    expect = -(1.0 + log[f"true_slip_{w}"][k]) * dv[k] / log["true_vx"][k]
    assert noisy[f"slip_{w}"][k] - exact[f"slip_{w}"][k] == pytest.approx(expect, rel=0.02, abs=1e-6)
    assert 0.02 < dv.std() < 0.08


def test_recall_bound_falls_with_the_tire_model_error_and_with_forgetting(mo, log):
    from services.common.params import load_vehicle

    vehicle = load_vehicle(None)
    cfg = mc.FrictionConfig()
    tight = mo.recall_bound(log, vehicle, cfg, 0.005, np.inf)
    loose = mo.recall_bound(log, vehicle, cfg, 0.05, np.inf)
    forget = mo.recall_bound(log, vehicle, cfg, 0.005, 1.0)
    got = [w for w in WHEELS if tight[w] is not None]
    assert got, "no observable sample on abs_split_mu_brake"
    for w in got:
        assert 0.0 <= loose[w] <= tight[w] <= 1.0
        assert forget[w] <= tight[w]
    assert any(loose[w] < tight[w] for w in got)


def test_the_stage_on_exact_truth_covers_the_true_mu(mo, log):
    """Fed the truth with a small stated error, the interval holds the true mu nearly always."""
    from services.common.params import load_vehicle

    vehicle = load_vehicle(None)
    cols = mo.truth_inputs(log, 0.01, 0.01, 0.5, seed=1)
    out = mo.run_friction(cols, vehicle, mc.FrictionConfig(speed_std_floor=0.01))
    for w in WHEELS:
        mu = log[f"true_mu_{w}"]
        inside = (out[f"mu_lo_{w}"] <= mu) & (mu <= out[f"mu_hi_{w}"])
        assert inside[len(mu) // 3:].mean() > 0.6


def test_the_accelerometer_offset_is_read_from_the_log_and_a_known_offset_is_subtracted(log):
    """analysis/accel_bias_floor.py: the offset of a run is the mean of the measured a_X less the truth's
    d v_X/dt - r v_Y; a log whose a_X carries 0.07 m/s^2 more reads 0.07 more, and the replay with the offset
    known does not learn a bias (accel_offset_std = accel_bias_drift = 0)."""
    spec = importlib.util.spec_from_file_location("accel_bias_floor", ROOT / "analysis" / "accel_bias_floor.py")
    abf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(abf)
    base = abf.accel_offset(log)
    assert abs(base) < 0.2                                      # a 1-sigma 0.05 m/s^2 draw, plus noise
    shifted = {**log, "ax": np.asarray(log["ax"]) + 0.07}
    assert abs(abf.accel_offset(shifted) - base - 0.07) < 1e-9
    known = {**log, "ax": np.asarray(log["ax"]) - base}
    assert abs(abf.accel_offset(known)) < 1e-9
    est = ev.run_method(known, abf.METHOD, state_filter_overrides={"accel_offset_std": 0.0, "accel_bias_drift": 0.0})
    assert np.all(np.asarray(est["ax_bias"]) == 0.0) and np.all(np.asarray(est["ax_bias_std"]) == 0.0)


def test_at_the_combined_slip_limit_on_ice_the_plant_has_the_least_lateral_stiffness():
    """analysis/lateral_stiffness.py's claim (the `feedback` miss note): at 12 % slip on mu 0.1 the plant's
    tire is the softest, the filter with the road's mu next, without feedback (mu_0 = 1) 10x stiffer; in pure
    slip all three agree within 10 % (the reference road)."""
    spec = importlib.util.spec_from_file_location("lateral_stiffness", ROOT / "analysis" / "lateral_stiffness.py")
    ls = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ls)
    for car, vfile in ev.select_cars("all").items():
        s = ls.stiffness(car, vfile, 0.12, 0.1, 3500.0)
        assert abs(s["plant"]) < abs(s["filter_road_mu"]) < 0.2 * abs(s["filter_mu0"]), (car, s)
        pure = ls.stiffness(car, vfile, 0.0, 0.1, 3500.0)
        assert abs(pure["filter_road_mu"] / pure["plant"] - 1.0) < 0.1, (car, pure)


def test_the_torque_gain_of_a_run_is_read_against_the_same_run_without_gain_errors(log):
    """analysis/interval_calibration.py: the same seed simulated with ``torque_gain_error = 0`` differs from
    the log in the torque columns only, and by the gains the sensor model drew for that seed (seed 0:
    +0.16, -0.80, +0.54, +1.96 % at 1.5 % 1-sigma, services/sensor_sim/sensors.py's order of draws)."""
    import dataclasses

    from services.sensor_sim import core as sim
    from services.sensor_sim.sensors import SensorParams

    spec = importlib.util.spec_from_file_location("interval_calibration", ROOT / "analysis" / "interval_calibration.py")
    ic = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ic)
    sc = dataclasses.replace(sim.load_scenario("abs_split_mu_brake"), duration=6.0)
    free = sim.run_plant(sc, rate_hz=100.0, seed=0, sensors=dataclasses.replace(SensorParams(), torque_gain_error=0.0)).log
    drawn = np.random.Generator(np.random.PCG64(0)).normal(0.0, 1.0, 7)[3:] * SensorParams().torque_gain_error
    g = ic.gain_error(log, free)
    assert [g[w] for w in WHEELS] == pytest.approx(list(drawn), abs=2e-4)
    for k in ("ax", "ay", "yaw_rate", "steer", *(f"omega_{w}" for w in WHEELS)):
        assert np.array_equal(np.asarray(log[k]), np.asarray(free[k])), k
    assert ic.gain_error(free, free) == {w: 0.0 for w in WHEELS}


def _module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "analysis" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_jittered_indices_keep_the_first_sample_and_their_step_bounds():
    jr = _module("jittered_rate")
    idx = jr.jittered_indices(20000, 1, 9, 1000)
    steps = np.diff(idx)
    assert idx[0] == 0 and idx[-1] < 20000 and steps.min() == 1 and steps.max() == 9
    assert abs(steps.mean() - 5.0) < 0.1                                  # 200 Hz on average
    assert np.array_equal(idx, jr.jittered_indices(20000, 1, 9, 1000))    # seeded: the same draw
    assert not np.array_equal(idx, jr.jittered_indices(20000, 1, 9, 1001))


def test_a_log_with_jittered_steps_is_estimated_as_well_as_a_uniform_one(tmp_path):
    """analysis/jittered_rate.py's claim on one case: the filter takes each step's own dt, so 1 kHz samples kept
    at steps of 1-9 ms (the step changing by up to 9x from one sample to the next) give v_X and beta about as
    well as the uniform 1 kHz and 100 Hz logs (split_accel_brake, paper car, 6 s, seed 0: v_X 0.0085 against
    0.0079 and 0.0091 m/s). The same samples relabelled at their mean step, as a filter that took a fixed step
    would see them, give 0.0206 m/s: the v_X bound is the one that catches it."""
    jr = _module("jittered_rate")
    fast = ev.simulate_cached("split_accel_brake", seed=0, rate_hz=1000.0, duration=6.0, cache_dir=tmp_path)
    slow = ev.simulate_cached("split_accel_brake", seed=0, rate_hz=100.0, duration=6.0, cache_dir=tmp_path)
    jit = jr.jittered_log(fast, 1, 9, jr.JITTER_SEED)
    assert set(jit) == set(fast) and len(jit["t"]) < len(fast["t"]) / 4
    vfile = ev.shipped_cars()["paper_car"]
    st = {name: jr.replay_metrics(lg, vfile)["state"] for name, lg in (("jit", jit), ("1k", fast), ("100", slow))}
    for key in ("vx_rmse", "beta_rmse_deg"):
        worse = max(st["1k"][key], st["100"][key])
        assert st["jit"][key] <= 1.5 * worse, (key, st)
