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
``wheel_speed_measurement = false`` and ``low_speed = 0`` give the paper's filter exactly.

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

from vdse.params import GRAVITY, WHEELS, VehicleConfig, load_vehicle
from vdse.vehicle import vertical_loads

from . import srckf
from .model import ModelInputs, VehicleModel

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
    # The defaults come from `vdse calibrate --budget 300 --jobs 2` (grouped parameters, Nelder-Mead, seed 0)
    # on the calibration set, started from the previous defaults (themselves from a budget-80 run), after
    # mu_sp's force-transient rule: J 10.3994 -> 7.7743 there; on the evaluation set J 4.5843 -> 3.4812
    # (v_X RMSE clothoid 0.025 -> 0.015, serpentine 0.0095 -> 0.0041, split_accel_brake 0.068 -> 0.030 m/s).
    # With these constants R_1 and R_3 sit at r_max and R_2 at r_min for every driving state (Eq. 35
    # clipping): the fit trusts a_Y very strongly, a_X (= sum F_X / m, lagging) and r little; Q adapts,
    # and Q_r reaches q_max in 6 % (clothoid, split) to 72 % (serpentine) of the samples (at mu 0.85).
    c_q: tuple[float, ...] = (3.894543562662243e-05, 3.894543562662243e-05, 0.00019472717813311216,
                              0.0004186683582007259, 0.0010466708955018146, 0.004186683582007258,
                              5.881251064513451e-05, 0.00011762502129026903, 0.0011762502129026903)
    d_q: tuple[float, float, float] = (0.00019472717813311216, 0.002093341791003629, 0.0005881251064513451)
    kappa: tuple[float, float, float] = (0.5, 0.5, 0.5)
    rho: tuple[float, float, float] = (0.5, 0.5, 0.5)
    c_r1: float = field(default=0.006793326357985832, metadata={"lo": 0.0})
    d_r1: float = field(default=1308.1555999878835, metadata={"lo": 0.0})
    c_r21: float = field(default=5.424258480847297e-08, metadata={"lo": 0.0})
    d_r21: float = field(default=0.00604541964312109, metadata={"lo": 0.0})
    c_r22: float = field(default=5.424258480847297e-07, metadata={"lo": 0.0})
    d_r22: float = field(default=0.08056865249949086, metadata={"lo": 0.0})
    c_r3: float = field(default=0.017213415079871546, metadata={"lo": 0.0})
    d_r3: float = field(default=33.352177064677804, metadata={"lo": 0.0})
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
        x, S, _, _, _ = srckf.update(x, S, z, self.model.h, np.diag(np.sqrt(R)), u, self.xi)
        new = StateFilterState(x=x, S=S, u_prev=u, z_prev=z, t_prev=t)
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
