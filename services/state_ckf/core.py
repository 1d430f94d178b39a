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

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.jit import njit
from services.common.layout import WireLayout, as_kernel_arg, config_dtype, new_record, pack_config, topic_layout
from services.common.params import GRAVITY, VehicleConfig, load_vehicle
from services.common.srckf import cubature_points_into, measurement_update, time_update
from services.common.tire import TIRE, lateral_shape, mu_x0, tire_record
from services.common.vehicle import VEHICLE, cg_speed, vehicle_record, vertical_load, wheel_velocity

from .model import (MODEL_INPUTS, body_accelerations, measurement_model, process_model, relaxation_gain,
                    relaxed_slip_angle)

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



#: The filter's parameters: the vehicle, its tire, the config and two derived values.
PARAMS = config_dtype(StateFilterConfig, extra=(("vehicle", VEHICLE), ("tire", TIRE), "slip_stiffness",
                                                "adaptive_noise"))

#: The filter's state: x = [v_X, v_Y, r], its square root S, and what the next step needs of this one.
STATE = np.dtype([
    ("started", "f8"),            # 1 once x holds an estimate
    ("has_inputs", "f8"),         # 1 once u(k-1) and z(k-1) below are known (0 after a restart from outputs)
    ("t_prev", "f8"),             # time of x [s]
    ("x", "f8", (3,)),
    ("S", "f8", (3, 3)),          # lower-triangular square root of P
    ("u_prev", MODEL_INPUTS),     # u(k-1)
    ("u", MODEL_INPUTS),          # u(k), while a step builds it (kernels allocate no record of their own)
    ("z_prev", "f8", (3,)),       # z(k-1): a_X, a_Y, r (the adaptive Q(k-1) of Eq. 21)
    ("has_lag", "f8"),            # 1 once the relaxed slip angles are known
    ("alpha_lag", "f8", (4,)),    # relaxed slip angle per wheel [rad] (Eq. R1)
])

#: Inputs: the sensors, the RLS forces and (optional) the latest mu of each wheel.
INPUTS = WireLayout.of_fields(("t", "ax", "ay", "yaw_rate", "steer", *(f"omega_{w}" for w in "fl fr rl rr".split()),
                               *(f"fx_{w}" for w in "fl fr rl rr".split()),
                               *(f"mu_{w}" for w in "fl fr rl rr".split())), optional={"mu": 1.0})
#: Outputs: the ``state`` topic.
OUTPUTS = topic_layout("state")


# ---------------------------------------------------------------------------------------------- noise
@njit
def process_noise(par, z_prev, mu_max, vx_prior, Q):
    """Q(k-1), diagonal: Eq. 21 (adaptive) or the fixed ``q_fixed``, bounded by Eq. 35, plus the low-speed
    term on v_X (``low_speed``, ``low_speed_q_vx``; ``vx_prior`` = the prior estimate)."""
    if par.adaptive_noise == 0.0:
        for i in range(3):
            Q[i] = par.q_fixed[i]
    else:
        a0, a1, a2 = abs(z_prev[0]), abs(z_prev[1]), abs(z_prev[2])
        for i in range(3):
            v = par.c_q[3 * i] * a0 + par.c_q[3 * i + 1] * a1 + par.c_q[3 * i + 2] * a2
            v = (v + par.d_q[i]) / (par.kappa[i] * mu_max + par.rho[i])
            Q[i] = min(max(v, par.q_min[i]), par.q_max[i])
    if par.low_speed > 0.0:
        Q[0] += par.low_speed_q_vx * max(0.0, 1.0 - abs(vx_prior) / par.low_speed)


@njit
def measurement_noise(par, z, R):
    """R(k) of a_X, a_Y, r, diagonal: Eq. 22 (adaptive) or the fixed ``r_fixed``, bounded by Eq. 35."""
    if par.adaptive_noise == 0.0:
        for i in range(3):
            R[i] = par.r_fixed[i]
        return
    ax, ay, r = abs(z[0]), abs(z[1]), abs(z[2])
    R[0] = par.c_r1 * (par.d_r1 - ax)
    R[1] = par.c_r21 * (par.d_r21 - ay) + par.c_r22 * (par.d_r22 - r)
    R[2] = par.c_r3 * (par.d_r3 - r)
    for i in range(3):
        R[i] = min(max(R[i], par.r_min[i]), par.r_max[i])


