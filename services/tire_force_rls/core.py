"""Tire longitudinal force by recursive least squares, per wheel (Section 3.1, Eq. 10-15).

The wheel-spin equation (Eq. 2) in identification form (Eq. 10-11):

    y_ij = T_ij - F_f,ij R - I_w omega'_ij = R * F_X,ij + e,     psi = R,  Theta = F_X.

Forgetting factor. The paper's lambda_y = 0.95 is a per-sample factor at its sample rate, which it does
not give; we take it as 0.95 per ``forgetting_dt`` = 1 ms (a 1 kHz controller, as the dSPACE
MicroAutoBox of the paper's tests typically runs), i.e. a memory of ~20 ms, and apply it at any rate as
lambda = 0.95^(dt / 1 ms) (0.60 at 100 Hz). Read literally at 100 Hz, 0.95 gives a 0.2 s memory, and the
force lags every braking onset by that much (RMS force error 70 N instead of 24 N on clothoid_split_mu).
Set ``forgetting_dt = 0`` for a plain per-sample factor.

Because psi = R diag(1,1,1,1) and the forgetting matrix is lambda_y I (Sec. 3.1), the 4-wheel RLS
decouples exactly into four scalar RLS filters; we run them as one vectorised update.

Wheel acceleration (the paper: "differentiating wheel rotation rate and high-pass filter"): a
band-limited differentiator, the backward-Euler discretisation of omega'_f = s/(tau s + 1) omega,

    d_k = (omega_k - omega_{k-1} + tau d_{k-1}) / (tau + dt_k),

with tau = ``accel_filter_tau`` (20 ms default: at 100 Hz it passes the wheel-slip dynamics below
~8 Hz and attenuates wheel-speed sensor noise). dt_k comes from the time stamps (non-uniform OK).
The rolling resistance F_f = f_roll F_z uses F_z from Eq. 8 with the measured a_x, a_y.

Motor torque lag (our addition): the inverter reports the torque it commands; the torque at the wheel
follows through the current loop, modelled as a first-order lag of ``torque_lag`` seconds (0 = the
paper's Eq. 10 as printed). Without it every fast torque change shows as a force transient of
(dT/dt tau)/R, a few hundred N at the end of a braking phase.

Locked wheels (our addition; the paper is silent). When a braked wheel stops turning while the car moves
(omega R < ``lock_ratio`` x the fastest wheel's omega R, fastest above ``lock_speed``), the friction brake
holds it: the torque it transmits is no longer the reported torque, so Eq. 10 would turn the whole
commanded brake torque into tire force. For such wheels the force is taken from the body instead: the
IMU's m a_x minus the forces of the rolling wheels, shared among the locked wheels in proportion to F_z,
and the RLS of that wheel restarts from there.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.params import WHEELS, VehicleConfig, load_vehicle
from services.common.vehicle import rolling_resistance_force, vertical_loads

FX_KEYS = tuple(f"fx_{w}" for w in WHEELS)
FZ_KEYS = tuple(f"fz_{w}" for w in WHEELS)
OMEGA_KEYS = tuple(f"omega_{w}" for w in WHEELS)
TORQUE_KEYS = tuple(f"torque_{w}" for w in WHEELS)


@dataclass(frozen=True)
class RLSConfig:
    """Configuration of the tire-force RLS (TOML section ``[rls]`` of a vehicle file)."""

    forgetting: float = field(default=0.95, metadata={"lo": 0.5, "hi": 1.0})          # lambda_y, Sec. 3.1
    forgetting_dt: float = field(default=0.001, metadata={"lo": 0.0, "hi": 1.0})       # [s] step lambda_y refers to
    initial_covariance: float = field(default=1.0e4, metadata={"lo": 0.0, "hi": 1e12, "lo_open": True})  # P_y(0) [N^2 per N^2 m^2]
    accel_filter_tau: float = field(default=0.02, metadata={"lo": 0.0, "hi": 1.0})     # tau of the differentiator [s]
    torque_lag: float = field(default=0.015, metadata={"lo": 0.0, "hi": 1.0})           # [s]
    lock_ratio: float = field(default=0.3, metadata={"lo": 0.0, "hi": 1.0})
    lock_speed: float = field(default=2.0, metadata={"lo": 0.0})                       # [m/s]


@dataclass(frozen=True)
class RLSState:
    theta: np.ndarray          # F_X estimate per wheel [N]
    P: np.ndarray              # per-wheel covariance
    omega_prev: np.ndarray     # last wheel speeds [rad/s]
    domega: np.ndarray         # filtered wheel acceleration [rad/s^2]
    t_prev: float | None
    torque_act: np.ndarray | None = None   # lag-filtered torque [N m]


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

    def forgetting(self, state: RLSState, t: float) -> float:
        """lambda_y for this step (module docstring)."""
        c = self.config
        if c.forgetting_dt <= 0.0 or state.t_prev is None:
            return c.forgetting
        return c.forgetting ** ((t - state.t_prev) / c.forgetting_dt)

    def locked_wheel_forces(self, theta, omega, torque, fz, ax):
        """Replace the force of locked, braked wheels by the body's share (module docstring)."""
        c = self.config
        p = self.vehicle.vehicle
        v = omega * p.wheel_radius
        v_ref = float(np.max(v))
        locked = (v < c.lock_ratio * v_ref) & (torque < 0.0) & (v_ref > c.lock_speed)
        if not locked.any() or locked.all():
            return theta
        rest = p.mass * ax - float(np.sum(theta[~locked]))
        share = fz * locked / float(np.sum(fz[locked]))
        return np.where(locked, np.minimum(rest, 0.0) * share, theta)

    def step(self, state: RLSState, inputs: Mapping[str, float]) -> tuple[RLSState, dict]:
        p = self.vehicle.vehicle
        t = float(inputs["t"])
        omega = np.array([float(inputs[k]) for k in OMEGA_KEYS])
        torque = np.array([float(inputs[k]) for k in TORQUE_KEYS])
        fz = vertical_loads(float(inputs["ax"]), float(inputs["ay"]), p)
        domega = self.wheel_acceleration(state, omega, t)
        if state.torque_act is None or self.config.torque_lag <= 0.0:
            torque_act = torque
        else:
            dt = t - state.t_prev
            torque_act = state.torque_act + dt / (self.config.torque_lag + dt) * (torque - state.torque_act)
        y = torque_act - rolling_resistance_force(omega, fz, p) * p.wheel_radius - p.wheel_inertia * domega   # Eq. 10
        theta, P, _, _ = rls_update(state.theta, state.P, y, p.wheel_radius, self.forgetting(state, t))
        theta = self.locked_wheel_forces(theta, omega, torque, fz, float(inputs["ax"]))
        new = RLSState(theta=theta, P=P, omega_prev=omega, domega=domega, t_prev=t, torque_act=torque_act)
        out = {"t": t}
        out.update({k: float(v) for k, v in zip(FX_KEYS, theta)})
        out.update({k: float(v) for k, v in zip(FZ_KEYS, fz)})
        return new, out


def make_tire_force_estimator(vehicle: VehicleConfig | None = None, config: RLSConfig | None = None,
                              backend: str = "numpy") -> TireForceRLS:
    """The RLS in the chosen implementation ("numpy": this module; "numba": fast.py, same numerics)."""
    from services.state_ckf.core import _check_backend
    _check_backend(backend)
    if backend == "numba":
        from .fast import NumbaTireForceRLS
        return NumbaTireForceRLS(vehicle, config)
    return TireForceRLS(vehicle, config)
