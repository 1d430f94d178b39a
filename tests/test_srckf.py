"""The SRCKF of Table 2 against exact references: a linear Kalman filter and a dense-covariance CKF; the
compiled filter against the readable one (services/common/srckf.py's predict/update), step by step.

Tolerances follow from the numerics. The oracle (Householder QR) and the compiled algebra (modified
Gram-Schmidt) compute the same unique factor in a different order: on one step from the same state they
agree to a few ulps times the factor's condition number (< 1e4 for the random states below), so 1e-9
relative is tight and holds on any CPU. Over 1000 steps of the linear model, rounding grows only as fast as
the filter's own error dynamics allow (they are stable), so 1e-9 absolute holds there too.
"""
import dataclasses

import numpy as np
import pytest

from services.common import srckf
from services.common.layout import new_record
from services.common.params import load_vehicle
from services.state_ckf import core as ckf_core
from services.state_ckf.core import ASRCKFStateFilter, SRCKFStateFilter, StateFilterConfig
from services.state_ckf.model import MODEL_INPUTS, measurement_model, process_model, relaxation_gain


def test_cubature_points_eq19():
    xi = srckf.unit_cubature_points(3)
    assert xi.shape == (6, 3)
    np.testing.assert_array_equal(xi[:3], np.sqrt(3) * np.eye(3))
    np.testing.assert_array_equal(xi[3:], -np.sqrt(3) * np.eye(3))
    # the rule reproduces the first two moments of N(0, I)
    np.testing.assert_allclose(xi.mean(axis=0), 0.0)
    np.testing.assert_allclose(xi.T @ xi / 6, np.eye(3))


def test_tria_is_lower_triangular_square_root():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 7))
    C = srckf.tria(A)
    assert np.allclose(np.triu(C, 1), 0.0)
    assert np.all(np.diag(C) >= 0)
    np.testing.assert_allclose(C @ C.T, A @ A.T, rtol=1e-13, atol=1e-13)


def test_srckf_equals_exact_kalman_filter_on_linear_model():
    rng = np.random.default_rng(42)
    n, m, dt = 3, 2, 0.01
    F = np.array([[1.0, dt, 0.5 * dt**2], [0.0, 1.0, dt], [0.0, 0.0, 0.98]])
    H = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Q = np.diag([1e-6, 1e-4, 1e-3])
    R = np.diag([1e-2, 4e-2])
    f = lambda X, u: X @ F.T
    h = lambda X, u: X @ H.T
    x_kf = np.array([1.0, -0.5, 0.2])
    P_kf = np.diag([0.5, 0.3, 0.1])
    x_ck, S_ck = x_kf.copy(), np.linalg.cholesky(P_kf)
    truth = x_kf.copy()
    worst_x = worst_P = 0.0
    for _ in range(1000):
        truth = F @ truth + rng.multivariate_normal(np.zeros(n), Q)
        z = H @ truth + rng.multivariate_normal(np.zeros(m), R)
        # exact KF
        x_kf = F @ x_kf
        P_kf = F @ P_kf @ F.T + Q
        Sz = H @ P_kf @ H.T + R
        K = P_kf @ H.T @ np.linalg.inv(Sz)
        x_kf = x_kf + K @ (z - H @ x_kf)
        P_kf = (np.eye(n) - K @ H) @ P_kf
        # SRCKF
        x_ck, S_ck = srckf.predict(x_ck, S_ck, f, np.linalg.cholesky(Q))
        x_ck, S_ck, *_ = srckf.update(x_ck, S_ck, z, h, np.linalg.cholesky(R))
        worst_x = max(worst_x, np.abs(x_ck - x_kf).max())
        worst_P = max(worst_P, np.abs(S_ck @ S_ck.T - P_kf).max())
    assert worst_x < 1e-9 and worst_P < 1e-9, (worst_x, worst_P)


def test_shapes_are_validated():
    with pytest.raises(ValueError, match="S must be"):
        srckf.predict(np.zeros(3), np.eye(2), lambda X, u: X, np.eye(3))
    with pytest.raises(ValueError, match="S_R must be"):
        srckf.update(np.zeros(3), np.eye(3), np.zeros(2), lambda X, u: X[:, :2], np.eye(3))
    with pytest.raises(ValueError, match="f must return"):
        srckf.predict(np.zeros(3), np.eye(3), lambda X, u: X[:, :2], np.eye(3))


