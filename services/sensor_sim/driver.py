"""Reference path geometry (straights, clothoids, arcs) and the driver model.

* :class:`ReferencePath` - the path as a dense table (0.05 m) of (X, Y, heading), with projection of
  world points to path coordinates (s along the path, d lateral, + left). Beyond the ends the path is
  extended straight. Also the road-coordinate frame for the friction map.
* :class:`Driver` - the test driver, updating its commands at its own ``control_rate`` (100 Hz: a driving robot's
  loop), whatever the log's rate, a zero-order hold to the plant in between (the same run logged at 100 Hz
  or 1 kHz is the same manoeuvre; at the log rate, a 300 Hz log's split-mu stop yawed to 5.1 deg of
  sideslip where the 100 Hz one reached 1.8):
  - speed: PI control with feed-forward of the target's slope and of the driving resistances
    (rolling resistance, aero), F = m (dv*/dt + k_p e + k_i int e) + F_res, distributed to the wheels
    by a drive split and a (front-biased) brake split, per-wheel torque limits;
  - steering: pure pursuit (Coulter 1992) towards a look-ahead point L_d = max(L_min, t_p v) on the
    path, delta = atan(2 L sin(eta) / L_d), L the wheelbase, a steering-wheel rate limit and a
    first-order neuromuscular lag (time constant ``steer_lag``);
  - open-loop steering profiles (sine, points) bypass pure pursuit;
  - torque overrides of the scenario blend the speed controller out (hard braking to lock-up).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def steering_wheel_profile(st, t: float) -> float:
    """Open-loop steering-wheel angle [rad] at time t of a scenario's ``[steering]`` (modes sine / points /
    none)."""
    if st.mode == "sine":
        tt = t - st.start
        if tt < 0 or (st.cycles > 0 and tt > st.cycles * st.period):
            return 0.0
        return math.radians(st.amplitude_deg) * math.sin(2 * math.pi * tt / st.period)
    if st.mode == "points":
        xs = [p[0] for p in st.points]
        ys = [p[1] for p in st.points]
        return math.radians(float(np.interp(t, xs, ys)))
    return 0.0


def _rng(lo=None, hi=None, *, lo_open=False):
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


@dataclass(frozen=True)
class DriverParams:
    """Driver settings (the [driver] section of a scenario may override them)."""

    kp: float = field(default=0.8, metadata=_rng(0.0, 50.0))                # [1/s] speed error -> accel
    ki: float = field(default=0.15, metadata=_rng(0.0, 50.0))               # [1/s^2]
    max_accel: float = field(default=4.0, metadata=_rng(0.0, 15.0))         # [m/s^2] demand limits
    max_decel: float = field(default=7.0, metadata=_rng(0.0, 15.0))
    drive_split_front: float = field(default=0.5, metadata=_rng(0.0, 1.0))  # 4 in-wheel motors
    brake_split_front: float = field(default=0.65, metadata=_rng(0.0, 1.0))
    max_drive_torque: float = field(default=400.0, metadata=_rng(0.0, 5000.0))   # per wheel [N m]
    max_brake_torque: float = field(default=1200.0, metadata=_rng(0.0, 5000.0))  # per wheel [N m]
    lookahead_min: float = field(default=5.0, metadata=_rng(0.5, 100.0))    # pure pursuit [m]
    lookahead_time: float = field(default=0.9, metadata=_rng(0.0, 10.0))    # [s]
    steer_rate_max: float = field(default=10.0, metadata=_rng(0.1, 100.0))  # steering wheel [rad/s]
    steer_lag: float = field(default=0.08, metadata=_rng(0.0, 2.0))         # [s]
    tcs_slip: float = field(default=0.3, metadata=_rng(0.0, 1.0))           # traction control threshold (0: off)
    control_rate: float = field(default=100.0, metadata=_rng(1.0, 10000.0))  # [Hz] command updates


class ReferencePath:
    """Piecewise straight / clothoid / arc path starting at the origin heading +X, tabulated every ``ds``."""

    def __init__(self, segments=(), ds: float = 0.05, extend: float = 2000.0):
        kap0 = 0.0
        curv = [0.0]
        lens = []
        for seg in segments:
            n = max(1, int(round(seg.length / ds)))
            if seg.kind == "straight":
                k = np.zeros(n); kap0 = 0.0
            elif seg.kind == "arc":
                k = np.full(n, seg.curvature); kap0 = seg.curvature
            else:  # clothoid: curvature linear in s
                k = kap0 + (seg.curvature - kap0) * (np.arange(1, n + 1) / n); kap0 = seg.curvature
            curv.extend(k); lens.extend([seg.length / n] * n)
        n = int(extend / ds)
        curv.extend([0.0] * n); lens.extend([ds] * n)          # straight run-out
        curv = np.array(curv); dsv = np.array(lens)
        # integrate heading (trapezoid in curvature) and position (midpoint heading)
        head = np.concatenate([[0.0], np.cumsum(0.5 * (curv[:-1] + curv[1:]) * dsv)])
        hm = 0.5 * (head[:-1] + head[1:])
        x = np.concatenate([[0.0], np.cumsum(np.cos(hm) * dsv)])
        y = np.concatenate([[0.0], np.cumsum(np.sin(hm) * dsv)])
        self.s = np.concatenate([[0.0], np.cumsum(dsv)])
        self.x, self.y, self.heading, self.curvature = x, y, head, curv
        self.ds = ds
        self.length = float(sum(seg.length for seg in segments))

    def project(self, px, py, hint, reach: float = 2.0):
        """(s, d, index) of points (px, py) near table index ``hint`` (arrays of equal shape).

        Searches +-``reach`` m around the hint (callers pass at least the distance travelled since the
        hint), then refines along the local tangent. Points before the start are extended straight (s < 0).
        """
        w = max(2, int(math.ceil(reach / self.ds)))
        base = np.clip(np.asarray(hint) - w, 0, len(self.s) - 2 * w - 1)
        idx = base[..., None] + np.arange(2 * w + 1)
        dx = px[..., None] - self.x[idx]
        dy = py[..., None] - self.y[idx]
        j = np.argmin(dx * dx + dy * dy, axis=-1)
        i = np.take_along_axis(idx, j[..., None], -1)[..., 0]
        h = self.heading[i]
        ex = px - self.x[i]
        ey = py - self.y[i]
        c, s = np.cos(h), np.sin(h)
        return self.s[i] + c * ex + s * ey, -s * ex + c * ey, i

    def point_at(self, s):
        s = float(min(max(s, 0.0), self.s[-1]))
        return (float(np.interp(s, self.s, self.x)), float(np.interp(s, self.s, self.y)))


class Driver:
    """Test driver: PI speed control -> four wheel torques, pure pursuit or open-loop -> steering wheel."""

    def __init__(self, scenario, vehicle, plant_params, path: ReferencePath):
        self.sc = scenario
        self.p: DriverParams = scenario.driver
        self.veh = vehicle
        self.pp = plant_params
        self.path = path
        self.integral = 0.0
        self.swa = 0.0          # steering-wheel angle [rad], after rate limit and lag
        self.path_hint = np.array(0)

    def _resistance(self, v):
        return (self.veh.rolling_resistance * self.veh.mass * 9.81 * math.tanh(v / 0.5)
                + 0.5 * self.pp.air_density * self.pp.drag_area * v * abs(v))

    def torques(self, t, v, odo, dt, slip=None):
        """Per-wheel torque command [N m] (fl, fr, rl, rr) at time t, forward speed v, odometer odo.

        ``slip``: the wheels' slip ratios (the ECU's view); a simple traction control scales a wheel's
        *drive* torque down linearly from 1 at ``tcs_slip`` to 0.2 at ``tcs_slip`` + 0.1. Braking has no ABS,
        so the torque overrides can lock a wheel.
        """
        p, sc, veh = self.p, self.sc, self.veh
        sp = sc.speed
        x = t if sp.by == "time" else odo
        v_t = sp.target(x)
        slope = sp.slope(x) * (1.0 if sp.by == "time" else max(v, 0.0))
        e = v_t - v
        ov, w = sc.override_torque(t)
        if w < 1.0:
            self.integral = float(np.clip(self.integral + e * dt, -5.0 / max(p.ki, 1e-6), 5.0 / max(p.ki, 1e-6)))
        a = slope + p.kp * e + p.ki * self.integral
        if v_t <= 0.05 and v < 0.3:
            a = min(a, 0.0)                           # hold the car at standstill with the brakes
        a = min(max(a, -p.max_decel), p.max_accel)
        force = veh.mass * a + self._resistance(v)
        tq_total = force * veh.wheel_radius
        if tq_total >= 0:
            f = p.drive_split_front
            tq = tq_total * np.array([f / 2, f / 2, (1 - f) / 2, (1 - f) / 2])
            tq = np.minimum(tq, p.max_drive_torque)
        else:
            f = p.brake_split_front
            tq = tq_total * np.array([f / 2, f / 2, (1 - f) / 2, (1 - f) / 2])
            tq = np.maximum(tq, -p.max_brake_torque)
        if ov is not None:
            tq = (1.0 - w) * tq + w * ov
            if w >= 1.0:
                self.integral = 0.0
        if slip is not None and p.tcs_slip > 0:
            f = np.clip(1.0 - (np.asarray(slip) - p.tcs_slip) / 0.1, 0.2, 1.0)
            tq = np.where(tq > 0, tq * f, tq)
        return tq

    def steering_wheel(self, t, X, Y, psi, v, dt):
        """Steering-wheel angle [rad] at time t from the pose (X, Y, psi) and speed v."""
        st = self.sc.steering
        if st.mode != "path":
            return steering_wheel_profile(st, t)
        p = self.p
        s, _, i = self.path.project(np.array(X), np.array(Y), self.path_hint, reach=2.0 + abs(v) * dt)
        self.path_hint = i
        ld = max(p.lookahead_min, p.lookahead_time * v)
        tx, ty = self.path.point_at(float(s) + ld)
        # look-ahead point in the body frame, from the rear axle (pure pursuit's reference point)
        rx = X - self.veh.lr * math.cos(psi)
        ry = Y - self.veh.lr * math.sin(psi)
        ex, ey = tx - rx, ty - ry
        lx = math.cos(psi) * ex + math.sin(psi) * ey
        ly = -math.sin(psi) * ex + math.cos(psi) * ey
        dist2 = lx * lx + ly * ly
        delta = math.atan(2.0 * self.veh.wheelbase * ly / max(dist2, 1e-6))
        target = delta * self.veh.steering_ratio
        # neuromuscular lag + rate limit
        if p.steer_lag > 0:
            target = self.swa + (target - self.swa) * min(1.0, dt / p.steer_lag)
        step = p.steer_rate_max * dt
        self.swa += min(max(target - self.swa, -step), step)
        return self.swa
