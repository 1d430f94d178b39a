"""The state-filter role: SRCKF (fixed noise) and ASRCKF (adaptive Q and R, Eq. 20-22) on the vehicle
model of Eq. 16-18.

Timing (Table 2): processing sample k predicts from k-1 with u(k-1) and Q(k-1), then updates with
z(k), u(k) and R(k). The adaptive Q(k-1) uses |a_X|, |a_Y|, |r| measured at k-1, R(k) those measured
at k; mu_max in Eq. 21 is the mean of the four wheels' latest estimates (the paper has one mu_max).
Q and R are clipped to [min, max] per diagonal entry: the bounds of Eq. 35 that keep both positive
definite and bounded (Sec. 3.3).

Extension: a wheel-speed measurement of v_X (``wheel_speed_measurement``, on by default). In Eq. 16-18
nothing observes v_X: the F_X come from the RLS and a_X = sum(F)/m does not depend on v_X, so v_X is
integrated open loop and drifts with any force bias (drag, rolling resistance, torque gain error). We
add z_4 = the mean of the two middle values of omega_i R / (1 + lambda_i) (the two extremes dropped, so
one spinning or locked wheel does not enter), lambda_i = F_X,i / (C_0 F_z,i) the small-slip ratio with
C_0 the tire's initial slip stiffness, and h_4(X) = the mean of those wheels' v_X,w (Eq. 6). Its
standard deviation grows with the slip: sigma_4 = ``wheel_speed_std`` + ``wheel_slip_std_gain`` v max|lambda_i|
+ the spread of the two wheels, and is ``wheel_gate_std`` (measurement off in effect) when a wheel uses
more than ``wheel_gate_util`` of its friction (|F_X|/F_z > that x max(mu, ``wheel_gate_mu_floor``)), where
the small-slip correction fails (the floor keeps one wrong low mu from closing the gate, letting v_X drift,
which fakes slip and confirms the low mu: on split_accel_brake v_X RMSE 0.84 m/s without it, 0.24 with it); so under hard traction or braking the filter falls back on Eq. 17.
``wheel_speed_measurement = false``, ``low_speed = 0`` and ``lateral_relaxation = 0`` give the paper's
filter exactly.

Extension: tire lateral relaxation (``lateral_relaxation`` = sigma_alpha, 0.45 m by default). A tire
builds up its side force over about sigma of travel, so F_y lags the kinematic slip angle of Eq. 7 by
~sigma/v_X (46 ms at 35 km/h). Eq. 17-18 take F_y at the kinematic angle; the a_Y measurement then pulls
v_Y to the angle that explains the lagged force, and that lag was the sideslip error left with
noise-free sensors (serpentine: beta RMSE 0.123 deg clean, 0.021 with a plant without relaxation;
bench/beta_floor.py). Eq. R1 (ours): the contact patch carries the relaxed angle
alpha_r(k) = alpha_r(k-1) + g (alpha(k) - alpha_r(k-1)), g = 1 - exp(-|v_xw| T / sigma), and F_y is taken at
alpha_r. The filter keeps alpha_r(k-1) per wheel next to its state (not estimated: the 3-state filter of
the paper stays): the predict uses alpha_r(k-1) at every cubature point, the update alpha_r(k) of each
point (g from the predicted mean's wheel speeds), and after the update alpha_r(k) is taken at the
posterior mean. The first sample (and a restart from outputs) starts it at the kinematic angle.

Extension: low-speed process noise on v_X (``low_speed``, ``low_speed_q_vx``). Below ~1.5 m/s the model's
v_X rate is wrong: a brake torque held while the car stops reads as a braking force (the RLS sees
T = F_X R with the wheel at rest), so Eq. 16 drives v_X below zero while the wheel speeds read 0
(split_accel_brake: -1.6 m/s at standstill). Q_vx grows linearly from 0 at ``low_speed`` to
``low_speed_q_vx`` at standstill (of the prior v_X estimate, so a car sliding on four locked wheels at
speed is not affected), and z_4 holds v_X there; below ``low_speed`` the friction-use gate of z_4 is off
too (the held brake torque reads as a force near the friction limit; at that speed a wheel's slip can
move z_4 by less than the speed itself, and the two extreme wheels are dropped anyway).

Safeguard on the mu input: the road under the car must carry at least the measured acceleration, so the
mu used for F_y is at least ``mu_floor_margin`` x sqrt(a_X^2 + a_Y^2)/g. Without it one wrong low mu from
the friction stage saturates the modelled F_y below the measured a_Y and the filter diverges.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from services.common.params import GRAVITY, WHEELS, VehicleConfig, load_vehicle
from services.common.vehicle import vertical_loads, wheel_velocities

from . import srckf
from .model import ModelInputs, VehicleModel, relaxation_gain, relaxed_slip_angle

_W = WHEELS
_pos = {"lo": 0.0, "lo_open": True}


@dataclass(frozen=True)
class StateFilterConfig:
    """TOML section ``[state_filter]``. Q, R entries in (m/s)^2, (m/s)^2, (rad/s)^2 per step and
    (m/s^2)^2, (m/s^2)^2, (rad/s)^2."""

    # Fixed-noise SRCKF baseline (Sec. 5.1): Q = diag(1e-4, 1e-4, 1e-6), R = diag(1e-4, 1e-4, 1e-6)
    q_fixed: tuple[float, float, float] = (1e-4, 1e-4, 1e-6)
    r_fixed: tuple[float, float, float] = (1e-4, 1e-4, 1e-6)
    # Eq. 21: Q_i = (cQ_i1 |a_X| + cQ_i2 |a_Y| + cQ_i3 |r| + dQ_i) / (kappa_i mu_max + rho_i)
    # Eq. 22: R_1 = cR1 (dR1 - |a_X|), R_2 = cR21 (dR21 - |a_Y|) + cR22 (dR22 - |r|), R_3 = cR3 (dR3 - |r|)
    # The defaults come from `vdse calibrate --start START --budget 300 --jobs 2` (grouped parameters,
    # START = vdse/data/calibration_start.toml; the run reproduces these constants bit for bit;
    # Nelder-Mead, seed 0) on the calibration set, with the tire relaxation of the model on
    # (lateral_relaxation = 0.45 m). START: the previous defaults with R constants of the order of the
    # sensor noise (c_r1 = c_r21 = c_r22 = 0.0025, d_r1 = d_r21 = 10, d_r22 = 1, c_r3 = 5e-5, d_r3 = 1), since from
    # the previous defaults (R_2 at r_min: a_Y trusted ~80x beyond its noise) the relaxed model diverged on
    # split_accel_brake. J 13.8484 -> 6.5191 there (the previous defaults without relaxation: 7.7743); on
    # the evaluation set J 11.0372 -> 1.7836 (beta RMSE clothoid 0.011, serpentine 0.031, split_accel_brake
    # 0.034 deg; without relaxation 0.037 / 0.128 / 0.092). With these constants R_1 and R_2 sit at r_max
    # (sigma 1 m/s^2, the model carries v_Y and a_Y corrects it slowly); R_3 adapts.
    c_q: tuple[float, ...] = (4.40865568651925e-05, 4.40865568651925e-05, 0.00022043278432596253,
                              4.3707054582765655e-08, 1.0926763645691412e-07, 4.370705458276565e-07,
                              0.0038565471550196326, 0.007713094310039265, 0.07713094310039265)
    d_q: tuple[float, float, float] = (0.00022043278432596253, 2.1853527291382824e-07, 0.03856547155019632)
    kappa: tuple[float, float, float] = (0.5, 0.5, 0.5)
    rho: tuple[float, float, float] = (0.5, 0.5, 0.5)
    c_r1: float = field(default=0.15269430265030284, metadata={"lo": 0.0})
    d_r1: float = field(default=2652.7308130342244, metadata={"lo": 0.0})
    c_r21: float = field(default=22.43577039303612, metadata={"lo": 0.0})
    d_r21: float = field(default=6.519259122881789, metadata={"lo": 0.0})
    c_r22: float = field(default=22.43577039303612, metadata={"lo": 0.0})
    d_r22: float = field(default=0.3176003364636557, metadata={"lo": 0.0})
    c_r3: float = field(default=0.0002519375558550821, metadata={"lo": 0.0})
    d_r3: float = field(default=4.7693581832916125, metadata={"lo": 0.0})
    # Eq. 35 bounds
    q_min: tuple[float, float, float] = (1e-7, 1e-7, 1e-9)
    q_max: tuple[float, float, float] = (1e-2, 1e-2, 1e-3)
    r_min: tuple[float, float, float] = (1e-6, 1e-6, 1e-8)
    r_max: tuple[float, float, float] = (1.0, 1.0, 1e-2)
    adaptive: bool = True                    # False: the ASRCKF uses q_fixed / r_fixed (= SRCKF)
    initial_mu: float = field(default=1.0, metadata={"lo": 0.05, "hi": 1.5})
    initial_std: tuple[float, float, float] = (0.5, 0.2, 0.02)
    wheel_speed_measurement: bool = True
    wheel_speed_std: float = field(default=0.03, metadata=_pos)          # [m/s]
    wheel_slip_std_gain: float = field(default=1.0, metadata={"lo": 0.0})
    wheel_gate_util: float = field(default=0.5, metadata={"lo": 0.0})
    wheel_gate_std: float = field(default=5.0, metadata=_pos)             # [m/s]
    wheel_gate_mu_floor: float = field(default=0.85, metadata={"lo": 0.0, "hi": 1.5})
    mu_floor_margin: float = field(default=1.2, metadata={"lo": 0.0})
    # low speed: the model's v_X rate is unreliable (a brake torque held at standstill reads as a force, the
    # slip quantities are singular): process noise on v_X grows linearly from 0 at low_speed to
    # low_speed_q_vx at standstill, so the wheel speeds hold v_X there. low_speed = 0: off (the paper)
    low_speed: float = field(default=1.5, metadata={"lo": 0.0})               # [m/s]
    low_speed_q_vx: float = field(default=1e-2, metadata={"lo": 0.0})         # [(m/s)^2 per step]
    # Extension (beyond the paper): the tire's lateral relaxation length sigma_alpha [m]. F_y of the model
    # is taken at the relaxed slip angle of Eq. R1 (model.relaxed_slip_angle), not at the kinematic one
    # of Eq. 7: a tire builds up its side force over ~sigma of travel (the plant's 0.45 m is a typical
    # passenger-car value). 0: off (the paper's Eq. 17-18).
    lateral_relaxation: float = field(default=0.45, metadata={"lo": 0.0, "hi": 5.0})
    mu_min: float = field(default=0.05, metadata=_pos)
    mu_max: float = field(default=1.5, metadata=_pos)


def adaptive_noise(cfg: StateFilterConfig, z_q: np.ndarray, z_r: np.ndarray, mu_max: float):
    """Eq. 20-22 with the Eq. 35 bounds. ``z_q`` = |measurement| for Q, ``z_r`` for R; returns (Q, R) diagonals."""
    a = np.abs(np.asarray(z_q, dtype=float))
    cq = np.asarray(cfg.c_q).reshape(3, 3)
    Q = (cq @ a + np.asarray(cfg.d_q)) / (np.asarray(cfg.kappa) * mu_max + np.asarray(cfg.rho))
    ax, ay, r = np.abs(np.asarray(z_r, dtype=float))
    R = np.array([cfg.c_r1 * (cfg.d_r1 - ax),
                  cfg.c_r21 * (cfg.d_r21 - ay) + cfg.c_r22 * (cfg.d_r22 - r),
                  cfg.c_r3 * (cfg.d_r3 - r)])
    return (np.clip(Q, cfg.q_min, cfg.q_max), np.clip(R, cfg.r_min, cfg.r_max))


def low_speed_noise(cfg: StateFilterConfig, Q: np.ndarray, vx: float) -> np.ndarray:
    """Q with the low-speed v_X term (``low_speed``, ``low_speed_q_vx``) added; ``vx`` = the prior estimate."""
    if cfg.low_speed <= 0.0:
        return Q
    Q = np.array(Q, dtype=float)
    Q[0] += cfg.low_speed_q_vx * max(0.0, 1.0 - abs(vx) / cfg.low_speed)
    return Q


@dataclass(frozen=True)
class StateFilterState:
    x: np.ndarray | None          # [v_X, v_Y, r]
    S: np.ndarray | None          # lower-triangular square root of P
    u_prev: ModelInputs | None
    z_prev: np.ndarray | None
    t_prev: float | None
    alpha_lag: np.ndarray | None = None   # relaxed slip angles (lateral_relaxation > 0)


def _wheel(inputs: Mapping[str, float], prefix: str) -> np.ndarray:
    return np.array([float(inputs[f"{prefix}_{w}"]) for w in _W])


class SRCKFStateFilter:
    """Square-root CKF with the fixed Q and R of the paper's baseline."""

    name = "srckf"

    def __init__(self, vehicle: VehicleConfig | None = None, config: StateFilterConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or StateFilterConfig()
        self.model = VehicleModel(self.vehicle)
        self.xi = srckf.unit_cubature_points(3)
        h = 1e-6
        self.slip_stiffness = float(self.model.tire.mu_x0(h)) / h          # C_0 [1/unit slip]

    # --- noise model (overridden by the adaptive variant) ---
    def noise(self, z_q, z_r, mu_max):
        return np.asarray(self.config.q_fixed, dtype=float), np.asarray(self.config.r_fixed, dtype=float)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> StateFilterState:
        if from_outputs is not None and all(k in from_outputs for k in ("vx", "vy", "yaw_rate")):
            x = np.array([float(from_outputs[k]) for k in ("vx", "vy", "yaw_rate")])
            cov = from_outputs.get("cov")
            if cov is not None and len(cov) == 9:
                P = np.asarray(cov, dtype=float).reshape(3, 3)
                P = 0.5 * (P + P.T) + 1e-12 * np.eye(3)
                S = np.linalg.cholesky(P)
            else:
                S = np.diag(self.config.initial_std)
            return StateFilterState(x=x, S=S, u_prev=None, z_prev=None, t_prev=float(from_outputs.get("t", np.nan)))
        return StateFilterState(x=None, S=None, u_prev=None, z_prev=None, t_prev=None)

    def inputs_of(self, inputs: Mapping[str, float], dt: float,
                  vx_prior: float | None = None) -> tuple[ModelInputs, np.ndarray]:
        c = self.config
        ax, ay = float(inputs["ax"]), float(inputs["ay"])
        if all(f"mu_{w}" in inputs for w in _W):
            mu = np.clip(_wheel(inputs, "mu"), c.mu_min, c.mu_max)
        else:
            mu = np.full(4, c.initial_mu)
        mu = np.maximum(mu, c.mu_floor_margin * np.hypot(ax, ay) / GRAVITY)
        omega, fx = _wheel(inputs, "omega"), _wheel(inputs, "fx")
        fz = vertical_loads(ax, ay, self.vehicle.vehicle)
        z = [ax, ay, float(inputs["yaw_rate"])]
        wheels, r4 = (), None
        if c.wheel_speed_measurement:
            lam = np.clip(fx / (self.slip_stiffness * np.maximum(fz, 1.0)), -0.05, 0.05)
            v = self._to_cg(omega * self.vehicle.vehicle.wheel_radius / (1.0 + lam), float(inputs["steer"]), z[2])
            order = np.argsort(v, kind="stable")
            wheels = (int(order[1]), int(order[2]))
            v4 = 0.5 * (v[order[1]] + v[order[2]])
            sd = c.wheel_speed_std + c.wheel_slip_std_gain * abs(v4) * float(np.max(np.abs(lam))) + (v[order[2]] - v[order[1]])
            util = np.abs(fx) / (np.maximum(fz, 1.0) * np.maximum(mu, c.wheel_gate_mu_floor))
            slow = c.low_speed > 0.0 and vx_prior is not None and abs(vx_prior) < c.low_speed
            if max(util[order[1]], util[order[2]]) > c.wheel_gate_util and not slow:
                sd = max(sd, c.wheel_gate_std)
            z.append(v4)
            r4 = sd * sd
        u = ModelInputs(dt=dt, steer=float(inputs["steer"]), omega=omega, fx=fx, fz=fz, mu=mu, speed_wheels=wheels,
                        to_cg=self._to_cg, yaw_rate_meas=z[2])
        return u, np.array(z), r4

    def _to_cg(self, v_xw, steer, r):
        """Map wheel-frame longitudinal speeds to the CG's v_X by Eq. 6 with the measured yaw rate
        (v_Y sin(delta) neglected): the affine map applied to both z_4 and h_4."""
        p = self.vehicle.vehicle
        side = np.array([1.0, -1.0, 1.0, -1.0]) * 0.5 * p.track * r
        c, s = np.cos(steer), np.sin(steer)
        front = (v_xw[..., :2] - r * p.lf * s) / c + side[:2]
        rear = v_xw[..., 2:] + side[2:]
        return np.concatenate([front, rear], axis=-1)

    def step(self, state: StateFilterState, inputs: Mapping[str, float]) -> tuple[StateFilterState, dict]:
        t = float(inputs["t"])
        u, z, r4 = self.inputs_of(inputs, 0.0, None if state.x is None else float(state.x[0]))
        mu_max = float(np.mean(u.mu))
        if state.x is None:
            # first sample: v_X from the mean wheel speed, v_Y = 0, r measured; update only
            x = np.array([float(np.mean(u.omega)) * self.vehicle.vehicle.wheel_radius, 0.0, z[2]])
            S = np.diag(self.config.initial_std)
        elif state.u_prev is None:          # re-initialised from outputs on the bus: no u(k-1)
            x, S = state.x, state.S
        else:
            u_prev = replace(state.u_prev, dt=t - state.t_prev)
            Q, _ = self.noise(state.z_prev[:3], z[:3], float(np.mean(state.u_prev.mu)))
            Q = low_speed_noise(self.config, Q, float(state.x[0]))
            x, S = srckf.predict(state.x, state.S, self.model.f, np.diag(np.sqrt(Q)), u_prev, self.xi)
        _, R = self.noise(state.z_prev[:3] if state.z_prev is not None else z[:3], z[:3], mu_max)
        if r4 is not None:
            R = np.append(R, r4)
        sigma = self.config.lateral_relaxation
        if state.alpha_lag is not None:          # set only with sigma > 0, after a first update
            v_xw, _ = wheel_velocities(x[0], x[1], x[2], u.steer, self.vehicle.vehicle)
            u = replace(u, alpha_lag=state.alpha_lag, relax_gain=relaxation_gain(t - state.t_prev, v_xw, sigma))
        x, S, _, _, _ = srckf.update(x, S, z, self.model.h, np.diag(np.sqrt(R)), u, self.xi)
        alpha_lag = None
        if sigma > 0.0:
            _, alpha = self.model.wheel_kinematics(x, u)
            alpha_lag = relaxed_slip_angle(alpha, u)
            u = replace(u, alpha_lag=alpha_lag, relax_gain=0.0)
        # u(k) with alpha_r(k) and gain 0: the next predict (and the outputs) take F_y at alpha_r(k)
        new = StateFilterState(x=x, S=S, u_prev=u, z_prev=z, t_prev=t, alpha_lag=alpha_lag)
        return new, self.outputs(t, x, S, u)

    def outputs(self, t, x, S, u: ModelInputs) -> dict:
        lam, alpha = self.model.wheel_kinematics(x, u)
        _, fy = self.model.tire_forces(x, u)
        out = {"t": t, "vx": float(x[0]), "vy": float(x[1]), "yaw_rate": float(x[2]),
               "beta": float(np.arctan2(x[1], max(abs(x[0]), 1e-3)))}
        for i, w in enumerate(_W):
            out[f"fx_{w}"] = float(u.fx[i])
            out[f"fy_{w}"] = float(fy[i])
            out[f"fz_{w}"] = float(u.fz[i])
            out[f"slip_{w}"] = float(lam[i])
            out[f"alpha_{w}"] = float(alpha[i])
        out["cov"] = [float(v) for v in (S @ S.T).ravel()]
        return out


class ASRCKFStateFilter(SRCKFStateFilter):
    """SRCKF whose Q and R adapt to |a_X|, |a_Y|, |r| and mu_max (Eq. 20-22), bounded (Eq. 35)."""

    name = "asrckf"

    def noise(self, z_q, z_r, mu_max):
        if not self.config.adaptive:
            return super().noise(z_q, z_r, mu_max)
        return adaptive_noise(self.config, z_q, z_r, mu_max)


STATE_FILTERS = {"asrckf": ASRCKFStateFilter, "srckf": SRCKFStateFilter}


#: Implementations of the same numerics: "numpy" (this module, the reference) and "numba" (fast.py).
BACKENDS = ("numpy", "numba")


def _check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r} (choose from {', '.join(BACKENDS)})")


def make_state_filter(kind: str = "asrckf", vehicle: VehicleConfig | None = None,
                      config: StateFilterConfig | None = None, backend: str = "numpy") -> SRCKFStateFilter:
    _check_backend(backend)
    try:
        cls = STATE_FILTERS[kind]
        if backend == "numba":
            from .fast import NUMBA_STATE_FILTERS
            cls = NUMBA_STATE_FILTERS[kind]
    except KeyError:
        raise ValueError(f"unknown state filter {kind!r} (choose from {', '.join(STATE_FILTERS)})") from None
    return cls(vehicle, config)