def test_compiled_algebra_equals_exact_kalman_filter_on_linear_model():
    """time_update / measurement_update (the compiled SRCKF algebra) on a linear model: the exact KF."""
    rng = np.random.default_rng(43)
    n, m, dt = 3, 2, 0.01
    F = np.array([[1.0, dt, 0.5 * dt**2], [0.0, 1.0, dt], [0.0, 0.0, 0.98]])
    H = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    q, r = np.array([1e-6, 1e-4, 1e-3]), np.array([1e-2, 4e-2])
    x_kf, P_kf = np.array([1.0, -0.5, 0.2]), np.diag([0.5, 0.3, 0.1])
    x, S = x_kf.copy(), np.linalg.cholesky(P_kf)
    truth = x_kf.copy()
    X = np.empty((6, 3))
    worst = 0.0
    for _ in range(1000):
        truth = F @ truth + rng.normal(0, np.sqrt(q))
        z = H @ truth + rng.normal(0, np.sqrt(r))
        x_kf = F @ x_kf
        P_kf = F @ P_kf @ F.T + np.diag(q)
        K = P_kf @ H.T @ np.linalg.inv(H @ P_kf @ H.T + np.diag(r))
        x_kf = x_kf + K @ (z - H @ x_kf)
        P_kf = (np.eye(n) - K @ H) @ P_kf
        srckf.cubature_points_into(x, S, X)
        x_p, S_p = np.empty(3), np.empty((3, 3))
        srckf.time_update(X @ F.T, np.sqrt(q), x_p, S_p)
        srckf.cubature_points_into(x_p, S_p, X)
        x, S, innov, S_z = np.empty(3), np.empty((3, 3)), np.empty(m), np.empty((m, m))
        srckf.measurement_update(x_p, X, X @ H.T, z, np.sqrt(r), x, S, innov, S_z)
        assert np.allclose(np.triu(S, 1), 0.0) and np.all(np.diag(S) >= 0)
        worst = max(worst, np.abs(x - x_kf).max(), np.abs(S @ S.T - P_kf).max())
    assert worst < 1e-9, worst


def test_tria_mgs_equals_tria():
    rng = np.random.default_rng(2)
    for k in (3, 7, 10):
        A = rng.normal(size=(3, k)) * np.array([[1.0], [1e-2], [1e-4]])
        L = np.empty((3, 3))
        srckf.tria_mgs(A.copy(), L)
        np.testing.assert_allclose(L, srckf.tria(A), rtol=1e-12, atol=1e-18)


def _model_functions(par):
    """The vehicle model kernels as the oracle's vectorised f(X, u) and h(X, u)."""
    def f(X, u):
        Xp = np.empty_like(X)
        process_model(par, u, np.ascontiguousarray(X), Xp)
        return Xp

    def h(X, u):
        Z = np.empty((X.shape[0], 3 + int(u["speed_row"]) + int(u["ref_row"]) + int(u["rest_row"]) + int(u["rest_yaw_row"])))
        measurement_model(par, u, np.ascontiguousarray(X), Z)
        return Z
    return f, h


def _random_inputs(rng, t, mu=True):
    speed = rng.uniform(3.0, 30.0)
    row = {"t": t, "steer": rng.uniform(-0.1, 0.1), "ax": rng.uniform(-6, 4), "ay": rng.uniform(-6, 6),
           "yaw_rate": rng.uniform(-0.5, 0.5)}
    for w in ("fl", "fr", "rl", "rr"):
        row[f"omega_{w}"] = speed / 0.29 * (1 + rng.uniform(-0.05, 0.05))
        row[f"fx_{w}"] = rng.uniform(-2000, 1500)
        if mu:
            row[f"mu_{w}"] = rng.uniform(0.1, 1.2)
    return row


