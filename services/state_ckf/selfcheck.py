"""Self-checks of the vehicle file: does the car behave like the one the estimator was configured for?

A wrong vehicle file is otherwise silent: run with the paper car's defaults on a car with 0.344 m wheels,
v_X reads 15.7 % low for the whole log, although the wheel speeds and the integrated a_X disagree all the
time. The state filter accumulates, from what it sees anyway, three least-squares fits whose answer is 1 for
a right vehicle file:

* **wheel radius**: over windows of ``WINDOW`` s of rolling with little slip (every wheel below ``FREE_USE``
  of its load in longitudinal force, |a_Y| below ``LINEAR_AY``, v_X above ``MIN_SPEED``), the change of the
  mean wheel speed omega R_conf / (1 + lambda_i) (lambda_i the slip its force explains on the reference road,
  ``initial_mu``: not on the friction estimated, which reads a wrong radius as slip) against
  the change of speed integrated from the accelerometer (a_X; r v_Y is below ~0.01 m/s^2 there, and the
  filter's v_Y, which depends on the vehicle file under test, stays out), fitted as dv_wheel = k dv_imu + c (c
  takes the accelerometer's offset); R_true / R_conf = 1 / k;
* **mass**: in quasi-steady traction and braking without much slip (every wheel below ``LINEAR_USE``, the
  low-passed |a_X| above ``MIN_AX`` and changing by less than ``MAX_JERK``), the RLS forces less the drag
  against the measured a_X, both low-passed over ``SMOOTH`` s, fitted as sum F_x - F_drag = m' a_X + c (the
  RLS force lags a change of the torque by some 30 ms: only steady samples tell the mass); the forces scale
  with 1 / R_conf (F = T / R), so m_true / m_conf = (m' / m_conf) k, k taken as 1 unless the radius check
  itself speaks;
* **steering and yaw gain**: in quasi-steady cornering in the linear range, the measured yaw rate against the
  steady-state bicycle model's v delta / (L + K_us v^2) (K_us from the estimator's tire at the static loads),
  fitted through the origin: a steering ratio, a steer offset, a wheelbase or a cornering stiffness that is
  wrong shows as a gain other than 1.

Each fit reports its value, a standard deviation (from its residuals) and its samples; a check speaks
(:func:`self_check_messages`) when its value is off by more than ``TOLERANCE`` and by more than 3 standard
deviations: "wheel radius looks 18 % larger than configured (0.344 vs 0.29 m)".
"""
from __future__ import annotations

import math

import numpy as np

from services.common.jit import njit
from services.common.tire import lateral_shape, pure_slip_of_utilization, sign
from services.common.vehicle import aerodynamic_drag, vertical_load

WINDOW = 2.0          # [s] windows of the radius check
MIN_SPEED = 3.0       # [m/s]
FREE_USE = 0.15       # longitudinal force / load of every wheel in the radius windows
SMOOTH = 0.2          # [s] low-pass of the mass check's signals
MAX_JERK = 1.0        # [m/s^3] quasi-steady mass samples
LINEAR_USE = 0.3      # ... in the mass samples
LINEAR_AY = 2.0       # [m/s^2] the linear range of the tires
MIN_AX = 0.5          # [m/s^2] mass samples
MIN_STEER = 0.01      # [rad] yaw-gain samples
TOLERANCE = 0.05      # a check speaks beyond this relative error (and 3 sigma)

#: The accumulators (least-squares sums) of the three fits, and the current radius window.
SELF_CHECK = np.dtype([
    ("win_t", "f8"), ("win_v0", "f8"), ("win_imu", "f8"), ("win_ok", "f8"), ("win_open", "f8"),
    ("ax_lp", "f8"), ("f_lp", "f8"), ("lp_ok", "f8"),
    ("r_n", "f8"), ("r_x", "f8"), ("r_y", "f8"), ("r_xx", "f8"), ("r_xy", "f8"), ("r_yy", "f8"),
    ("m_n", "f8"), ("m_x", "f8"), ("m_y", "f8"), ("m_xx", "f8"), ("m_xy", "f8"), ("m_yy", "f8"),
    ("y_n", "f8"), ("y_xx", "f8"), ("y_xy", "f8"), ("y_yy", "f8"),
])


