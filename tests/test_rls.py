"""Tire-force RLS (Eq. 10-15) on data made by the wheel-spin equation (Eq. 2)."""
import numpy as np

from services.common.params import GRAVITY, load_vehicle
from services.tire_force_rls.core import RLSConfig, TireForceRLS, rls_update


def _static_loads(p):
    """Eq. 8 at rest: each wheel carries m_w g plus its half of its axle's share of the sprung weight."""
    L, ms = p.lf + p.lr, p.mass - 4 * p.wheel_mass
    front, rear = ms * GRAVITY * p.lr / (2 * L), ms * GRAVITY * p.lf / (2 * L)
    return p.wheel_mass * GRAVITY + np.array([front, front, rear, rear])


def _run(fx_true_of_t, n=600, dt=0.01, noise=0.0, seed=0):
    """Integrate one wheel-speed trace per wheel under force fx_true(t) and feed the RLS."""
    veh = load_vehicle()
    p = veh.vehicle
    rng = np.random.default_rng(seed)
    rls = TireForceRLS(veh, RLSConfig(torque_lag=0.0))   # this test wheel has no motor lag
    st = rls.initial_state()
    omega = np.full(4, 40.0)
    fz = _static_loads(p)
    est, true = [], []
    for k in range(n):
        t = k * dt
        fx = fx_true_of_t(t)
        torque = fx * p.wheel_radius + np.array([20.0, 22.0, 18.0, 21.0])  # all wheels spin up gently
        # exact integration of a constant-torque wheel over one step (forces held)
        omega = omega + dt * (torque - (fx + p.rolling_resistance * fz * np.tanh(omega / 0.5)) * p.wheel_radius) / p.wheel_inertia
        meas = {"t": t, "ax": 0.0, "ay": 0.0, "steer": 0.0, "yaw_rate": 0.0}
        for i, w in enumerate(("fl", "fr", "rl", "rr")):
            meas[f"omega_{w}"] = omega[i] + noise * rng.normal()
            meas[f"torque_{w}"] = torque[i]
        st, out = rls.step(st, meas)
        est.append([out[f"fx_{w}"] for w in ("fl", "fr", "rl", "rr")])
        true.append(fx)
    return np.array(est), np.array(true)


def test_rls_update_scalar_algebra():
    # with psi = R and no forgetting, one update from P -> inf jumps to y/psi
    for y, want in ((29.0, 100.0), (-58.0, -200.0)):
        theta, P = rls_update(0.0, 1e12, y, 0.29, 1.0)
        assert abs(theta - want) < 1e-9 * abs(want)
        # the covariance collapses to 1 / psi^2 per unit noise; the (1 - K psi) P form of Eq. 15 cancels
        # catastrophically at P(0) = 1e12 (1 - K psi = 8e-14), so only to ~1e-5 relative
        assert abs(P * 0.29**2 - 1.0) < 1e-4


def test_rls_converges_to_constant_force_within_1_percent():
    fx = np.array([250.0, -300.0, 180.0, 120.0])
    est, true = _run(lambda t: fx)
    err = np.abs(est[-100:] - fx) / np.abs(fx)
    assert err.max() < 0.01, err.max()


def test_rls_follows_a_step():
    fx0, fx1 = np.array([200.0, 200.0, 100.0, 100.0]), np.array([-400.0, -350.0, -300.0, -250.0])
    est, true = _run(lambda t: fx0 if t < 3.0 else fx1)
    k_step = 300
    # lambda = 0.95 per 1 ms = 0.95**10 per 10 ms sample: the steady gain is K psi = 1 - lambda, so the
    # error shrinks by lambda per sample: within 1 % 10 samples (0.1 s) after the step, and one sample
    # after it the estimate has moved (1 - lambda) of the way, up to the differentiator's lag
    lam = 0.95 ** 10
    assert np.all(np.abs(est[k_step + 10:] - fx1) / np.abs(fx1) < 0.01)
    frac = (est[k_step] - fx0) / (fx1 - fx0)
    assert np.all(np.abs(frac - (1 - lam)) < 0.1), frac


def test_rls_filters_wheel_speed_noise():
    fx = np.array([250.0, 250.0, 250.0, 250.0])
    est, _ = _run(lambda t: fx, noise=0.05, seed=5)
    assert np.abs(est[-200:] - fx).mean() < 25.0
