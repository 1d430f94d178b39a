"""The 7-DOF vehicle model of Section 2.1 as compiled per-wheel kernels: wheel velocities (Eq. 6), slip ratio
(Eq. 5), slip angle (Eq. 7), vertical loads (Eq. 8), the tire forces' resultant and yaw moment (Eq. 1) and
the wheel-spin equation (Eq. 2).

Every kernel takes the vehicle record :data:`VEHICLE` (from :func:`vehicle_record`) and one wheel index
``i`` (0 fl, 1 fr, 2 rl, 3 rr; fl at +y, front wheels steered by delta); arrays are handled by the caller's
loop, and :data:`slip_ratio_of` / :data:`slip_angle_of` are the same kernels as numpy ufuncs.

Decisions (docs/decisions.md):

* Eq. 6 and 7 use ``v_X beta`` for the lateral velocity; we use ``v_Y`` itself (exact rigid-body
  kinematics; v_X beta = v_Y to first order). Eq. 7 is the small-angle form of
  ``alpha = arctan(v_y,wheel / v_x,wheel) - delta``; we use the arctan form (same to 1e-3 rad below 3 deg,
  and bounded at low speed).
* Eq. 5 has two branches (driving: denominator omega R; braking: denominator v). With the sign
  convention "positive when driving" both are ``(omega R - v) / max(omega R, v)``, bounded in [-1, 1]:
  -1 is a locked wheel, +1 a wheel spinning on the spot. Below :data:`V_MIN` the denominator is held at
  ``V_MIN`` so the ratio stays finite at standstill.
* Eq. 8 as printed puts ``m g l_r/(l_f+l_r)`` on *each* wheel, which sums to twice the weight: the PDF
  dropped the factor 2 of each axle's share. We read m (812 kg, "vehicle mass") as the total mass, of
  which m_s = m - 4 m_w is sprung; Eq. 8 becomes
  ``F_z = m_w g + m_s g l/(2L) -/+ m_s a_x h/(2L) -/+ m_s a_y h l/(B_w L)``, which sums to m g. The
  accelerations are the IMU's a_x, a_y (= v_X' - r v_Y and v_Y' + r v_X, the CG acceleration).
* Rolling resistance F_f = f_roll F_z (Eq. 2) opposes the wheel's rotation (tanh over 0.5 rad/s).
"""
from __future__ import annotations

import math

import numpy as np

from .jit import njit, ufunc
from .layout import config_dtype, pack_config
from .params import GRAVITY, VehicleParams

#: Speed [m/s] below which slip ratio and slip angle denominators are held (standstill guard).
V_MIN = 0.5
#: Wheel speed [rad/s] over which the rolling resistance reaches its full value (tanh).
ROLLING_OMEGA = 0.5

#: The record type of :class:`VehicleParams` as the kernels read it.
VEHICLE = config_dtype(VehicleParams)


def vehicle_record(p: VehicleParams) -> np.ndarray:
    """The kernels' vehicle record of ``p`` (shape (1,)).

    Parameters
    ----------
    p : VehicleParams
        Body and wheel parameters.

    Returns
    -------
    numpy.ndarray
        A record of :data:`VEHICLE`.
    """
    return pack_config(VEHICLE, p)


@njit
def is_front(i):
    """True for the steered front wheels (fl, fr)."""
    return i < 2


@njit
def side_sign(i):
    """+1 for a left wheel (fl, rl, at +y), -1 for a right wheel."""
    return 1.0 if i % 2 == 0 else -1.0


@njit
def vertical_load(veh, i, ax, ay):
    """Eq. 8, quasi-static load transfer with the factor-2 correction (module docstring) [N].

    Parameters
    ----------
    veh : VEHICLE record
    i : int
        Wheel index.
    ax, ay : float
        IMU accelerations at the CG [m/s^2].

    Returns
    -------
    float
        F_z of wheel i.
    """
    L = veh.lf + veh.lr
    ms = veh.mass - 4.0 * veh.wheel_mass
    front = is_front(i)
    l_other = veh.lr if front else veh.lf          # static share of this axle
    sign_x = -1.0 if front else 1.0                 # accelerating unloads the front
    side = side_sign(i)
    static = veh.wheel_mass * GRAVITY + ms * GRAVITY * l_other / (2.0 * L)
    long_transfer = sign_x * ms * ax * veh.cg_height / (2.0 * L)
    lat_transfer = -side * ms * ay * veh.cg_height * l_other / (veh.track * L)   # a left turn unloads the left
    return static + long_transfer + lat_transfer