@njit
def static_cornering_stiffness(par, front):
    """The axle's cornering stiffness [N/rad] of the estimator's tire (B C D of the lateral MF, two wheels)
    at the static loads."""
    i = 0 if front else 2
    B, C, D, _ = lateral_shape(par.tire.b, vertical_load(par.vehicle, i, 0.0, 0.0))
    return 2.0 * B * C * D


@njit
def free_rolling_speed(par, omega, fx, fz):
    """The mean wheel speed of the radius check [m/s]: each wheel corrected by the slip its force explains on
    the reference road (``initial_mu``), not on the friction estimated: with a wrong radius every wheel seems
    to slip, the friction stage reads that as a road, and its correction would blur the fit."""
    v = 0.0
    for i in range(4):
        use = min(abs(fx[i]) / max(fz[i], 1.0), par.initial_mu * par.tire.peak_mu)
        lam = sign(fx[i]) * pure_slip_of_utilization(par.tire, use, par.initial_mu)
        v += 0.25 * omega[i] * par.vehicle.wheel_radius / (1.0 + lam)
    return v


@njit
def self_check_update(par, sc, t, ax, ay, r, steer, omega, fx, fz, vx, T):
    """One sample into the three fits (module docstring)."""
    veh = par.vehicle
    if not (vx > MIN_SPEED) or T <= 0.0:
        sc.win_open = 0.0
        return
    use_max = 0.0
    for i in range(4):
        use_max = max(use_max, abs(fx[i]) / max(fz[i], 1.0))
    # wheel radius: windows of rolling with little slip (the wheel speed only where a window opens or ends)
    free = use_max < FREE_USE and abs(ay) < LINEAR_AY
    if sc.win_open == 0.0:
        if free:
            sc.win_open = 1.0
            sc.win_t = t
            sc.win_v0 = free_rolling_speed(par, omega, fx, fz)
            sc.win_imu = 0.0
    else:
        sc.win_imu += ax * T
        if not free:
            sc.win_open = 0.0
        elif t - sc.win_t >= WINDOW:
            v_wheel = free_rolling_speed(par, omega, fx, fz)
            x = sc.win_imu
            y = v_wheel - sc.win_v0
            sc.r_n += 1.0
            sc.r_x += x
            sc.r_y += y
            sc.r_xx += x * x
            sc.r_xy += x * y
            sc.r_yy += y * y
            sc.win_t = t
            sc.win_v0 = v_wheel
            sc.win_imu = 0.0
    # mass: quasi-steady traction and braking in the linear range, both signals low-passed alike
    a = min(1.0, T / SMOOTH)
    f = fx[0] + fx[1] + fx[2] + fx[3] - aerodynamic_drag(veh, vx)
    if sc.lp_ok == 0.0:
        sc.ax_lp = ax
        sc.f_lp = f
        sc.lp_ok = 1.0
    ax_old = sc.ax_lp
    sc.ax_lp += a * (ax - sc.ax_lp)
    sc.f_lp += a * (f - sc.f_lp)
    steady = abs(sc.ax_lp - ax_old) <= MAX_JERK * T
    if use_max < LINEAR_USE and abs(sc.ax_lp) > MIN_AX and abs(ay) < LINEAR_AY and steady:
        x = sc.ax_lp
        y = sc.f_lp
        sc.m_n += 1.0
        sc.m_x += x
        sc.m_y += y
        sc.m_xx += x * x
        sc.m_xy += x * y
        sc.m_yy += y * y
    # steering and yaw gain: the linear range, quasi-steady
    if abs(ay) < LINEAR_AY and abs(steer) > MIN_STEER and use_max < LINEAR_USE:
        L = veh.lf + veh.lr
        cf = static_cornering_stiffness(par, True)
        cr = static_cornering_stiffness(par, False)
        k_us = veh.mass / L * (veh.lr / cf - veh.lf / cr)
        r_ss = vx * steer / (L + k_us * vx * vx)
        sc.y_n += 1.0
        sc.y_xx += r_ss * r_ss
        sc.y_xy += r_ss * r
        sc.y_yy += r * r


