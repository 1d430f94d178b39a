"""The state filter's process and measurement models (Eq. 16-18) on X = [v_X, v_Y, r, alpha_r,fl..rr, b_r],
Z = [a_X, a_Y, r + b_r] (and the rows z_4, z_5, z_6 of our extensions), as compiled kernels at one state.

The longitudinal tire forces come from the RLS stage (inputs); the lateral forces are computed at each
cubature point from the lateral Magic Formula with the combined slip of Eq. 9, the slip ratios of Eq. 5 at
that point, the vertical loads of Eq. 8 and the latest mu_max of each wheel (Eq. 17-18: "Fy from the lateral
MF with the latest mu_max"), at the slip angle the contact patch carries: with the tire's lateral relaxation
on (``relaxation_length`` sigma > 0), the relaxed slip angle alpha_r,i, a state of its own (Eq. R1, ours:
d alpha_r / dt = |v_xw| / sigma (alpha - alpha_r), discretised exactly over a step as
alpha_r(k+1) = alpha_r(k) + g (alpha(k+1) - alpha_r(k)), g = 1 - exp(-|v_xw| T / sigma)); without it, the
kinematic slip angle of Eq. 7 (the paper), and the alpha_r states then only follow it. The gyro reads
r + b_r: b_r, its offset, is a state of its own (a random walk, core.py "Gyro offset"; ours).

Everything a model evaluation needs besides the state is the record :data:`MODEL_INPUTS` (u(k)).
"""
from __future__ import annotations

import math

import numpy as np

from services.common.jit import njit
from services.common.tire import lateral_force
from services.common.vehicle import (aerodynamic_drag, cg_speed, force_in_body, slip_angle_tangent, slip_ratio,
                                     wheel_velocity, yaw_moment)

#: The state: v_X, v_Y [m/s], r [rad/s], the relaxed slip angle of each wheel fl, fr, rl, rr [rad], then the
#: gyro's offset b_r [rad/s].
N_STATES = 8
#: Index of the first relaxed slip angle in the state.
ALPHA = 3
#: Index of the gyro offset in the state.
GYRO_OFFSET = 7

#: u(k): the inputs of one sample as the models read them.
MODEL_INPUTS = np.dtype([
    ("dt", "f8"),                 # time step of the process model [s]
    ("steer", "f8"), ("cos_d", "f8"), ("sin_d", "f8"),   # front road-wheel angle [rad], its cos and sin
    ("omega", "f8", (4,)),        # measured wheel speeds [rad/s]
    ("fx", "f8", (4,)),           # RLS longitudinal forces [N]
    ("fz", "f8", (4,)),           # vertical loads, Eq. 8 [N]
    ("mu", "f8", (4,)),           # peak friction per wheel used for F_y (clipped, floored) [-]
    ("lateral", "f8", (4, 4)),    # lateral Magic Formula (B, C, D, E) of each wheel at its F_z
    ("yaw_rate_meas", "f8"),      # measured yaw rate [rad/s] (the wheel-speed row's affine map)
    ("small_slip", "f8", (4,)),   # lambda_i, the slip F_X,i explains on the road as known (core.explained_slip) [-]
    ("slip_sd", "f8", (4,)),      # its standard deviation from the friction interval [-]
    ("slip_range_sd", "f8", (4,)),  # > 0: the force may be beyond the road's peak; the sd of the slip up to the limit [-]
    ("wheel_speed", "f8", (4,)),  # omega_i R / (1 + lambda_i) mapped to the CG (core.wheel_cg_speed) [m/s]
    ("speed_row", "f8"),          # 1: the wheel-speed row z_4 is measured (weights below)
    ("speed_weights", "f8", (4,)),  # each wheel's weight in z_4 (they sum to 1)
    ("ref_row", "f8"),            # 1: no wheel in z_4, v_X measured by the kinematic reference instead (core.py)
    ("ref_speed", "f8"),          # the kinematic reference's speed at this step's prior [m/s]
    ("ref_var", "f8"),            # ... and its variance [(m/s)^2]
    ("wheel_drift", "f8", (4,)),  # 1: wheel i runs away from the kinematic reference (core.drifting)
    ("rest_row", "f8"),           # 1: the low-speed row z_5 (v_Y = 0) is measured
    ("rest_yaw_row", "f8"),       # 1: the low-speed row z_6 (r = the kinematic yaw rate) is measured
    ("relax", "f8"),              # 1: F_y at the state's relaxed slip angles (Eq. R1), 0: at the kinematic ones
])


@njit
def relaxation_gain(dt, v_xw, relaxation_length):
    """Eq. R1's gain: the share of the kinematic slip angle a tire of relaxation length sigma takes over
    dt at wheel speed v_xw, g = 1 - exp(-|v_xw| dt / sigma) (first-order lag in travelled distance); in
    [0, 1) (a step that is not positive takes nothing)."""
    return 1.0 - math.exp(-abs(v_xw) * max(dt, 0.0) / relaxation_length)


@njit
def relaxed_slip_angle(alpha_lag, gain, alpha):
    """Eq. R1 (our extension, beyond the paper): the slip angle the contact patch carries after a step,
    alpha_r(k+1) = alpha_r(k) + g (alpha(k+1) - alpha_r(k))."""
    return alpha_lag + gain * (alpha - alpha_lag)


@njit
def wheel_lateral_force(par, u, i, slip, tan_alpha, alpha_r):
    """F_y of wheel i [N] (Eq. 9 with Eq. 4) at the relaxed slip angle ``alpha_r`` when ``u.relax``, else at
    the kinematic one (tan ``tan_alpha``)."""
    if u.relax != 0.0:
        tan_alpha = math.tan(alpha_r)
    lat = u.lateral[i]
    return lateral_force(par.tire.theta, lat[0], lat[1], lat[2], lat[3], slip, tan_alpha, u.mu[i])