# ---------------------------------------------------------------------------------------------- inputs
@njit
def model_inputs(par, inp, u):
    """u(k) from the sample's inputs: loads (Eq. 8), the lateral curves at those loads, the mu used for F_y
    (the latest estimate clipped to [mu_min, mu_max], or ``initial_mu`` before the first; at least
    ``mu_floor_margin`` x sqrt(a_X^2 + a_Y^2)/g: the road carries at least the measured acceleration)."""
    veh = par.vehicle
    u.steer = inp.steer
    u.cos_d = math.cos(inp.steer)
    u.sin_d = math.sin(inp.steer)
    u.yaw_rate_meas = inp.yaw_rate
    floor = par.mu_floor_margin * math.hypot(inp.ax, inp.ay) / GRAVITY
    for i in range(4):
        u.omega[i] = inp.omega[i]
        u.fx[i] = inp.fx[i]
        u.fz[i] = vertical_load(veh, i, inp.ax, inp.ay)
        m = min(max(inp.mu[i], par.mu_min), par.mu_max) if inp.has_mu != 0.0 else par.initial_mu
        u.mu[i] = max(m, floor)
        B, C, D, E = lateral_shape(par.tire.b, u.fz[i])
        u.lateral[i, 0] = B
        u.lateral[i, 1] = C
        u.lateral[i, 2] = D
        u.lateral[i, 3] = E
    u.speed_wheels[0] = -1.0
    u.speed_wheels[1] = -1.0
    u.relax = 0.0


@njit
def wheel_speed_measurement(par, st, u):
    """z_4 and its variance (our extension, module docstring): the mean of the two middle values of
    omega_i R / (1 + lambda_i) mapped to the CG, lambda_i = F_X,i / (C_0 F_z,i) clipped to +-5 %; its standard
    deviation ``wheel_speed_std`` + ``wheel_slip_std_gain`` |v| max|lambda_i| + the two wheels' spread, or at
    least ``wheel_gate_std`` when either uses more than ``wheel_gate_util`` of max(mu, ``wheel_gate_mu_floor``)
    (not below ``low_speed`` of the prior v_X). Sets ``u.speed_wheels``; returns (z_4, variance)."""
    veh = par.vehicle
    v = np.empty(4)
    lam_max = 0.0
    for i in range(4):
        lam = min(max(u.fx[i] / (par.slip_stiffness * max(u.fz[i], 1.0)), -0.05), 0.05)
        lam_max = max(lam_max, abs(lam)) if i > 0 else abs(lam)
        v[i] = cg_speed(veh, i, u.omega[i] * veh.wheel_radius / (1.0 + lam), u.cos_d, u.sin_d, u.yaw_rate_meas)
    w1 = -1
    w2 = -1
    for i in range(4):          # the wheels of rank 1 and 2 (a stable sort: ties by wheel index)
        rank = 0
        for j in range(4):
            if v[j] < v[i] or (v[j] == v[i] and j < i):
                rank += 1
        if rank == 1:
            w1 = i
        elif rank == 2:
            w2 = i
    v4 = 0.5 * (v[w1] + v[w2])
    sd = par.wheel_speed_std + par.wheel_slip_std_gain * abs(v4) * lam_max + (v[w2] - v[w1])
    u1 = abs(u.fx[w1]) / (max(u.fz[w1], 1.0) * max(u.mu[w1], par.wheel_gate_mu_floor))
    u2 = abs(u.fx[w2]) / (max(u.fz[w2], 1.0) * max(u.mu[w2], par.wheel_gate_mu_floor))
    slow = par.low_speed > 0.0 and st.started != 0.0 and abs(st.x[0]) < par.low_speed
    if max(u1, u2) > par.wheel_gate_util and not slow:
        sd = max(sd, par.wheel_gate_std)
    u.speed_wheels[0] = w1
    u.speed_wheels[1] = w2
    return v4, sd * sd


# ---------------------------------------------------------------------------------------------- steps
@njit
def predict(par, st, t, x, S):
    """Table 2, steps 2-7: the prior (x, S) at t from the state at t_prev with u(k-1) and Q(k-1)."""
    u = st.u_prev
    u.dt = t - st.t_prev
    u.relax = st.has_lag            # F_y at the relaxed slip angles of k-1 (gain 0 over the predict)
    for i in range(4):
        u.alpha_lag[i] = st.alpha_lag[i]
        u.relax_gain[i] = 0.0
    Q = np.empty(3)
    process_noise(par, st.z_prev, (u.mu[0] + u.mu[1] + u.mu[2] + u.mu[3]) / 4.0, st.x[0], Q)
    X = np.empty((6, 3))
    cubature_points_into(st.x, st.S, X)
    Xp = np.empty((6, 3))
    process_model(par, u, X, Xp)
    time_update(Xp, np.sqrt(Q), x, S)