def _line(n, sx, sy, sxx, sxy, syy):
    """Least-squares y = a x + b: (a, std of a), or (nan, nan) with too little spread."""
    if n < 3:
        return math.nan, math.nan
    d = n * sxx - sx * sx
    if d <= 1e-12 * max(n * sxx, 1e-300):
        return math.nan, math.nan
    a = (n * sxy - sx * sy) / d
    b = (sy - a * sx) / n
    sse = max(syy - 2 * a * sxy - 2 * b * sy + a * a * sxx + 2 * a * b * sx + n * b * b, 0.0)
    s2 = sse / max(n - 2, 1)
    return a, math.sqrt(s2 * n / d)


def _origin(n, sxx, sxy, syy):
    """Least-squares y = a x: (a, std of a)."""
    if n < 3 or sxx <= 0.0:
        return math.nan, math.nan
    a = sxy / sxx
    s2 = max(syy - 2 * a * sxy + a * a * sxx, 0.0) / max(n - 1, 1)
    return a, math.sqrt(s2 / sxx)


def self_check_summary(sc, vehicle) -> dict:
    """The three checks as a dict: ratio (true / configured), its std, samples, and the configured value.

    Parameters
    ----------
    sc : SELF_CHECK record
    vehicle : VehicleParams
        The configured car.

    Returns
    -------
    dict
        ``wheel_radius``, ``mass``, ``yaw_gain``: each ``{"ratio", "std", "samples", "configured"}``
        (ratio null without enough data).
    """
    k, sk = _line(sc["r_n"], sc["r_x"], sc["r_y"], sc["r_xx"], sc["r_xy"], sc["r_yy"])
    radius = 1.0 / k if k and np.isfinite(k) and k > 0 else math.nan
    radius_std = sk / k ** 2 if np.isfinite(radius) else math.nan
    m, sm = _line(sc["m_n"], sc["m_x"], sc["m_y"], sc["m_xx"], sc["m_xy"], sc["m_yy"])
    speaks = np.isfinite(radius) and abs(radius - 1.0) > TOLERANCE and abs(radius - 1.0) > 3.0 * radius_std
    k_used = k if speaks else 1.0
    mass = m / vehicle.mass * k_used if np.isfinite(m) else math.nan
    mass_std = sm / vehicle.mass * k_used if np.isfinite(m) else math.nan
    g, sg = _origin(sc["y_n"], sc["y_xx"], sc["y_xy"], sc["y_yy"])
    none = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
    return {"wheel_radius": {"ratio": none(radius), "std": none(radius_std), "samples": int(sc["r_n"]),
                             "configured": vehicle.wheel_radius},
            "mass": {"ratio": none(mass), "std": none(mass_std), "samples": int(sc["m_n"]),
                     "configured": vehicle.mass},
            "yaw_gain": {"ratio": none(g), "std": none(sg), "samples": int(sc["y_n"]), "configured": 1.0}}


def self_check_messages(summary: dict) -> list[str]:
    """The checks that speak: off by more than TOLERANCE and 3 sigma, as sentences."""
    out = []
    names = {"wheel_radius": ("wheel radius", "m"), "mass": ("mass", "kg"), "yaw_gain": ("steering/yaw gain", "")}
    for key, d in summary.items():
        r, s = d["ratio"], d["std"]
        if r is None or s is None or abs(r - 1.0) <= TOLERANCE or abs(r - 1.0) <= 3.0 * s:
            continue
        name, unit = names[key]
        word = "larger" if r > 1.0 else "smaller"
        if unit:
            out.append(f"{name} looks {100 * abs(r - 1):.0f} % {word} than configured "
                       f"({r * d['configured']:.3g} vs {d['configured']:.3g} {unit}; {d['samples']} samples)")
        else:
            out.append(f"{name} looks {100 * abs(r - 1):.0f} % {word} than the model's "
                       f"(a wrong wheel radius, steering ratio, steer offset, wheelbase or cornering stiffness; {d['samples']} samples)")
    return out

