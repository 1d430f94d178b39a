"""The brake/traction ECU of the simulated car: a production-style 3-phase ABS and a per-wheel TCS.

The ECU sits between the driver (or a scenario's torque override) and the wheel actuators. It sees
what a production ESC unit sees and nothing else:

* the four wheel speeds omega_i (noise-free: the log's sensor noise is added after the run, so the
  plant stays independent of the sensor seed), hence the wheel circumferential speeds v_w = omega R
  and their time derivative (a first-order filtered difference, :attr:`EcuParams.wheel_accel_filter`);
* its longitudinal accelerometer a_x (the plant's a_x plus a fixed :attr:`EcuParams.ax_offset`);
* the driver's per-wheel torque demand (drive > 0, brake < 0).

It does **not** see the vehicle speed, the slip, the road mu or any force. It estimates a vehicle speed
reference itself (:class:`SpeedReference`) and commands per-wheel torques (drive minus brake); that
command is what the car's bus reports (the logged ``torque_*`` of a scenario with an ECU, see
:attr:`EcuParams.torque_report`).

Speed reference (as in production ABS/TCS, e.g. Bosch, *Automotive Handbook*, "Antilock braking
system"): while braking the fastest wheel is the closest to the vehicle speed, while driving the
slowest; the reference follows that wheel, but its slope is bounded by the accelerometer: while
braking it may fall at most ``ref_margin_brake`` m/s^2 faster than a_x says (wheels that all slip would
drag it down) and rise up to ``ref_margin_fast`` faster (a wheel that recovers pulls it up, but the
overshoot of a wheel spinning back up cannot ratchet it); while driving it may rise at most
``ref_margin_drive`` faster than a_x (four spinning wheels would pull it up: with every wheel under TCS
the reference is the integrated a_x, drifting at most that fast) and fall up to ``ref_margin_fast``. A
wheel whose commanded torque has stayed below ``free_torque`` for ``free_time`` rolls freely: if there is one, the reference follows the free wheels (the fastest while braking, else
their mean) within ``ref_margin_fast`` both ways (this also catches a reference left above every wheel
when the accelerometer is misleading, e.g. in a spin). With no torque demand at all the four wheels roll
freely. In a curve the wheel speeds differ from the CG speed by r B/2 (about 1 % at 0.3 rad/s): not
compensated.

ABS, per wheel, a 3-phase pressure modulation cycle (hold / dump / rebuild) on the brake torque
(the torque equivalent of the wheel-cylinder pressure), driven by the wheel deceleration thresholds
-a, +a, +A and the slip threshold lambda_1, after the high-mu control cycle of the Bosch *Automotive
Handbook* (phase numbers as there; its phase 6, the hold after +A, is part of 4 here):

====  ==========  ==========================================================================================
 1    FOLLOW      brake torque = driver demand; -> 2 when the wheel deceleration exceeds -a
                  (``decel_threshold``), -> 3 if the brake slip already exceeds lambda_1
 2    HOLD        torque held; -> 3 when the slip exceeds lambda_1 (``slip_threshold``); -> 7 when the
                  deceleration falls back below -a without it (the wheel found grip)
 3    DUMP        torque falls at ``dump_rate``; -> 4 when the deceleration is back below -a and the slip
                  below ``slip_deep``
 4    HOLD_LOW    torque held while the wheel re-accelerates; -> 5 if its acceleration exceeds +A
                  (``accel_high``, high mu); -> 7 when the acceleration is below +a (``accel_threshold``)
                  and the slip below lambda_1; -> 3 again if it decelerates past -a or stays above
                  lambda_1 for ``max_hold`` s (low mu: the wheel does not recover)
 5    BUILD       torque rises at ``build_rate``; -> 4 when the acceleration falls below +A
 7    REBUILD     rise at ``build_rate`` up to ``rebuild_level`` x the torque at the last dump onset (the
                  lock torque T_lock), then slowly at ``rebuild_rate`` x T_lock per second (the mean of a
                  production valve's stepped rise, adapted to the friction through T_lock; T_lock follows
                  the torque up if the wheel stays stable above it); -> 3 when the
                  deceleration exceeds -a or the slip lambda_1 (next cycle); -> 1 when it reaches the
                  driver's demand
====  ==========================================================================================

Below ``v_off`` (reference speed) or when the driver releases the brake, the ABS hands the brakes back to
the driver (phase 1). Two axle rules of production ABS keep the car straight on split mu:
``rear_select_low``: both rear wheels get the lower of their two brake torques; the yaw-moment build-up
delay: once a front wheel is under ABS control, the front wheels' brake torques may differ by at most
``yaw_delay_offset`` + ``yaw_delay_rate`` x (time since then), so the yaw moment grows slowly enough for
the driver to counter-steer (``yaw_delay_rate = 0`` turns it off; the timer restarts when the driver
releases the brake).

TCS, per wheel: it intervenes when a driven wheel's drive slip (v_w - v_ref)/v_w exceeds ``slip_on``
*and* its excess speed v_w - v_ref exceeds ``dv_on`` (the speed floor matters when pulling away). Then a
PI controller in velocity form moves the wheel's torque limit T_lim to hold the excess speed e at its
target, max(``slip_target`` v_ref / (1 - ``slip_target``), ``dv_target``)::

    dT_lim/dt = -(gain_i e + gain_p (a_w - a_x)),   |dT_lim/dt| <= max_rate,   T_lim >= min_torque

(a_w - a_x: the wheel's acceleration relative to the car's, from the accelerometer). The command is
min(demand, T_lim); the TCS lets go when T_lim is back at the demand with the wheel below its target.

Torques and torque rates are stated for the paper car and scaled by the car's ``torque_scale``
(:mod:`services.sensor_sim.cars`), like every torque in a scenario file.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _rng(lo=None, hi=None, *, lo_open=False):
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


@dataclass(frozen=True)
class EcuParams:
    """Controller timing, sensing and the vehicle speed reference (the ``[ecu]`` section of a scenario)."""

    period: float = field(default=0.001, metadata=_rng(1e-4, 0.02))          # [s] control period (<= plant sub-step)
    wheel_accel_filter: float = field(default=0.01, metadata=_rng(0.0, 0.1))  # [s] low-pass of d(omega R)/dt
    ref_margin_brake: float = field(default=0.3, metadata=_rng(0.0, 20.0))  # [m/s^2] fall beyond a_x, braking
    ref_margin_drive: float = field(default=0.1, metadata=_rng(0.0, 20.0))  # [m/s^2] rise beyond a_x, driving
    ref_margin_fast: float = field(default=3.0, metadata=_rng(0.0, 100.0))  # [m/s^2] trusted direction
    ax_offset: float = field(default=0.0, metadata=_rng(-5.0, 5.0))         # [m/s^2] accelerometer offset
    v_min: float = field(default=0.5, metadata=_rng(0.01, 10.0))            # [m/s] slip denominator floor
    free_torque: float = field(default=20.0, metadata=_rng(0.0, 1000.0))    # [N m] a wheel below it rolls freely
    free_time: float = field(default=0.1, metadata=_rng(0.0, 5.0))          # [s] ... after this long
    torque_report: str = field(default="command", metadata={"choices": ("command", "actual")})


@dataclass(frozen=True)
class AbsParams:
    """3-phase ABS (the ``[abs]`` section of a scenario); see the module docstring for the phases."""

    enabled: bool = True
    decel_threshold: float = field(default=16.0, metadata=_rng(0.5, 500.0))    # -a [m/s^2] wheel deceleration
    accel_threshold: float = field(default=3.0, metadata=_rng(0.0, 500.0))     # +a [m/s^2]
    accel_high: float = field(default=30.0, metadata=_rng(0.0, 1000.0))        # +A [m/s^2]
    slip_threshold: float = field(default=0.08, metadata=_rng(0.005, 0.9))     # lambda_1 [-] brake slip
    slip_deep: float = field(default=0.25, metadata=_rng(0.01, 1.0))           # [-] dump regardless of a_w
    dump_rate: float = field(default=12000.0, metadata=_rng(1.0, 1e6))         # [N m/s] phase 3
    build_rate: float = field(default=6000.0, metadata=_rng(1.0, 1e6))         # [N m/s] phases 5 and 7
    rebuild_level: float = field(default=0.8, metadata=_rng(0.0, 1.0))         # [-] of the last lock torque
    rebuild_rate: float = field(default=1.5, metadata=_rng(0.01, 1000.0))      # [1/s] x the last lock torque
    min_hold: float = field(default=0.004, metadata=_rng(0.0, 1.0))            # [s] phases 2 and 4
    max_hold: float = field(default=0.03, metadata=_rng(0.0, 5.0))             # [s] phase 4 with slip > lambda_1
    v_off: float = field(default=1.5, metadata=_rng(0.0, 20.0))                # [m/s] no ABS below
    rear_select_low: bool = True
    yaw_delay_offset: float = field(default=100.0, metadata=_rng(0.0, 1e5))    # [N m] front difference at once
    yaw_delay_rate: float = field(default=500.0, metadata=_rng(0.0, 1e6))      # [N m/s] its growth (0: off)


@dataclass(frozen=True)
class TcsParams:
    """Per-wheel traction control (the ``[tcs]`` section of a scenario); see the module docstring."""

    enabled: bool = True
    slip_on: float = field(default=0.08, metadata=_rng(0.001, 0.9))            # [-] drive slip: intervene
    dv_on: float = field(default=0.5, metadata=_rng(0.0, 20.0))                # [m/s] excess speed: intervene
    slip_target: float = field(default=0.03, metadata=_rng(0.0, 0.9))          # [-] controlled drive slip
    dv_target: float = field(default=0.15, metadata=_rng(0.0, 20.0))           # [m/s] controlled excess, floor
    gain_i: float = field(default=400.0, metadata=_rng(0.0, 1e6))              # [N m/s per m/s of excess]
    gain_p: float = field(default=30.0, metadata=_rng(0.0, 1e5))               # [N m per m/s of excess]
    max_rate: float = field(default=5000.0, metadata=_rng(1.0, 1e6))           # [N m/s] limit of the change
    min_torque: float = field(default=0.0, metadata=_rng(0.0, 5000.0))         # [N m] floor of the limit


# ABS phases (numbers as in the module docstring)
FOLLOW, HOLD, DUMP, HOLD_LOW, BUILD, REBUILD = 1, 2, 3, 4, 5, 7
PHASES = {FOLLOW: "follow", HOLD: "hold", DUMP: "dump", HOLD_LOW: "hold_low", BUILD: "build", REBUILD: "rebuild"}


class SpeedReference:
    """Vehicle speed reference from the wheel speeds, slope-bounded by the accelerometer (module docstring)."""

    def __init__(self, p: EcuParams, v0: float):
        self.p = p
        self.v = float(v0)

    def update(self, vw, ax: float, braking: bool, driving: bool, h: float, free=None) -> float:
        p = self.p
        fw = [v for v, f in zip(vw, free) if f] if free is not None else []
        if fw:
            sel = max(fw) if braking else sum(fw) / len(fw)
            lo_m = hi_m = p.ref_margin_fast
        elif braking:
            sel, lo_m, hi_m = max(vw), p.ref_margin_brake, p.ref_margin_fast
        elif driving:
            sel, lo_m, hi_m = min(vw), p.ref_margin_fast, p.ref_margin_drive
        else:
            sel, lo_m, hi_m = sum(vw) / 4.0, p.ref_margin_fast, p.ref_margin_fast
        a = ax + p.ax_offset
        lo = self.v + (a - lo_m) * h
        hi = self.v + (a + hi_m) * h
        v = sel if lo <= sel <= hi else (lo if sel < lo else hi)
        self.v = v if v > 0.0 else 0.0
        return self.v


class Ecu:
    """ABS + TCS + speed reference; :meth:`step` maps the driver's demand to the commanded torques.

    Parameters
    ----------
    ecu, abs_, tcs : EcuParams, AbsParams or None, TcsParams or None
        None (or ``enabled = False``) switches that function off (the demand passes through).
    wheel_radius : float
        R [m] (omega -> circumferential speed).
    torque_scale : float
        Factor on every torque and torque rate of the parameters (the car's, see the module docstring).
    omega0 : array (4,)
        Wheel speeds at t = 0 [rad/s] (initial reference and filter state).
    """

    def __init__(self, ecu: EcuParams, abs_: AbsParams | None, tcs: TcsParams | None, wheel_radius: float,
                 torque_scale: float, omega0):
        self.p = ecu
        self.abs = abs_ if abs_ is not None and abs_.enabled else None
        self.tcs = tcs if tcs is not None and tcs.enabled else None
        self.R = float(wheel_radius)
        self.k = float(torque_scale)
        vw = [float(w) * self.R for w in omega0]
        self.vw_prev = vw
        self.aw = [0.0] * 4
        self.ref = SpeedReference(ecu, sum(vw) / 4.0)
        self.phase = [FOLLOW] * 4
        self.t_phase = [0.0] * 4          # time in the current phase [s]
        self.brake = [0.0] * 4            # ABS brake torque (magnitude) [N m]
        self.t_lock = [0.0] * 4           # brake torque at the last dump onset [N m]
        self.tcs_limit = [math.inf] * 4   # TCS drive torque limit T_lim [N m]
        self.tcs_active = [False] * 4
        self.slip = [0.0] * 4             # the ECU's own slip estimate (positive when driving)
        self.cycles = [0] * 4             # ABS cycles: dumps entered from phases 1, 2, 5, 7 (not 4)
        self.yaw_delay_t = -1.0           # time since a front wheel came under ABS control (< 0: not yet)
        self.t_free = [0.0] * 4           # time each wheel's |command| has been below free_torque [s]
        self.cmd = [0.0] * 4              # last command

    @property
    def v_ref(self) -> float:
        return self.ref.v

    def step(self, omega, ax: float, demand, h: float) -> np.ndarray:
        """One control period of length h [s]: wheel speeds omega (4,) [rad/s], accelerometer ax [m/s^2],
        driver demand (4,) [N m] -> commanded torques (4,) [N m] (drive minus brake)."""
        p = self.p
        R = self.R
        dem = [float(d) for d in demand]
        vw = [float(w) * R for w in omega]
        # wheel circumferential acceleration: filtered difference
        g = h / (p.wheel_accel_filter + h)
        for i in range(4):
            raw = (vw[i] - self.vw_prev[i]) / h
            self.aw[i] += g * (raw - self.aw[i])
        self.vw_prev = vw
        braking = any(d < 0.0 for d in dem)
        driving = any(d > 0.0 for d in dem)
        ft = p.free_torque * self.k
        for i in range(4):
            self.t_free[i] = self.t_free[i] + h if abs(self.cmd[i]) < ft else 0.0
        free = [tf >= p.free_time for tf in self.t_free]
        vref = self.ref.update(vw, ax, braking, driving, h, free)
        vmin = p.v_min
        for i in range(4):
            den = max(vw[i], vref, vmin)
            self.slip[i] = (vw[i] - vref) / den
        out = list(dem)
        if self.abs is not None:
            out = self._abs(dem, vref, h, out)
        if self.tcs is not None:
            out = self._tcs(dem, vw, vref, h, out, ax + p.ax_offset)
        self.cmd = out
        return np.array(out)

    # ------------------------------------------------------------------ ABS
    def _abs(self, dem, vref, h, out):
        a = self.abs
        k = self.k
        for i in range(4):
            d = -dem[i] if dem[i] < 0.0 else 0.0          # driver's brake demand (magnitude)
            lam = -self.slip[i]                            # brake slip, positive when braking
            aw = self.aw[i]
            ph = self.phase[i]
            tb = self.brake[i]
            if d <= 0.0 or vref < a.v_off:
                ph, tb = FOLLOW, d
            else:
                self.t_phase[i] += h
                tp = self.t_phase[i]
                new = ph
                if ph == FOLLOW:
                    tb = d
                    if lam > a.slip_threshold:
                        new = DUMP
                    elif aw < -a.decel_threshold:
                        new = HOLD
                elif ph == HOLD:
                    if lam > a.slip_threshold:
                        new = DUMP
                    elif aw > -a.decel_threshold and tp >= a.min_hold:
                        new = REBUILD
                elif ph == DUMP:
                    tb -= a.dump_rate * k * h
                    if aw > -a.decel_threshold and lam < a.slip_deep:
                        new = HOLD_LOW
                elif ph == HOLD_LOW:
                    if lam > a.slip_deep or aw < -a.decel_threshold:
                        new = DUMP
                    elif aw > a.accel_high:
                        new = BUILD
                    elif tp >= a.min_hold and aw < a.accel_threshold and lam < a.slip_threshold:
                        new = REBUILD
                    elif tp >= a.max_hold and lam > a.slip_threshold:
                        new = DUMP
                elif ph == BUILD:
                    tb += a.build_rate * k * h
                    if aw < a.accel_high:
                        new = HOLD_LOW
                elif ph == REBUILD:
                    tl = self.t_lock[i] = max(self.t_lock[i], tb)   # no lock above the old one: it was low
                    tb += a.build_rate * k * h if tb < a.rebuild_level * tl else a.rebuild_rate * tl * h
                    if aw < -a.decel_threshold or lam > a.slip_threshold:
                        new = DUMP
                    elif tb >= d:
                        new = FOLLOW
                if new != ph:
                    if new == DUMP and ph != HOLD_LOW:      # a new cycle (not a further dump step)
                        self.cycles[i] += 1
                        self.t_lock[i] = min(tb, d)
                    ph = new
                    self.t_phase[i] = 0.0
                tb = min(max(tb, 0.0), d)
            self.phase[i] = ph
            self.brake[i] = tb
        tb = self.brake
        if a.rear_select_low and (self.phase[2] != FOLLOW or self.phase[3] != FOLLOW):
            low = min(tb[2], tb[3])
            tb[2] = tb[3] = low
        if a.yaw_delay_rate > 0.0:
            if dem[0] >= 0.0 and dem[1] >= 0.0:
                self.yaw_delay_t = -1.0
            elif self.yaw_delay_t >= 0.0 or self.phase[0] != FOLLOW or self.phase[1] != FOLLOW:
                self.yaw_delay_t = self.yaw_delay_t + h if self.yaw_delay_t >= 0.0 else 0.0
                allow = (a.yaw_delay_offset + a.yaw_delay_rate * self.yaw_delay_t) * k
                t0, t1 = tb[0], tb[1]
                tb[0], tb[1] = min(t0, t1 + allow), min(t1, t0 + allow)
        for i in range(4):
            if dem[i] < 0.0:
                out[i] = -tb[i]
        return out

    # ------------------------------------------------------------------ TCS
    def _tcs(self, dem, vw, vref, h, out, ax):
        c = self.tcs
        k = self.k
        for i in range(4):
            d = dem[i]
            if d <= 0.0:
                self.tcs_active[i] = False
                self.tcs_limit[i] = math.inf
                continue
            dv = vw[i] - vref
            if not self.tcs_active[i]:
                if self.slip[i] > c.slip_on and dv > c.dv_on:
                    self.tcs_active[i] = True
                    self.tcs_limit[i] = min(d, out[i])
                else:
                    continue
            # PI (velocity form) on the excess speed over its target; the derivative is the wheel's
            # acceleration relative to the accelerometer's
            target = max(c.slip_target * vref / (1.0 - c.slip_target), c.dv_target)
            e = dv - target
            rate = -(c.gain_i * e + c.gain_p * (self.aw[i] - ax)) * k
            lim_r = c.max_rate * k
            rate = min(max(rate, -lim_r), lim_r)
            lim = max(self.tcs_limit[i] + rate * h, c.min_torque * k)
            if lim >= d and e < 0.0:
                self.tcs_active[i] = False
                self.tcs_limit[i] = math.inf
                continue
            lim = min(lim, d)
            self.tcs_limit[i] = lim
            out[i] = min(out[i], lim)
        return out