@njit
def body_accelerations(par, u, xp, v_xw, slip, tan_alpha, fy):
    """Eq. 1 as Eq. 17-18 use it: (a_X, a_Y, r') at the state ``xp`` (N_STATES,) from the RLS F_x and the
    modelled F_y, with the aerodynamic drag on a_X (our addition); per wheel, v_xw (Eq. 6), the slip ratio
    (Eq. 5), tan of the kinematic slip angle (Eq. 7) and F_y are written into the (4,) arrays given."""
    veh = par.vehicle
    vx, vy, r = xp[0], xp[1], xp[2]
    FX = 0.0
    FY = 0.0
    MZ = 0.0
    for i in range(4):
        vxw_i, vyw_i = wheel_velocity(veh, i, vx, vy, r, u.cos_d, u.sin_d)
        s = slip_ratio(u.omega[i], vxw_i, veh.wheel_radius)
        q = slip_angle_tangent(vxw_i, vyw_i)
        f = wheel_lateral_force(par, u, i, s, q, xp[ALPHA + i])
        fbx, fby = force_in_body(i, u.fx[i], f, u.cos_d, u.sin_d)
        FX += fbx
        FY += fby
        MZ += yaw_moment(veh, i, fbx, fby)
        v_xw[i] = vxw_i
        slip[i] = s
        tan_alpha[i] = q
        fy[i] = f
    return (FX - aerodynamic_drag(veh, vx)) / veh.mass, FY / veh.mass, MZ / veh.yaw_inertia


@njit
def kinematic_slip_angles(par, u, vx, vy, r, alpha, v_xw):
    """Eq. 7: each wheel's kinematic slip angle [rad] and its speed along its heading v_xw (Eq. 6), into the
    (4,) arrays given."""
    for i in range(4):
        vxw_i, vyw_i = wheel_velocity(par.vehicle, i, vx, vy, r, u.cos_d, u.sin_d)
        alpha[i] = math.atan(slip_angle_tangent(vxw_i, vyw_i))
        v_xw[i] = vxw_i


@njit
def kinematic_yaw_rate(veh, vx, steer):
    """The yaw rate of rolling without slip at low speed (Ackermann): r = v_X tan(delta) / (l_f + l_r) [rad/s];
    0 at rest (z_6, core.py "Gyro offset")."""
    return vx * math.tan(steer) / (veh.lf + veh.lr)


@njit
def process_model(par, u, X, Xp):
    """Eq. 17 (explicit Euler over T = u.dt) at every point: [v_X, v_Y, r](k+1) = [v_X, v_Y, r](k) +
    T [r v_Y + a_X, -r v_X + a_Y, M_z/I_z], F_y at the point's relaxed slip angles; then Eq. R1 from the new
    body states: alpha_r(k+1) = alpha_r(k) + g (alpha(k+1) - alpha_r(k)) (g = 1 without relaxation). Points
    as rows of X and Xp (p, N_STATES)."""
    w = np.empty((4, 4))
    a = np.empty(4)
    v = np.empty(4)
    T = u.dt
    sigma = par.tire.relaxation_length
    for p in range(X.shape[0]):
        vx, vy, r = X[p, 0], X[p, 1], X[p, 2]
        ax, ay, rdot = body_accelerations(par, u, X[p], w[0], w[1], w[2], w[3])
        Xp[p, 0] = vx + T * (r * vy + ax)
        Xp[p, 1] = vy + T * (-r * vx + ay)
        Xp[p, 2] = r + T * rdot
        kinematic_slip_angles(par, u, Xp[p, 0], Xp[p, 1], Xp[p, 2], a, v)
        for i in range(4):
            g = relaxation_gain(T, v[i], sigma) if sigma > 0.0 else 1.0
            Xp[p, ALPHA + i] = relaxed_slip_angle(X[p, ALPHA + i], g, a[i])
        Xp[p, GYRO_OFFSET] = X[p, GYRO_OFFSET]


@njit
def measurement_model(par, u, X, Z):
    """Eq. 18 at every point: Z = [a_X, a_Y, r + b_r] (the gyro reads the yaw rate plus its offset); with
    ``u.speed_row`` a further column, the weighted mean of the wheels' v_xw (Eq. 6) mapped to the CG (z_4, our
    extension, see core.py), or with ``u.ref_row`` instead v_X (the kinematic reference's row); with ``u.rest_row`` a further column, v_Y (z_5, held to 0 at low speed); with
    ``u.rest_yaw_row`` a last one, r minus the kinematic yaw rate (z_6, held to 0 at low speed). Points as rows
    (p, m)."""
    w = np.empty((4, 4))
    veh = par.vehicle
    for p in range(X.shape[0]):
        ax, ay, _ = body_accelerations(par, u, X[p], w[0], w[1], w[2], w[3])
        Z[p, 0] = ax
        Z[p, 1] = ay
        Z[p, 2] = X[p, 2] + X[p, GYRO_OFFSET]
        j = 3
        if u.speed_row != 0.0:
            v = 0.0
            for i in range(4):
                if u.speed_weights[i] > 0.0:
                    v += u.speed_weights[i] * cg_speed(veh, i, w[0, i], u.cos_d, u.sin_d, u.yaw_rate_meas)
            Z[p, j] = v
            j += 1
        elif u.ref_row != 0.0:
            Z[p, j] = X[p, 0]
            j += 1
        if u.rest_row != 0.0:
            Z[p, j] = X[p, 1]
            j += 1
        if u.rest_yaw_row != 0.0:
            Z[p, j] = X[p, 2] - kinematic_yaw_rate(veh, X[p, 0], u.steer)