@njit
def wheel_velocity(veh, i, vx, vy, r, cos_d, sin_d):
    """Eq. 6 and its lateral companion: the velocity of wheel i's centre in the wheel's own frame.

    Parameters
    ----------
    veh : VEHICLE record
    i : int
    vx, vy, r : float
        Body velocities [m/s] and yaw rate [rad/s].
    cos_d, sin_d : float
        cos and sin of the front road-wheel angle (used for the front wheels only).

    Returns
    -------
    (float, float)
        (v_xw along the wheel heading, v_yw across it, to the left) [m/s].
    """
    ux = vx - r * side_sign(i) * 0.5 * veh.track
    if is_front(i):
        uy = vy + r * veh.lf
        return ux * cos_d + uy * sin_d, -ux * sin_d + uy * cos_d
    return ux, vy - r * veh.lr


@njit
def slip_ratio(omega, v_xw, wheel_radius):
    """Eq. 5 with the sign convention 'positive when driving': (omega R - v) / max(omega R, v, V_MIN)."""
    wr = omega * wheel_radius
    return (wr - v_xw) / max(max(wr, v_xw), V_MIN)


@njit
def slip_angle_tangent(v_xw, v_yw):
    """Eq. 7 (arctan form): tan(alpha) = v_yw / max(|v_xw|, V_MIN); alpha = arctan of it [rad]."""
    return v_yw / max(abs(v_xw), V_MIN)


@njit
def slip_angle(v_xw, v_yw):
    """Eq. 7 (arctan form): alpha = arctan(v_yw / max(|v_xw|, V_MIN)) [rad] (direction of travel minus heading)."""
    return math.atan(slip_angle_tangent(v_xw, v_yw))


@njit
def rolling_resistance_force(rolling_resistance, fz, omega):
    """Eq. 2: F_f = f_roll F_z, opposing the rotation [N]."""
    return rolling_resistance * fz * math.tanh(omega / ROLLING_OMEGA)


@njit
def force_in_body(i, fx, fy, cos_d, sin_d):
    """The tire force (F_x, F_y) of wheel i in body axes (front wheels rotated by delta), Eq. 1."""
    if is_front(i):
        return fx * cos_d - fy * sin_d, fx * sin_d + fy * cos_d
    return fx, fy


@njit
def yaw_moment(veh, i, fbx, fby):
    """Wheel i's share of the yaw moment of Eq. 1, x_i F_yb - y_i F_xb [N m], from its body-axis force."""
    xi = veh.lf if is_front(i) else -veh.lr
    return xi * fby - side_sign(i) * 0.5 * veh.track * fbx


@njit
def aerodynamic_drag(veh, vx):
    """The body's aerodynamic drag along x, 1/2 rho C_d A v_X |v_X| [N] (opposing the motion). Not in the
    paper's Eq. 1 and 16; a car at 45 km/h with C_d A = 0.6 m^2 feels 56 N of it, which integrated open
    loop over 10 s of spinning wheels (no wheel-speed reference) is 0.7 m/s of v_X."""
    return 0.5 * veh.air_density * veh.drag_area * vx * abs(vx)


@njit
def wheel_spin_acceleration(veh, torque, fx, fz, omega):
    """Eq. 2: omega' = (T - (F_x + F_f) R) / I_w [rad/s^2], T = drive minus brake torque."""
    return (torque - (fx + rolling_resistance_force(veh.rolling_resistance, fz, omega)) * veh.wheel_radius
            ) / veh.wheel_inertia


@njit
def cg_speed(veh, i, v_xw, cos_d, sin_d, r):
    """The CG's v_X that explains wheel i's longitudinal speed v_xw by Eq. 6 with the measured yaw rate r
    (v_Y sin(delta) neglected): the affine map of the wheel-speed measurement of v_X (state_ckf)."""
    side = side_sign(i) * 0.5 * veh.track * r
    if is_front(i):
        return (v_xw - r * veh.lf * sin_d) / cos_d + side
    return v_xw + side


#: :func:`slip_ratio` and :func:`slip_angle` as numpy ufuncs (arrays of wheels, samples, ...).
slip_ratio_of = ufunc(slip_ratio, 3)
slip_angle_of = ufunc(slip_angle, 2)
