"""Tests of the sensor simulator (services/sensor_sim): plant invariants, road map, convergence,
determinism, scenario validation and sanity of the paper's scenarios. Seeded, no wall clock."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.sensor_sim.core import list_scenarios, load_scenario, run_plant, simulate
from services.sensor_sim.driver import ReferencePath
from services.sensor_sim.sensors import measure
from services.sensor_sim.tire import PlantTire
from services.common.logformat import MEASURED, TRUTH, read_log, write_csv
from services.common.params import WHEELS, ConfigError, load_vehicle
from services.common.tire import MagicFormulaTire

VEH = load_vehicle().vehicle


def wheel_spin_acceleration(torque, fx, fz, omega, p):
    """Eq. 2 over arrays (the test's own reference): I_w omega' = T - (F_x + f_roll F_z tanh(omega/0.5)) R."""
    return (torque - (fx + p.rolling_resistance * fz * np.tanh(omega / 0.5)) * p.wheel_radius) / p.wheel_inertia


def body_accelerations(fx, fy, steer, p):
    """Eq. 1 over arrays (the test's own reference): the tire forces' resultant in body axes over m and the
    yaw moment over I_z; fx, fy (n, 4) in the wheel frames, the front wheels steered by steer (n,)."""
    d = np.where([True, True, False, False], np.asarray(steer)[:, None], 0.0)
    fbx, fby = fx * np.cos(d) - fy * np.sin(d), fx * np.sin(d) + fy * np.cos(d)
    xi = np.array([p.lf, p.lf, -p.lr, -p.lr])
    yi = np.array([1.0, -1.0, 1.0, -1.0]) * 0.5 * p.track
    return fbx.sum(-1) / p.mass, fby.sum(-1) / p.mass, (xi * fby - yi * fbx).sum(-1) / p.yaw_inertia


def _w(log, prefix):
    return np.stack([log[f"{prefix}_{w}"] for w in WHEELS], axis=-1)


@pytest.fixture(scope="module")
def split_run():
    return run_plant("split_accel_brake", clean_sensors=True)


@pytest.fixture(scope="module")
def serp_run():
    return run_plant("serpentine", clean_sensors=True)


# ------------------------------------------------------------------ API / format
def test_columns_time_base_and_rate():
    sc = dataclasses.replace(load_scenario("lane_change"), duration=2.0)
    log = simulate(sc, rate_hz=50.0, seed=1)
    for c in (*MEASURED, *TRUTH):
        assert c in log and len(log[c]) == 101, c
        assert np.all(np.isfinite(log[c])), c
    assert log["t"][0] == 0.0
    np.testing.assert_allclose(np.diff(log["t"]), 1 / 50.0, rtol=0, atol=1e-12)


def test_shipped_scenarios():
    scs = {s.name: s for s in list_scenarios()}
    for name in ("clothoid_split_mu", "split_accel_brake", "serpentine"):
        assert scs[name].set == "evaluation"
    assert sum(s.set == "calibration" for s in scs.values()) >= 3
    assert all(0 < s.duration <= 60 and s.description for s in scs.values())
    c = scs["clothoid_split_mu"]
    assert len(c.road.sections) == 6 and sum(seg.kind == "straight" for seg in c.path) == 3
    mus = {m for sec in c.road.sections for m in (sec.left, sec.right)}
    assert min(mus) <= 0.3 and max(mus) >= 0.85 and any(0.45 <= m <= 0.6 for m in mus)


# ------------------------------------------------------------------ plant invariants
def test_wheel_spin_equation(split_run):
    """I_w omega' = T_app - F_x R - f_roll F_z R tanh(omega/0.5), checked against the *logged* omega.

    Clean sensors, so torque_* is the actuator's actual (lagged) torque; T_app applies the plant's
    friction-brake law (a braking torque times tanh(omega/omega_b)). Same instant: exact (1e-9) against the
    plant's internal applied torque. Over time: on a 1 kHz log of the harsh split-mu lock-up test the model
    omega' integrated with the trapezoid rule matches the logged change of omega to 0.2 rad/s^2 at the 95th
    percentile (~0.1 N m), 1 rad/s^2 at the 99th and to 2 % of the peak |omega'| at worst, except in the 1 ms intervals where the
    road mu under that wheel steps (the force, hence omega', is discontinuous there).
    """
    log, pp = split_run.log, split_run.scenario.plant
    om, tq = _w(log, "omega"), _w(log, "torque")
    tapp = np.where(tq >= 0, tq, tq * np.tanh(om / pp.brake_omega))
    np.testing.assert_allclose(split_run.internals["t_applied"], tapp, atol=1e-9)
    omd = wheel_spin_acceleration(tapp, _w(log, "true_fx"), _w(log, "true_fz"), om, VEH)
    np.testing.assert_allclose(split_run.internals["omega_dot"], omd, atol=1e-9)

    sc = dataclasses.replace(split_run.scenario, duration=4.6)    # spin-up, lock on the patch, unlock
    fast = run_plant(sc, rate_hz=1000.0, clean_sensors=True).log
    om, tq = _w(fast, "omega"), _w(fast, "torque")
    tapp = np.where(tq >= 0, tq, tq * np.tanh(om / pp.brake_omega))
    omd = wheel_spin_acceleration(tapp, _w(fast, "true_fx"), _w(fast, "true_fz"), om, VEH)
    dt = fast["t"][1] - fast["t"][0]
    err = np.abs(np.diff(om, axis=0) - 0.5 * (omd[1:] + omd[:-1]) * dt) / dt     # [rad/s^2]
    step = np.diff(_w(fast, "true_mu"), axis=0) != 0
    step = step | np.roll(step, 1, 0) | np.roll(step, -1, 0)
    ok = err[~step]
    print("wheel-spin residual percentiles 50/95/99 [rad/s^2]:", np.percentile(ok, [50, 95, 99]), ok.max())
    assert np.percentile(ok, 95) < 0.2
    assert np.percentile(ok, 99) < 1.0
    assert ok.max() < 0.02 * np.abs(omd).max()
    assert np.abs(omd).max() > 300          # the test is harsh: lock-up and spin-up transients


def test_body_accelerations_are_tire_forces_over_mass(serp_run):
    """a_x = (sum F_xb - F_aero)/m, a_y = sum F_yb/m exactly; and a_x = dv_x/dt - r v_y,
    a_y = dv_y/dt + r v_x from the logged velocities within 0.03 m/s^2 (central differences, 100 Hz)."""
    log, pp = serp_run.log, serp_run.scenario.plant
    ax, ay, _ = body_accelerations(_w(log, "true_fx"), _w(log, "true_fy"), log["steer"], VEH)
    vx, vy, r = log["true_vx"], log["true_vy"], log["true_yaw_rate"]
    aero = 0.5 * pp.air_density * pp.drag_area * vx * np.abs(vx) / VEH.mass
    np.testing.assert_allclose(log["ax"], ax - aero, atol=1e-9)
    np.testing.assert_allclose(log["ay"], ay, atol=1e-9)
    dt = log["t"][1] - log["t"][0]
    ax_fd = (vx[2:] - vx[:-2]) / (2 * dt) - r[1:-1] * vy[1:-1]
    ay_fd = (vy[2:] - vy[:-2]) / (2 * dt) + r[1:-1] * vx[1:-1]
    assert np.abs(ax_fd - log["ax"][1:-1]).max() < 0.03
    assert np.abs(ay_fd - log["ay"][1:-1]).max() < 0.03
    assert np.abs(log["ax"][:50]).max() < 1e-3     # starts in equilibrium (no settling transient)
    # loads sum to the weight (load transfer only redistributes)
    np.testing.assert_allclose(_w(log, "true_fz").sum(axis=1), VEH.mass * 9.81, rtol=1e-9)


def test_load_transfer_and_roll(serp_run):
    """In a left turn (a_y > 0) the right wheels carry more; steady roll gradient ~3 deg/g."""
    log, it = serp_run.log, serp_run.internals
    fz = _w(log, "true_fz")
    k = np.argmax(log["ay"])
    assert fz[k, 1] > fz[k, 0] + 300 and fz[k, 3] > fz[k, 2] + 300
    grad = np.degrees(np.abs(it["phi"]).max()) / (np.abs(log["ay"]).max() / 9.81)
    assert 2.0 < grad < 4.5


def test_road_map_lookup_matches_sections():
    road = load_scenario("clothoid_split_mu").road
    s = np.linspace(-20, 1200, 12201)
    for d, side in ((0.7, "left"), (-0.7, "right")):
        want = np.full_like(s, road.mu)
        for sec in road.sections:
            want[(s >= sec.start) & (s < sec.end)] = getattr(sec, side)
        np.testing.assert_array_equal(road.mu_at(s, np.full_like(s, d)), want)


def _mu_brute(sc, it):
    """Road mu at each wheel from an independent, global nearest-point projection."""
    v = VEH
    xi = np.array([v.lf, v.lf, -v.lr, -v.lr]); yi = np.array([1, -1, 1, -1]) * v.track / 2
    c, s = np.cos(it["psi"])[:, None], np.sin(it["psi"])[:, None]
    wx = it["X"][:, None] + c * xi - s * yi
    wy = it["Y"][:, None] + s * xi + c * yi
    path = ReferencePath(sc.path, ds=0.05)
    n = int((it["odo"][-1] + 50) / 0.05)
    px, py, ph, ps = path.x[:n], path.y[:n], path.heading[:n], path.s[:n]
    out_s = np.empty_like(wx); out_d = np.empty_like(wx)
    for j in range(4):
        d2 = (wx[:, j, None] - px) ** 2 + (wy[:, j, None] - py) ** 2
        i = np.argmin(d2, axis=1)
        ex, ey = wx[:, j] - px[i], wy[:, j] - py[i]
        out_s[:, j] = ps[i] + np.cos(ph[i]) * ex + np.sin(ph[i]) * ey
        out_d[:, j] = -np.sin(ph[i]) * ex + np.cos(ph[i]) * ey
    return sc.road.mu_at(out_s, out_d), out_s


def test_true_mu_matches_road_map_straight(split_run):
    log, it = split_run.log, split_run.internals
    mu, _ = _mu_brute(split_run.scenario, it)
    np.testing.assert_array_equal(_w(log, "true_mu"), mu)
    assert set(np.unique(log["true_mu_fl"])) == {0.2, 0.85}
    assert set(np.unique(log["true_mu_fr"])) == {0.85}


def test_true_mu_matches_road_map_clothoid():
    sc = dataclasses.replace(load_scenario("clothoid_split_mu"), duration=12.0)   # into curve 1, 2 sections
    r = run_plant(sc, clean_sensors=True)
    mu, s = _mu_brute(sc, r.internals)
    got = _w(r.log, "true_mu")
    edges = np.array([e for sec in sc.road.sections for e in (sec.start, sec.end)])
    near = np.min(np.abs(s[..., None] - edges), axis=-1) < 0.05      # table resolution at a boundary
    assert np.all((got == mu) | near)
    assert len(np.unique(got)) >= 3


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_step_convergence():
    """Halving the integration step (500 Hz -> 1 kHz) changes the log by less than (max / RMS):

    * serpentine (smooth): v_x, v_y 1e-5 m/s; r 1e-5 rad/s; omega 1e-4 rad/s; F_x 0.1 N (max);
    * split-mu lock-up (harsh): v_x, v_y 5e-3 m/s and r 5e-3 rad/s max; omega 0.1 rad/s and F_x 30 N RMS.
      The peaks there (omega ~1 rad/s, F_x ~700 N for one sample) come from the instant a wheel
      crosses a mu step, which is resolved to one sub-step (2 ms at 500 Hz x |omega'| ~ 500 rad/s^2).
    Figures in docs/sensor_sim.md.
    """
    sc = dataclasses.replace(load_scenario("serpentine"), duration=6.0)
    a = run_plant(sc, clean_sensors=True, substep_hz=500.0).log
    b = run_plant(sc, clean_sensors=True, substep_hz=1000.0).log
    for k in ("true_vx", "true_vy", "true_yaw_rate"):
        assert np.abs(a[k] - b[k]).max() < 1e-5, k
    assert np.abs(_w(a, "omega") - _w(b, "omega")).max() < 1e-4
    assert np.abs(_w(a, "true_fx") - _w(b, "true_fx")).max() < 0.1

    sc = dataclasses.replace(load_scenario("split_accel_brake"), duration=5.0)
    a = run_plant(sc, clean_sensors=True, substep_hz=500.0).log
    b = run_plant(sc, clean_sensors=True, substep_hz=1000.0).log
    for k in ("true_vx", "true_vy", "true_yaw_rate"):
        assert np.abs(a[k] - b[k]).max() < 5e-3, k
    assert _rms(_w(a, "omega") - _w(b, "omega")) < 0.1
    assert _rms(_w(a, "true_fx") - _w(b, "true_fx")) < 30.0


# ------------------------------------------------------------------ sensors and determinism
def test_same_seed_same_bytes_other_seed_other_noise(tmp_path):
    sc = dataclasses.replace(load_scenario("wet_curve_braking"), duration=3.0)
    paths = []
    for i, seed in enumerate((7, 7, 8)):
        log = simulate(sc, seed=seed)
        p = tmp_path / f"log{i}.csv"
        write_csv(p, log, (*MEASURED, *TRUTH))
        paths.append(p)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    a, c = read_log(paths[0]), read_log(paths[2])
    assert not np.array_equal(a["ax"], c["ax"]) and not np.array_equal(a["omega_fl"], c["omega_fl"])
    np.testing.assert_array_equal(a["true_vx"], c["true_vx"])    # the plant does not depend on the seed


def test_clean_sensors_and_noise_figures(serp_run):
    clean = serp_run.log
    assert np.array_equal(clean["yaw_rate"], clean["true_yaw_rate"])
    assert np.array_equal(_w(clean, "omega"), serp_run.internals["omega"])
    truth = {k: clean[k] for k in MEASURED if k != "t"}
    noisy = measure(truth, VEH.steering_ratio, seed=3)
    e = noisy["ax"] - clean["ax"]
    assert 0.06 < np.std(e) < 0.10                              # 0.08 m/s^2 RMS
    e = noisy["yaw_rate"] - clean["yaw_rate"]
    assert math.radians(0.2) < np.std(e) < math.radians(0.4)    # 0.3 deg/s RMS
    assert np.allclose(noisy["ax"] / 0.01, np.round(noisy["ax"] / 0.01), atol=1e-6)   # 0.01 m/s^2 LSB
    c = clean["torque_fl"] > 5.0
    g = noisy["torque_fl"][c] / clean["torque_fl"][c]
    assert 0.93 < np.median(g) < 1.07 and np.median(g) != 1.0   # gain error ~1.5 % (1-sigma)


# ------------------------------------------------------------------ scenario validation
GOOD = """
name = "t"
set = "calibration"
duration = 2.0
[road]
mu = 0.8
"""


@pytest.mark.parametrize("text, needle", [
    (GOOD + "speeed = 3\n", "speeed"),
    (GOOD.replace('"calibration"', '"eval"'), "set"),
    (GOOD.replace("2.0", "-1.0"), "duration"),
    (GOOD + "[[road.section]]\nstart = 0\nend = 10\nmu = 0.2\n[[road.section]]\nstart = 5\nend = 20\nmu = 0.3\n", "overlap"),
    (GOOD + "[[road.section]]\nstart = 10\nend = 5\nmu = 0.2\n", "road.section[0]"),
    (GOOD + "[[torque_override]]\nstart = 1\nend = 2\ntorque = [1, 2, 3]\n", "torque_override[0].torque"),
    (GOOD + "[steering]\nmode = \"sine\"\nperiod = 3\n", "amplitude_deg"),
    (GOOD + "[path]\n[[path.segment]]\nkind = \"spiral\"\nlength = 3\n", "path.segment[0].kind"),
    (GOOD + "[speed]\npoints = [[0, 10], [0, 20]]\n", "speed.points[1]"),
    (GOOD + "[plant]\nroll_stiffness = -5\n", "plant.roll_stiffness"),
    (GOOD.replace("duration = 2.0", ""), "duration"),
    ("name = [\n", "TOML"),
])
def test_bad_scenario_names_problem_and_file(tmp_path, text, needle):
    p = tmp_path / "bad_scenario.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_scenario(str(p))
    assert str(p) in str(ei.value) and needle in str(ei.value)


def test_cli_bad_scenario_exit_2(tmp_path, capsys):
    from vdse.cli import main
    p = tmp_path / "bad.toml"
    p.write_text(GOOD.replace("0.8", "7.0"))
    assert main(["simulate", "--scenario", str(p), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "road.mu" in err and str(p) in err
    assert main(["simulate", "--scenario", "no_such_scenario", "--out", str(tmp_path / "o.csv")]) == 2


def test_cli_scenarios_lists_all(capsys):
    from vdse.cli import main
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for s in list_scenarios():
        assert s.name in out
    assert "evaluation" in out and "calibration" in out


def test_cli_simulate_writes_log(tmp_path):
    from vdse.cli import main
    p = tmp_path / "s.toml"
    p.write_text(GOOD + "[initial]\nspeed_kmh = 30\n[speed]\npoints = [[0, 30]]\n")
    out = tmp_path / "o.csv"
    assert main(["simulate", "--scenario", str(p), "--out", str(out), "--seed", "2", "--rate", "100"]) == 0
    log = read_log(out, required=(*MEASURED, *TRUTH))
    assert len(log["t"]) == 201
    assert abs(log["true_vx"][-1] - 30 / 3.6) < 0.2
    header = out.read_text().splitlines()[0].split(",")
    assert header == [*MEASURED, *TRUTH]


# ------------------------------------------------------------------ plant tire
def test_plant_tire_scalar_matches_vector_and_similarity():
    tire = PlantTire()
    rng = np.random.default_rng(0)
    k = rng.uniform(-1, 1, 200); a = rng.uniform(-0.4, 0.4, 200)
    fz = rng.uniform(500, 4000, 200); mu = rng.uniform(0.1, 1.2, 200)
    fx, fy = tire.forces(k, a, fz, mu)
    for i in range(200):
        sx, sy = tire.forces_scalar(k[i], a[i], fz[i], mu[i])
        assert abs(sx - fx[i]) < 1e-9 and abs(sy - fy[i]) < 1e-9
    # similarity: F(k, a; mu) = mu F(k/mu, a/mu; 1)
    fx1, fy1 = tire.forces(k * 0.3, a * 0.3, fz, 0.3)
    fx2, fy2 = tire.forces(k, a, fz, 1.0)
    np.testing.assert_allclose(fx1, 0.3 * fx2, atol=1e-9); np.testing.assert_allclose(fy1, 0.3 * fy2, atol=1e-9)
    # pure slip at the nominal load equals the Table-1 nominal curve; signs by the project convention
    est = MagicFormulaTire()
    fx, fy = tire.forces(np.array([0.1, -0.5]), np.array([0.0, 0.0]), 2000.0, 1.0)
    np.testing.assert_allclose(fx, est.fx0(np.array([0.1, -0.5]), 2000.0), rtol=1e-12)
    _, fy = tire.forces(0.0, 0.05, 2000.0, 1.0)
    assert fy < 0 and abs(fy + est.fy0_mag(0.05, 2000.0)) < 1e-9
    # combined slip is NOT the estimator's Eq. 9
    fxp, fyp = tire.forces(0.08, 0.06, 2200.0, 0.8)
    fxe, fye = est.combined_forces(0.08, 0.06, 2200.0, 0.8)
    assert abs(fxp - fxe) > 20 or abs(fyp - fye) > 20
    # mild load sensitivity of the longitudinal peak: mu_x lower at higher load
    ks = np.linspace(0, 0.5, 2001)
    assert tire.forces(ks, 0 * ks, 3000.0, 1.0)[0].max() / 3000 < tire.forces(ks, 0 * ks, 1500.0, 1.0)[0].max() / 1500


# ------------------------------------------------------------------ sanity of the paper's scenarios
def test_serpentine_lateral_acceleration(serp_run):
    log = serp_run.log
    assert 3.0 < np.abs(log["ay"]).max() < 5.0
    assert abs(np.mean(log["true_vx"]) * 3.6 - 35.0) < 3.0
    assert np.degrees(np.abs(log["steer"]).max() * VEH.steering_ratio) == pytest.approx(90.0, abs=1.0)


def test_split_accel_brake_locks_and_stays_finite(split_run):
    log = split_run.log
    for c in (*MEASURED, *TRUTH):
        assert np.all(np.isfinite(log[c])), c
    t = log["t"]
    brake = (t > 3.2) & (t < 6.0)
    sl = _w(log, "true_slip")
    assert -1.0 - 1e-9 <= sl[brake, 0].min() <= -0.3           # left front near lock-up on the 0.2 patch
    assert sl[brake, 1].min() > -0.15                           # right front on 0.85 stays stable
    accel = t < 2.6
    assert sl[accel, 0].max() > 0.2                             # left wheels spin up on the patch
    assert np.all(np.abs(sl) <= 1.0 + 1e-9)
    assert abs(split_run.internals["psi"][-1]) < 0.2            # no spin-out
    assert log["true_vx"][-1] < 0.2                             # came to rest


def test_ecu_substeps_keep_the_ecu_at_its_period():
    """The plant's sub-steps are the fewest of which the log's period and the ECU's are whole multiples."""
    from services.sensor_sim.core import ecu_substeps

    assert ecu_substeps(1 / 100, 10, 1e-3) == (10, 1)
    assert ecu_substeps(1 / 300, 4, 1e-3) == (10, 3)
    assert ecu_substeps(1 / 1000, 1, 1e-3) == (1, 1)
    assert ecu_substeps(1 / 2000, 1, 1e-3) == (1, 2)
    assert ecu_substeps(1 / 333, 4, 1e-3) == (4, 1)        # no common sub-step of >= 1/20 ms: every sub-step


def test_the_same_run_at_any_log_rate_is_the_same_manoeuvre():
    """The driver (100 Hz) and the ECU (1 ms) keep their own rates, so a split-mu ABS stop logged at 300 Hz or
    1 kHz is the stop logged at 100 Hz: at 1 kHz to rounding (the same 1 ms sub-steps), at 300 Hz to what the
    finer sub-steps change in the ABS cycles (0.43 deg of sideslip at most). With the driver at the log rate the
    300 Hz stop reached 5.1 deg of sideslip and the 100 Hz one 1.8 (1 kHz: 2.1 deg apart)."""
    from services.sensor_sim import core as sim

    logs = {r: sim.simulate("abs_split_mu_brake", rate_hz=r, seed=0, clean_sensors=True) for r in (100.0, 300.0, 1000.0)}
    t = np.arange(0.0, 8.5, 0.01)
    ref = np.degrees(logs[100.0]["true_beta"][: len(t)])
    for r, tol in ((1000.0, 1e-6), (300.0, 0.6)):
        idx = np.round(t * r).astype(int)
        beta = np.degrees(logs[r]["true_beta"][idx])
        assert np.max(np.abs(beta - ref)) <= tol, (r, float(np.max(np.abs(beta - ref))))
        assert np.max(np.abs(logs[r]["true_vx"][idx] - logs[100.0]["true_vx"][: len(t)])) <= max(tol, 0.1)