@njit
def update(par, st, t, u, z, R, x, S, x_new, S_new, innovation, S_z):
    """Table 2, steps 8-18: the posterior from the prior (x, S) with z(k), u(k), R(k); F_y at the relaxed
    slip angles with the gain of the prior mean's wheel speeds (Eq. R1)."""
    if st.has_lag != 0.0:
        dt = max(t - st.t_prev, 0.0)
        for i in range(4):
            v_xw, _ = wheel_velocity(par.vehicle, i, x[0], x[1], x[2], u.cos_d, u.sin_d)
            u.alpha_lag[i] = st.alpha_lag[i]
            u.relax_gain[i] = relaxation_gain(dt, v_xw, par.lateral_relaxation)
        u.relax = 1.0
    X = np.empty((6, 3))
    cubature_points_into(x, S, X)
    Z = np.empty((6, z.shape[0]))
    measurement_model(par, u, X, Z)
    measurement_update(x, X, Z, z, np.sqrt(R), x_new, S_new, innovation, S_z)


@njit
def write_outputs(par, st, t, u, out):
    """The state message at the posterior st.x: body states, sideslip, per-wheel forces, slip ratio and
    kinematic slip angle, the covariance; the relaxed slip angles of Eq. R1 at the posterior into st."""
    x = st.x
    w = np.empty((4, 4))
    body_accelerations(par, u, x[0], x[1], x[2], w[0], w[1], w[2], w[3])
    for i in range(4):
        alpha = math.atan(w[2, i])
        if par.lateral_relaxation > 0.0:
            st.alpha_lag[i] = relaxed_slip_angle(u.alpha_lag[i], u.relax_gain[i], alpha) if u.relax != 0.0 else alpha
        else:
            st.alpha_lag[i] = 0.0
        out.fx[i] = u.fx[i]
        out.fy[i] = w[3, i]
        out.fz[i] = u.fz[i]
        out.slip[i] = w[1, i]
        out.alpha[i] = alpha
    st.has_lag = 1.0 if par.lateral_relaxation > 0.0 else 0.0
    out.t = t
    out.vx = x[0]
    out.vy = x[1]
    out.yaw_rate = x[2]
    out.beta = math.atan2(x[1], max(abs(x[0]), 1e-3))
    S = st.S
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for m in range(3):
                acc += S[i, m] * S[j, m]
            out.cov[3 * i + j] = acc


@njit
def filter_step(par, st, inp, out):
    """One SRCKF/ASRCKF step, in place on the state record ``st``: inputs, predict, update, outputs.

    Timing (Table 2): the predict goes from k-1 to k with u(k-1) and Q(k-1) (from |z(k-1)|); the update
    uses z(k), u(k) and R(k) (from |z(k)|). The first sample (no estimate yet) starts from v_X = the mean
    wheel speed, v_Y = 0, r = measured, S = diag(``initial_std``), and is only updated; so is a state
    restarted from outputs (no u(k-1)).
    """
    t = inp.t
    u = st.u
    model_inputs(par, inp, u)
    m = 4 if par.wheel_speed_measurement != 0.0 else 3
    z = np.empty(m)
    z[0] = inp.ax
    z[1] = inp.ay
    z[2] = inp.yaw_rate
    R = np.empty(m)
    if m == 4:
        z[3], R[3] = wheel_speed_measurement(par, st, u)
    measurement_noise(par, z, R)
    x = np.empty(3)
    S = np.zeros((3, 3))
    if st.started == 0.0:
        x[0] = (u.omega[0] + u.omega[1] + u.omega[2] + u.omega[3]) / 4.0 * par.vehicle.wheel_radius
        x[1] = 0.0
        x[2] = inp.yaw_rate
        for i in range(3):
            S[i, i] = par.initial_std[i]
    elif st.has_inputs == 0.0:
        x[:] = st.x
        S[:, :] = st.S
    else:
        predict(par, st, t, x, S)
    innovation = np.empty(m)
    S_z = np.empty((m, m))
    update(par, st, t, u, z, R, x, S, st.x, st.S, innovation, S_z)
    write_outputs(par, st, t, u, out)
    st.started = 1.0
    st.has_inputs = 1.0
    st.t_prev = t
    for i in range(3):
        st.z_prev[i] = z[i]
    st.u_prev = u


