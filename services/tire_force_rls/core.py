"""Tire longitudinal force by recursive least squares, per wheel (Section 3.1, Eq. 10-15).

The wheel-spin equation (Eq. 2) in identification form (Eq. 10-11):

    y_ij = T_ij - F_f,ij R - I_w omega'_ij = R * F_X,ij + e,     psi = R,  Theta = F_X.

Because psi = R diag(1,1,1,1) and the forgetting matrix is lambda_y I (Sec. 3.1), the 4-wheel RLS
decouples exactly into four scalar RLS filters; we run them as one vectorised update.

Wheel acceleration (the paper: "differentiating wheel rotation rate and high-pass filter"): a
band-limited differentiator, the backward-Euler discretisation of omega'_f = s/(tau s + 1) omega,

    d_k = (omega_k - omega_{k-1} + tau d_{k-1}) / (tau + dt_k),

with tau = ``accel_filter_tau`` (20 ms default: at 100 Hz it passes the wheel-slip dynamics below
~8 Hz and attenuates wheel-speed sensor noise). dt_k comes from the time stamps (non-uniform OK).
The rolling resistance F_f = f_roll F_z uses F_z from Eq. 8 with the measured a_x, a_y.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from vdse.params import WHEELS, VehicleConfig, load_vehicle
from vdse.vehicle import rolling_resistance_force, vertical_loads

FX_KEYS = tuple(f"fx_{w}" for w in WHEELS)
FZ_KEYS = tuple(f"fz_{w}" for w in WHEELS)
OMEGA_KEYS = tuple(f"omega_{w}" for w in WHEELS)
TORQUE_KEYS = tuple(f"torque_{w}" for w in WHEELS)


@dataclass(frozen=True)
class RLSConfig:
    """Configuration of the tire-force RLS (TOML section ``[rls]`` of a vehicle file)."""

    forgetting: float = field(default=0.95, metadata={"lo": 0.5, "hi": 1.0})          # lambda_y, Sec. 3.1
    initial_covariance: float = field(default=1.0e4, metadata={"lo": 0.0, "hi": 1e12, "lo_open": True})  # P_y(0) [N^2 per N^2 m^2]
    accel_filter_tau: float = field(default=0.02, metadata={"lo": 0.0, "hi": 1.0})     # tau of the differentiator [s]


@dataclass(frozen=True)
class RLSState:
    theta: np.ndarray          # F_X estimate per wheel [N]
    P: np.ndarray              # per-wheel covariance
    omega_prev: np.ndarray     # last wheel speeds [rad/s]
    domega: np.ndarray         # filtered wheel acceleration [rad/s^2]
    t_prev: float | None


def rls_update(theta, P, y, psi, forgetting):
    """Eq. 12-15 for decoupled scalar regressors: returns (theta, P, K, e)."""
    e = y - psi * theta                                  # Eq. 12
    K = P * psi / (forgetting + psi * P * psi)           # Eq. 14
    theta = theta + K * e                                # Eq. 13
    P = (1.0 - K * psi) * P / forgetting                 # Eq. 15
    return theta, P, K, e


class TireForceRLS:
    """The tire-force estimator role: sensors in, per-wheel F_X (and the F_z it used) out."""

    name = "tire_force_rls"

    def __init__(self, vehicle: VehicleConfig | None = None, config: RLSConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or RLSConfig()

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> RLSState:
        theta = np.zeros(4)
        if from_outputs is not None and all(k in from_outputs for k in FX_KEYS):
            theta = np.array([float(from_outputs[k]) for k in FX_KEYS])
        return RLSState(theta=theta, P=np.full(4, self.config.initial_covariance),
                        omega_prev=np.zeros(4), domega=np.zeros(4), t_prev=None)

    def wheel_acceleration(self, state: RLSState, omega: np.ndarray, t: float) -> np.ndarray:
        """Band-limited derivative of the measured wheel speeds (module docstring)."""
        if state.t_prev is None:
            return np.zeros(4)
        dt = t - state.t_prev
        tau = self.config.accel_filter_tau
        return (omega - state.omega_prev + tau * state.domega) / (tau + dt)

    def step(self, state: RLSState, inputs: Mapping[str, float]) -> tuple[RLSState, dict]:
        p = self.vehicle.vehicle
        t = float(inputs["t"])
        omega = np.array([float(inputs[k]) for k in OMEGA_KEYS])
        torque = np.array([float(inputs[k]) for k in TORQUE_KEYS])
        fz = vertical_loads(float(inputs["ax"]), float(inputs["ay"]), p)
        domega = self.wheel_acceleration(state, omega, t)
        y = torque - rolling_resistance_force(omega, fz, p) * p.wheel_radius - p.wheel_inertia * domega   # Eq. 10
        theta, P, _, _ = rls_update(state.theta, state.P, y, p.wheel_radius, self.config.forgetting)
        new = RLSState(theta=theta, P=P, omega_prev=omega, domega=domega, t_prev=t)
        out = {"t": t}
        out.update({k: float(v) for k, v in zip(FX_KEYS, theta)})
        out.update({k: float(v) for k, v in zip(FZ_KEYS, fz)})
        return new, out
