"""The state filter's process and measurement models (Eq. 16-18) on X = [v_X, v_Y, r], Z = [a_X, a_Y, r].

The longitudinal tire forces come from the RLS stage (inputs); the lateral forces are computed at
each cubature point from the lateral Magic Formula with the combined slip of Eq. 9, the slip angles
of Eq. 7 and slip ratios of Eq. 5 at that point, the vertical loads of Eq. 8 and the latest mu_max
of each wheel (Eq. 17-18: "Fy from the lateral MF with the latest mu_max").
All functions are vectorised over a leading axis of points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.params import VehicleConfig
from services.common.tire import MagicFormulaTire
from services.common.vehicle import body_forces, slip_angles, slip_ratio, wheel_velocities, yaw_moment


@dataclass(frozen=True)
class ModelInputs:
    """u(k): everything the models need besides the state, for one sample."""

    dt: float
    steer: float
    omega: np.ndarray   # (4,) measured wheel speeds [rad/s]
    fx: np.ndarray      # (4,) RLS longitudinal forces [N]
    fz: np.ndarray      # (4,) vertical loads, Eq. 8 [N]
    mu: np.ndarray      # (4,) latest peak friction per wheel [-]
    speed_wheels: tuple = ()   # wheels whose speeds form the v_X measurement (empty: Eq. 18 only)
    to_cg: object = None       # affine map of wheel speeds to the CG (see state_ckf.core)
    yaw_rate_meas: float = 0.0
    alpha_lag: np.ndarray | None = None   # (4,) relaxed slip angles of the previous sample (None: no relaxation)
    relax_gain: np.ndarray | float = 0.0  # (4,) share of the kinematic slip angle taken this step (Eq. R1)


def relaxation_gain(dt: float, v_xw, relaxation_length: float):
    """Eq. R1's gain: the share of the kinematic slip angle a tire of relaxation length sigma takes over
    dt at wheel speed v_xw, g = 1 - exp(-|v_xw| dt / sigma) (first-order lag in travelled distance); in
    [0, 1) (a time step that is not positive takes nothing)."""
    return 1.0 - np.exp(-np.abs(v_xw) * max(dt, 0.0) / relaxation_length)


def relaxed_slip_angle(alpha, u: ModelInputs):
    """Eq. R1 (our extension, beyond the paper): the slip angle the contact patch carries,
    alpha_r(k) = alpha_r(k-1) + g (alpha(k) - alpha_r(k-1)); with no relaxation, alpha itself."""
    if u.alpha_lag is None:
        return alpha
    return u.alpha_lag + u.relax_gain * (alpha - u.alpha_lag)


class VehicleModel:
    def __init__(self, vehicle: VehicleConfig):
        self.p = vehicle.vehicle
        self.tire = MagicFormulaTire(vehicle.tire)

    def wheel_kinematics(self, X: np.ndarray, u: ModelInputs):
        """Slip ratio (Eq. 5), slip angle (Eq. 7) and wheel-frame velocities (Eq. 6) at states X (..., 3)."""
        v_xw, v_yw = wheel_velocities(X[..., 0], X[..., 1], X[..., 2], u.steer, self.p)
        return slip_ratio(u.omega, v_xw, self.p.wheel_radius), slip_angles(v_xw, v_yw)

    def tire_forces(self, X: np.ndarray, u: ModelInputs):
        """(F_x, F_y) per wheel at states X: F_x from the RLS, F_y from the combined lateral MF."""
        lam, alpha = self.wheel_kinematics(X, u)
        fy = self.tire.lateral_force(lam, relaxed_slip_angle(alpha, u), u.fz, u.mu)
        fx = np.broadcast_to(u.fx, fy.shape)
        return fx, fy

    def accelerations(self, X: np.ndarray, u: ModelInputs):
        """(a_X, a_Y, r') of Eq. 18 and the yaw line of Eq. 17."""
        return self._accelerations(X, u)[:3]

    def _accelerations(self, X, u):
        v_xw, v_yw = wheel_velocities(X[..., 0], X[..., 1], X[..., 2], u.steer, self.p)
        lam, alpha = slip_ratio(u.omega, v_xw, self.p.wheel_radius), slip_angles(v_xw, v_yw)
        fy = self.tire.lateral_force(lam, relaxed_slip_angle(alpha, u), u.fz, u.mu)
        fx = np.broadcast_to(u.fx, fy.shape)
        FX, FY, _, _ = body_forces(fx, fy, u.steer)
        return FX / self.p.mass, FY / self.p.mass, yaw_moment(fx, fy, u.steer, self.p) / self.p.yaw_inertia, v_xw

    def f(self, X: np.ndarray, u: ModelInputs) -> np.ndarray:
        """Eq. 17 (explicit Euler over T = dt): X(k+1) = X(k) + T [r v_Y + a_X, -r v_X + a_Y, M_z/I_z]."""
        ax, ay, rdot, _ = self._accelerations(X, u)
        vx, vy, r = X[..., 0], X[..., 1], X[..., 2]
        T = u.dt
        return np.stack([vx + T * (r * vy + ax), vy + T * (-r * vx + ay), r + T * rdot], axis=-1)

    def h(self, X: np.ndarray, u: ModelInputs) -> np.ndarray:
        """Eq. 18: Z = [a_X, a_Y, r], and with ``u.speed_wheels`` a fourth row: the mean longitudinal
        velocity (Eq. 6) of those wheels (our extension, see core.py)."""
        ax, ay, _, v_xw = self._accelerations(X, u)
        rows = [ax, ay, X[..., 2]]
        if u.speed_wheels:
            v = u.to_cg(v_xw, u.steer, u.yaw_rate_meas)
            rows.append(v[..., list(u.speed_wheels)].mean(axis=-1))
        return np.stack(rows, axis=-1)