@pytest.mark.parametrize("kind", ["asrckf", "srckf"])
def test_compiled_filter_step_equals_oracle(kind):
    """filter_step against the oracle predict/update with the same model, noise and inputs, one step from
    each of 200 random states (x, S) of all N_STATES (body states and relaxed slip angles) and input pairs
    (the rows z_4 or the kinematic reference's, z_5 and z_6 as the kernel chose them)."""
    from services.state_ckf.model import N_STATES
    rng = np.random.default_rng(11)
    filt = ckf_core.make_state_filter(kind, load_vehicle())
    par = filt.params[0]
    f, h = _model_functions(par)
    xi = srckf.unit_cubature_points(N_STATES)
    scale = np.array([0.3, 0.1, 0.01, 0.01, 0.01, 0.01, 0.01, 0.003])    # ..., the gyro offset
    worst = 0.0
    rest_yaw_rows = ref_rows = 0
    for trial in range(200):
        prev, cur = _random_inputs(rng, 1.0), _random_inputs(rng, 1.01, mu=trial % 3 != 0)
        if trial % 5 == 0:                            # now and then a car at walking pace (the z_5 row), and
            for w in ("fl", "fr", "rl", "rr"):        # rolling as Ackermann says (the z_6 row, gated)
                prev[f"omega_{w}"] = cur[f"omega_{w}"] = rng.uniform(0.0, 4.0)
            for d in (prev, cur):
                d["steer"], d["yaw_rate"] = rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01)
        st = filt.initial_state()
        st, _ = filt.step(st, prev)                   # u(k-1), z(k-1) and t_prev of a real step
        s = st[0]
        A = rng.normal(size=(N_STATES, N_STATES)) * scale
        s["S"] = np.linalg.cholesky(A @ A.T + np.diag(1e-2 * scale ** 2))
        s["x"] = s["x"] + rng.normal(0, scale)
        x0, S0 = s["x"].copy(), s["S"].copy()
        T = 0.01
        # oracle: predict
        u_prev = new_record(MODEL_INPUTS)
        u_prev[0] = s["u_prev"]
        u_prev[0]["dt"] = T
        steer = 0.5 * (s["u_prev"]["steer"] + cur["steer"])  # steer_hold "first_order": at the step's middle
        u_prev[0]["steer"], u_prev[0]["cos_d"], u_prev[0]["sin_d"] = steer, np.cos(steer), np.sin(steer)
        Q = np.empty(N_STATES)
        ckf_core.process_noise(par, s["z_prev"], float(np.mean(s["u_prev"]["mu"])), float(x0[0]), T, Q)
        x_p, S_p = srckf.predict(x0, S0, f, np.diag(np.sqrt(Q)), u_prev[0], xi)
        # the kernel's step; its u(k) holds the rows it chose
        new, _ = filt.step(st, cur)
        u = new[0]["u_prev"].copy()
        z = [cur["ax"], cur["ay"], cur["yaw_rate"]]
        R3 = np.empty(3)
        ckf_core.measurement_noise(par, np.array(z), T, R3)
        R = list(R3)
        if u["speed_row"]:
            u2 = new_record(MODEL_INPUTS)
            u2[0] = u
            z4, r4 = ckf_core.wheel_speed_measurement(par, u2[0], new[0]["wheel_excess"],
                                                      new[0]["wheel_slide"], x_p[0],
                                                      float((S_p @ S_p.T)[0, 0]), T)
            z.append(z4)
            R.append(r4)
        elif u["ref_row"]:                            # no wheel: the kinematic reference measured instead
            ref_rows += 1
            z.append(u["ref_speed"])
            R.append(ckf_core.per_sample_variance(par, u["ref_var"], 0.0, T))
        if u["rest_row"]:
            sd = par["rest_vy_std"] / (1.0 - abs(x_p[0]) / par["low_speed"])
            z.append(0.0)
            R.append(ckf_core.per_sample_variance(par, sd * sd, 0.0, T))
        if u["rest_yaw_row"]:
            rest_yaw_rows += 1
            sd = par["rest_yaw_rate_std"] / (1.0 - abs(x_p[0]) / par["low_speed"])
            z.append(0.0)
            R.append(ckf_core.per_sample_variance(par, sd * sd, 0.0, T))
        x_o, S_o, *_ = srckf.update(x_p, S_p, np.array(z), h, np.diag(np.sqrt(R)), u, xi)
        u3 = new_record(MODEL_INPUTS)
        u3[0] = u
        ckf_core.forward_bound(par, u3[0], x_o)     # the kernel's rule after the update ("bounded")
        x_c, S_c = new[0]["x"], new[0]["S"]
        worst = max(worst, np.max(np.abs(x_c - x_o) / np.maximum(1.0, np.abs(x_o))),
                    np.max(np.abs(S_c - S_o)) / np.max(np.abs(S_o)))
    assert worst < 1e-9, worst
    assert rest_yaw_rows > 0            # the z_6 row was compared too
    assert ref_rows > 0                 # ... and the kinematic reference's row