# ---------------------------------------------------------------------------------------------- stage core
def slip_stiffness(tire_rec) -> float:
    """C_0 = d mu'_0 / d lambda at 0 [1/unit slip], by a forward difference over 1e-6."""
    h = 1e-6
    return float(mu_x0(tire_rec[0], h)) / h


class SRCKFStateFilter:
    """The state-filter role with the fixed Q and R of the paper's baseline (``q_fixed``, ``r_fixed``).

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car (default: the paper car).
    config : StateFilterConfig, optional
        The ``[state_filter]`` settings (default: the shipped ones).
    """

    name = "srckf"
    adaptive = False

    def __init__(self, vehicle: VehicleConfig | None = None, config: StateFilterConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or StateFilterConfig()
        tire = tire_record(self.vehicle.tire)
        self.slip_stiffness = slip_stiffness(tire)
        self.params = pack_config(PARAMS, self.config, vehicle=vehicle_record(self.vehicle.vehicle)[0],
                                  tire=tire[0], slip_stiffness=self.slip_stiffness,
                                  adaptive_noise=1.0 if (self.adaptive and self.config.adaptive) else 0.0)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> np.ndarray:
        """The state before the first sample, or restarted from the filter's own last outputs.

        Parameters
        ----------
        from_outputs : mapping, optional
            A ``state`` message (vx, vy, yaw_rate, t and optionally cov): the filter resumes from it.

        Returns
        -------
        numpy.ndarray
            A :data:`STATE` record (shape (1,)).
        """
        st = new_record(STATE)
        if from_outputs is not None and all(k in from_outputs for k in ("vx", "vy", "yaw_rate")):
            s = st[0]
            s["started"] = 1.0
            s["x"] = [float(from_outputs[k]) for k in ("vx", "vy", "yaw_rate")]
            cov = from_outputs.get("cov")
            if cov is not None and len(cov) == 9:
                P = np.asarray(cov, dtype=float).reshape(3, 3)
                s["S"] = np.linalg.cholesky(0.5 * (P + P.T) + 1e-12 * np.eye(3))
            else:
                s["S"] = np.diag(self.config.initial_std)
            s["t_prev"] = float(from_outputs.get("t", np.nan))
        return st

    def step(self, state: np.ndarray, inputs: Mapping[str, float]) -> tuple[np.ndarray, dict]:
        """One sample: predict from the previous one, update with this one's measurements.

        Parameters
        ----------
        state : numpy.ndarray
            From :meth:`initial_state` or the previous step (not modified).
        inputs : mapping
            ``t``, ``ax``, ``ay``, ``yaw_rate``, ``steer``, ``omega_*``, ``fx_*`` and optionally ``mu_*``.

        Returns
        -------
        (numpy.ndarray, dict)
            The new state and the ``state`` message fields.
        """
        st = state.copy()
        out = OUTPUTS.new()
        filter_step(self.params[0], as_kernel_arg(st)[0], INPUTS.pack(inputs)[0], out[0])
        return st, OUTPUTS.unpack(out)


class ASRCKFStateFilter(SRCKFStateFilter):
    """SRCKF whose Q and R adapt to |a_X|, |a_Y|, |r| and mu_max (Eq. 20-22), bounded (Eq. 35)."""

    name = "asrckf"
    adaptive = True


STATE_FILTERS = {"asrckf": ASRCKFStateFilter, "srckf": SRCKFStateFilter}


def make_state_filter(kind: str = "asrckf", vehicle: VehicleConfig | None = None,
                      config: StateFilterConfig | None = None) -> SRCKFStateFilter:
    """The state filter ``kind`` ("asrckf" or "srckf").

    Parameters
    ----------
    kind : str
    vehicle : VehicleConfig, optional
    config : StateFilterConfig, optional

    Returns
    -------
    SRCKFStateFilter
    """
    try:
        cls = STATE_FILTERS[kind]
    except KeyError:
        raise ValueError(f"unknown state filter {kind!r} (choose from {', '.join(STATE_FILTERS)})") from None
    return cls(vehicle, config)
