"""The 7-DOF vehicle model of Section 2.1: body x/y/yaw (Eq. 1) and four wheel spins (Eq. 2), with the
wheel velocities (Eq. 6), slip ratios (Eq. 5), slip angles (Eq. 7) and vertical loads (Eq. 8).

Arrays of wheel quantities have the wheels on the last axis in the order (fl, fr, rl, rr); all
functions broadcast over leading axes (cubature points, vehicles).

Decisions (docs/decisions.md):

* Eq. 6 and 7 use ``v_X beta`` for the lateral velocity; we use ``v_Y`` itself (exact rigid-body
  kinematics; v_X beta = v_Y to first order). Eq. 7 is the small-angle form of
  ``alpha = arctan(v_y,wheel / v_x,wheel) - delta``; we use the arctan form (same to 1e-3 rad below 3 deg,
  and bounded at low speed).
* Eq. 5 has two branches (driving: denominator omega R; braking: denominator v). With the sign
  convention "positive when driving" both are ``(omega R - v) / max(omega R, v)``, bounded in [-1, 1]:
  -1 is a locked wheel, +1 a wheel spinning on the spot. Below ``V_MIN`` the denominator is held at
  ``V_MIN`` so the ratio stays finite at standstill.
* Eq. 8 as printed puts ``m g l_r/(l_f+l_r)`` on *each* wheel, which sums to twice the weight: the PDF
  dropped the factor 2 of each axle's share. We read m (812 kg, "vehicle mass") as the total mass, of
  which m_s = m - 4 m_w is sprung; Eq. 8 becomes
  ``F_z = m_w g + m_s g l/(2L) -/+ m_s a_x h/(2L) -/+ m_s a_y h l/(B_w L)``, which sums to m g. The
  accelerations are the IMU's a_x, a_y (= v_X' - r v_Y and v_Y' + r v_X, the CG acceleration).
* Rolling resistance F_f = f_roll F_z (Eq. 2) opposes the wheel's rotation.
"""
from __future__ import annotations

import numpy as np

from .params import GRAVITY, VehicleParams

#: Speed [m/s] below which slip ratio and slip angle denominators are held (standstill guard).
V_MIN = 0.5

# Lateral position (+y left) and longitudinal position of each wheel relative to the CG, as signs.
_SIDE = np.array([1.0, -1.0, 1.0, -1.0])       # fl, fr at +y/-y; rl, rr
_FRONT = np.array([True, True, False, False])


def wheel_velocities(vx, vy, r, steer, p: VehicleParams):
    """Eq. 6 (and its lateral companion): velocity of each wheel centre in the wheel's own frame.

    Returns (v_xw, v_yw), shape (..., 4): v_xw along the wheel heading, v_yw across it (left).
    """
    vx = np.asarray(vx, dtype=float)[..., None]
    vy = np.asarray(vy, dtype=float)[..., None]
    r = np.asarray(r, dtype=float)[..., None]
    steer = np.asarray(steer, dtype=float)[..., None]
    half = 0.5 * p.track
    # body-frame velocity of each wheel centre: v + r x rho, rho = (x_i, y_i)
    xi = np.where(_FRONT, p.lf, -p.lr)
    ux = vx - r * _SIDE * half
    uy = vy + r * xi
    d = np.where(_FRONT, steer, 0.0)
    c, s = np.cos(d), np.sin(d)
    return ux * c + uy * s, -ux * s + uy * c


def slip_ratio(omega, v_xw, wheel_radius: float):
    """Eq. 5 with the sign convention 'positive when driving': (omega R - v) / max(omega R, v)."""
    wr = np.asarray(omega) * wheel_radius
    den = np.maximum(np.maximum(wr, v_xw), V_MIN)
    return (wr - v_xw) / den


def slip_angles(v_xw, v_yw):
    """Eq. 7 (arctan form): alpha = arctan(v_yw / v_xw) in the wheel frame (= direction minus heading)."""
    return np.arctan(v_yw / np.maximum(np.abs(v_xw), V_MIN))


def vertical_loads(ax, ay, p: VehicleParams):
    """Eq. 8 (quasi-static load transfer; with the factor-2 correction of the module docstring)."""
    ax = np.asarray(ax, dtype=float)[..., None]
    ay = np.asarray(ay, dtype=float)[..., None]
    L = p.wheelbase
    ms = p.mass - 4.0 * p.wheel_mass
    l_other = np.where(_FRONT, p.lr, p.lf)              # static share of each axle
    sign_x = np.where(_FRONT, -1.0, 1.0)                 # accelerating unloads the front
    static = p.wheel_mass * GRAVITY + ms * GRAVITY * l_other / (2.0 * L)
    long_transfer = sign_x * ms * ax * p.cg_height / (2.0 * L)
    lat_transfer = -_SIDE * ms * ay * p.cg_height * l_other / (p.track * L)   # left turn (ay>0) unloads left
    return static + long_transfer + lat_transfer


def body_forces(fx, fy, steer):
    """Resultant of the tire forces in body axes: (F_X, F_Y) with the front wheels steered by delta (Eq. 1)."""
    steer = np.asarray(steer, dtype=float)[..., None]
    d = np.where(_FRONT, steer, 0.0)
    c, s = np.cos(d), np.sin(d)
    FX = (fx * c - fy * s).sum(axis=-1)
    FY = (fx * s + fy * c).sum(axis=-1)
    return FX, FY, c, s


def yaw_moment(fx, fy, steer, p: VehicleParams):
    """Right-hand side of the yaw equation of Eq. 1 [N m]."""
    steer = np.asarray(steer, dtype=float)[..., None]
    d = np.where(_FRONT, steer, 0.0)
    c, s = np.cos(d), np.sin(d)
    xi = np.where(_FRONT, p.lf, -p.lr)
    yi = _SIDE * 0.5 * p.track
    fbx = fx * c - fy * s
    fby = fx * s + fy * c
    return (xi * fby - yi * fbx).sum(axis=-1)


def body_accelerations(fx, fy, steer, p: VehicleParams):
    """Eq. 1: IMU accelerations a_x = (v_X' - r v_Y), a_y = (v_Y' + r v_X) and yaw acceleration r'."""
    FX, FY, _, _ = body_forces(fx, fy, steer)
    return FX / p.mass, FY / p.mass, yaw_moment(fx, fy, steer, p) / p.yaw_inertia


def rolling_resistance_force(omega, fz, p: VehicleParams):
    """F_f = f_roll F_z, opposing the rotation (Eq. 2)."""
    return p.rolling_resistance * np.asarray(fz) * np.tanh(np.asarray(omega) / 0.5)


def wheel_spin_acceleration(torque, fx, fz, omega, p: VehicleParams):
    """Eq. 2: I_w omega' = T_d - T_b - F_x R - F_f R."""
    return (np.asarray(torque) - (np.asarray(fx) + rolling_resistance_force(omega, fz, p)) * p.wheel_radius) / p.wheel_inertia