def test_square_root_factor_matches_dense_ckf_on_vehicle_model():
    """On the nonlinear vehicle model, the oracle's S stays lower triangular and S S^T equals a dense CKF's P."""
    rng = np.random.default_rng(7)
    filt = SRCKFStateFilter(load_vehicle())
    par = filt.params[0]
    f, h = _model_functions(par)
    from services.state_ckf.model import N_STATES
    xi = srckf.unit_cubature_points(N_STATES)
    Q = np.diag([1e-4, 1e-4, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-10])
    R = np.diag([1e-2, 1e-2, 1e-5])
    x_s = np.array([15.0, 0.1, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    S = np.diag([0.5, 0.2, 0.02, 0.01, 0.01, 0.01, 0.01, 0.005])
    x_d, P = x_s.copy(), S @ S.T
    u = new_record(MODEL_INPUTS)[0]
    worst = 0.0
    for k in range(300):
        row = _random_inputs(rng, 0.01 * k)
        inp = ckf_core.INPUTS.pack(row)[0]
        ckf_core.model_inputs(par, inp, u)
        u["dt"] = 0.01
        z = np.array([0.7, 1.5 * np.sin(0.01 * k), 0.1]) + rng.normal(0, [0.1, 0.1, 0.003])
        x_s, S = srckf.predict(x_s, S, f, np.sqrt(Q), u, xi)
        x_s, S, *_ = srckf.update(x_s, S, z, h, np.sqrt(R), u, xi)
        assert np.allclose(np.triu(S, 1), 0.0)
        # dense-covariance CKF (Arasaratnam & Haykin 2009, Sec. III)
        X = x_d + xi @ np.linalg.cholesky(P).T
        Xp = f(X, u)
        x_d = Xp.mean(axis=0)
        P = (Xp - x_d).T @ (Xp - x_d) / (2 * N_STATES) + Q
        X = x_d + xi @ np.linalg.cholesky(P).T
        Z = h(X, u)
        zm = Z.mean(axis=0)
        Pzz = (Z - zm).T @ (Z - zm) / (2 * N_STATES) + R
        Pxz = (X - x_d).T @ (Z - zm) / (2 * N_STATES)
        K = Pxz @ np.linalg.inv(Pzz)
        x_d = x_d + K @ (z - zm)
        P = P - K @ Pzz @ K.T
        worst = max(worst, np.abs(S @ S.T - P).max(), np.abs(x_s - x_d).max())
    assert worst < 1e-9, worst


def _sensor_rows(n=400):
    rng = np.random.default_rng(3)
    rows = []
    for k in range(n):
        t = 0.01 * k
        row = {"t": t, "steer": 0.05 * np.sin(t), "ax": 0.5 + rng.normal(0, 0.05), "ay": 2.0 * np.sin(t),
               "yaw_rate": 0.2 * np.sin(t)}
        for i, w in enumerate(("fl", "fr", "rl", "rr")):
            row[f"omega_{w}"] = (12.0 + 0.5 * t) / 0.29 * (1.01 + 0.001 * i)
            row[f"torque_{w}"] = 40.0
            row[f"fx_{w}"] = 120.0 + 3 * i
            row[f"mu_{w}"] = 0.85
        rows.append(row)
    return rows


def test_asrckf_without_adaptation_equals_srckf_exactly():
    veh = load_vehicle()
    a = ASRCKFStateFilter(veh, StateFilterConfig(adaptive=False))
    s = SRCKFStateFilter(veh, StateFilterConfig())
    sa, ss = a.initial_state(), s.initial_state()
    for row in _sensor_rows():
        sa, oa = a.step(sa, row)
        ss, os_ = s.step(ss, row)
        assert oa == os_          # bit for bit


def test_asrckf_adapts_and_differs_from_srckf():
    veh = load_vehicle()
    a, s = ASRCKFStateFilter(veh), SRCKFStateFilter(veh)
    sa, ss = a.initial_state(), s.initial_state()
    for row in _sensor_rows():
        sa, oa = a.step(sa, row)
        ss, os_ = s.step(ss, row)
    assert oa["vy"] != os_["vy"]
    P = np.array(oa["cov"]).reshape(3, 3)
    assert np.all(np.linalg.eigvalsh(P) > 0)


def _noise(cfg, z_q, z_r, mu):
    from services.state_ckf.model import N_STATES
    par = ASRCKFStateFilter(load_vehicle(), cfg).params[0]
    Q, R = np.empty(N_STATES), np.empty(3)
    ckf_core.process_noise(par, np.asarray(z_q, float), mu, 100.0, 1.0, Q)    # far above low_speed; Q per 1 s
    ckf_core.measurement_noise(par, np.asarray(z_r, float), par["measurement_correlation_time"], R)
    return Q[:3], R


def test_adaptive_noise_bounded_positive_definite():
    adaptive_noise = _noise
    cfg = StateFilterConfig()
    for z in ([0, 0, 0], [60.0, 60.0, 6.0], [-3, 4, 0.5]):
        for mu in (0.05, 0.5, 1.5):
            Q, R = adaptive_noise(cfg, z, z, mu)
            assert np.all(Q >= np.array(cfg.q_min)) and np.all(Q <= np.array(cfg.q_max))
            assert np.all(R >= np.array(cfg.r_min)) and np.all(R <= np.array(cfg.r_max))
    # Eq. 21-22 directions: Q grows with excitation and falls with mu (the lateral rows: v_X's has kappa 0,
    # its model takes the RLS forces: StateFilterConfig, "kappa, rho"); R falls with excitation. The shipped
    # (calibrated) constants put R at the Eq. 35 bounds in every state and Q_r at q_max already at moderate
    # excitation, so the directions are checked with hand-set constants inside the bounds
    cfg = dataclasses.replace(cfg, c_q=(1e-4,) * 9, d_q=(1e-3, 1e-3, 1e-5), c_r1=1e-2, d_r1=10.0,
                              c_r21=1e-3, d_r21=10.0, c_r22=1e-2, d_r22=1.0, c_r3=1e-4, d_r3=1.0)
    Q0, R0 = adaptive_noise(cfg, [0, 0, 0], [0, 0, 0], 1.0)
    Q1, R1 = adaptive_noise(cfg, [2, 3, 0.3], [2, 3, 0.3], 1.0)
    Q2, _ = adaptive_noise(cfg, [2, 3, 0.3], [2, 3, 0.3], 0.3)
    assert np.all(Q1 > Q0) and np.all(R1 < R0) and np.all(Q2[1:] > Q1[1:]) and Q2[0] == Q1[0]


def test_brake_held_at_standstill_does_not_drive_vx_below_zero():
    """split_accel_brake stops with the brake torque held. Read by Eq. 10, that torque is a braking force
    T / R at rest; the RLS holds such a wheel (``brake_hold_speed``: the body's m a_x shared instead), so
    v_X stays at 0 with the defaults, and so it does without the filter's low-speed terms and forward bound.
    Without the hold and without both, Eq. 16 integrates the 'force' to about -1 m/s; the old defence
    against it, Q_vx grown at low speed (``low_speed_q_vx``), or the forward bound alone (braking forces do
    not reverse the car), holds v_X at about 0 too."""
    from services.sensor_sim import core as sim
    from services.tire_force_rls.core import RLSConfig, make_tire_force_estimator
    from services.common.logformat import MEASURED
    scn = dataclasses.replace(sim.load_scenario("split_accel_brake"), duration=7.0)
    log = sim.simulate(scn, rate_hz=100, seed=0)
    veh = load_vehicle()
    stop = (log["t"] >= 6.0) & (log["t"] <= 7.0)
    assert np.all(np.abs(log["true_vx"][stop]) < 0.11)

    def worst_at_stop(cfg, rls_cfg=RLSConfig()):
        rls = make_tire_force_estimator(veh, rls_cfg)
        ckf = ASRCKFStateFilter(veh, cfg)
        rs, cs, err = rls.initial_state(), ckf.initial_state(), []
        for k in range(len(log["t"])):
            s = {c: float(log[c][k]) for c in MEASURED}
            rs, f = rls.step(rs, s)
            cs, out = ckf.step(cs, {**s, **f})
            if stop[k]:
                err.append(abs(out["vx"] - log["true_vx"][k]))
        return max(err)

    no_hold = RLSConfig(brake_hold_speed=0.0)
    assert worst_at_stop(StateFilterConfig()) < 0.2
    assert worst_at_stop(StateFilterConfig(low_speed=0.0, forward_only=False)) < 0.2
    assert worst_at_stop(StateFilterConfig(low_speed=0.0, forward_only=False), no_hold) > 0.5
    assert worst_at_stop(StateFilterConfig(low_speed_q_vx=1.0, forward_only=False), no_hold) < 0.2
    assert worst_at_stop(StateFilterConfig(low_speed=0.0), no_hold) < 0.2


def test_relaxation_gain_is_a_share_of_the_step():
    v = [0.0, 10.0, -10.0, 1e4]
    g = [relaxation_gain(0.01, x, 0.45) for x in v]
    np.testing.assert_allclose(g[:3], [0.0, 1.0 - np.exp(-0.1 / 0.45), 1.0 - np.exp(-0.1 / 0.45)], rtol=1e-14)
    assert g[3] == pytest.approx(1.0)
    assert all(relaxation_gain(-0.01, x, 0.45) == 0.0 for x in v)   # time going back takes nothing


def test_relaxed_tire_removes_the_model_floor_of_the_sideslip(tmp_path):
    """With noise-free sensors what is left of the beta error is the model's. The plant's tire builds up its
    side force over its relaxation length; the relaxed model (Eq. R1) must take most of that error away
    (full serpentine: 0.123 -> 0.030 deg), with the same fixed Q/R."""
    from services.sensor_sim.core import load_scenario, simulate
    from vdse import evaluation as ev
    from vdse.metrics import compute_metrics
    log = simulate(load_scenario("serpentine"), seed=0, clean_sensors=True)
    log = {k: v[:1000] for k, v in log.items()}                      # 10 s, three steering periods
    rmse = {}
    for sigma in (0.0, 0.45):
        f = tmp_path / f"relax_{sigma}.toml"
        f.write_text(f"[tire]\nrelaxation_length = {sigma}\n")
        est = ev.run_method(log, "SRCKF+SP", f)
        rmse[sigma] = compute_metrics(est, log)["state"]["beta_rmse_deg"]
    assert rmse[0.45] < 0.5 * rmse[0.0], rmse


def test_normalized_innovation_squared_is_the_quadratic_form():
    """NIS = nu^T (S_z S_z^T)^-1 nu for a lower-triangular S_z, against numpy's solve."""
    from services.common.srckf import normalized_innovation_squared
    rng = np.random.default_rng(7)
    for m in (1, 3, 5):
        L = np.tril(rng.normal(size=(m, m)))
        L[np.diag_indices(m)] = np.abs(L[np.diag_indices(m)]) + 0.5
        nu = rng.normal(size=m)
        expect = float(nu @ np.linalg.solve(L @ L.T, nu))
        assert normalized_innovation_squared(nu, L) == pytest.approx(expect, rel=1e-12)


def test_a_pull_away_on_ice_keeps_the_spinning_wheels_out(tmp_path):
    """tcs_ice_pull_away: all four wheels spin up together at t ~ 0.8-1 s with the car at walking pace. With
    the wheel gate wide at low speed (``low_speed_q_vx`` = 1, the old default: Q_vx grown there) they were
    inside it; the spin-up gate (wheel speed change against the measured a_X) keeps them out of z_4, on its
    own (the kinematic reference off), and without it (``wheel_spin_gate`` = 10^6 m/s; and the two sigma terms
    of the same e_i off, ``low_speed_rim_motion = false`` and ``slip_excess_std = false``, which keep them out
    too) v_X follows them.
    With the shipped defaults (no low-speed growth, the kinematic reference on) v_X stays closer still.
    Measured (seeds 0-2, 100 Hz and 1 kHz): 0.33-0.34 m/s worst error after 1.5 s with the spin gate alone,
    1.13-1.40 m/s without it, 0.13-0.15 with the defaults; the bounds leave room for rounding and tire-model
    differences, not for the failure."""
    from vdse import evaluation as ev
    from vdse.estimator import Estimator

    log = ev.simulate_cached("tcs_ice_pull_away", seed=0, rate_hz=100.0, duration=4.0)
    gate_only = tmp_path / "spin_gate_only.toml"              # the kinematic reference off: the spin gate alone
    gate_only.write_text("[state_filter]\nwheel_drift_gate = 0.0\nlow_speed_q_vx = 1.0\n")
    off = tmp_path / "no_gate.toml"
    off.write_text("[state_filter]\nwheel_spin_gate = 1e6\nwheel_drift_gate = 0.0\nlow_speed_q_vx = 1.0\n"
                   "low_speed_rim_motion = false\nslip_excess_std = false\n")
    after = log["t"] > 1.5
    err_gate = np.abs(Estimator(vehicle_file=gate_only).replay(log)["vx"] - log["true_vx"])[after].max()
    err_none = np.abs(Estimator(vehicle_file=off).replay(log)["vx"] - log["true_vx"])[after].max()
    err_both = np.abs(Estimator().replay(log)["vx"] - log["true_vx"])[after].max()
    assert err_gate < 0.5 < 1.0 < err_none, (err_gate, err_none)
    assert err_both < 0.25, err_both
