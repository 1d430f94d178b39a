"""Numba-compiled tire-force RLS step (:class:`services.tire_force_rls.core.TireForceRLS`): the band-limited
wheel-acceleration differentiator, Eq. 10 and the decoupled scalar RLS of Eq. 12-15, as scalar loops with
the same numerics.

Layouts (flat float64, one kernel also serves a batch, see :mod:`vdse.batch`):

* parameters ``par`` (NPAR): vehicle [10] (as services.state_ckf.fast), forgetting, tau;
* state ``st`` (NSTATE): theta[4], P[4], omega_prev[4], domega[4], has_t, t_prev;
* inputs ``inp`` (NIN): t, ax, ay, omega[4], torque[4];
* outputs ``out`` (NOUT): t, fx[4], fz[4].
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from services.common.params import WHEELS

from services.state_ckf.fast import vertical_load

from .core import FX_KEYS, FZ_KEYS, OMEGA_KEYS, TORQUE_KEYS, TireForceRLS

try:
    import numba as _numba

    def njit(fn):
        return _numba.njit(cache=True, fastmath=False, error_model="numpy")(fn)
except ImportError:  # pragma: no cover
    _numba = None

    def njit(fn):
        return fn


def numba_available() -> bool:
    return _numba is not None


(P_MASS, P_WMASS, P_LF, P_LR, P_TRACK, P_IZ, P_IW, P_H, P_RW, P_FROLL, P_LAMBDA, P_TAU, P_LDT, P_TLAG,
 P_LOCK, P_LOCK_RATIO, P_LOCK_SPEED) = range(17)
NPAR = 17
S_THETA, S_P, S_OMEGA, S_DOMEGA, S_HAST, S_TPREV, S_TACT, S_HASTACT = 0, 4, 8, 12, 16, 17, 18, 22
NSTATE = 23
I_T, I_AX, I_AY, I_OMEGA, I_TORQUE = 0, 1, 2, 3, 7
NIN = 11
NOUT = 9

_IN_KEYS = ("t", "ax", "ay", *OMEGA_KEYS, *TORQUE_KEYS)
OUT_KEYS = ("t", *FX_KEYS, *FZ_KEYS)


def pack_params(rls: TireForceRLS) -> np.ndarray:
    """Kernel parameters. The optional RLSConfig extensions (forgetting_dt, torque_lag, lock_ratio/lock_speed)
    are used when the config has them, else the kernel runs the plain Eq. 10-15 (per-sample forgetting,
    no torque lag, no locked-wheel rule)."""
    p = rls.vehicle.vehicle
    c = rls.config
    has_lock = hasattr(c, "lock_ratio") and hasattr(c, "lock_speed")
    return np.array([p.mass, p.wheel_mass, p.lf, p.lr, p.track, p.yaw_inertia, p.wheel_inertia, p.cg_height,
                     p.wheel_radius, p.rolling_resistance, c.forgetting, c.accel_filter_tau,
                     float(getattr(c, "forgetting_dt", 0.0)), float(getattr(c, "torque_lag", 0.0)),
                     1.0 if has_lock else 0.0, float(getattr(c, "lock_ratio", 0.0)),
                     float(getattr(c, "lock_speed", 0.0))], dtype=float)


@njit
def rls_step(par, st, inp, new, out):
    """One TireForceRLS.step: state ``st`` -> ``new``, outputs (t, F_X[4], F_z[4]) -> ``out``."""
    t = inp[I_T]
    ax = inp[I_AX]
    ay = inp[I_AY]
    Rw = par[P_RW]
    tau = par[P_TAU]
    first = st[S_HAST] == 0.0
    dt = 0.0 if first else t - st[S_TPREV]
    if par[P_LDT] <= 0.0 or first:
        lf = par[P_LAMBDA]
    else:
        lf = par[P_LAMBDA] ** ((t - st[S_TPREV]) / par[P_LDT])
    lag = st[S_HASTACT] != 0.0 and par[P_TLAG] > 0.0
    fzs = out[5:9]         # F_z and theta are built in place in the output row (no allocation)
    th = out[1:5]
    out[0] = t
    for i in range(4):
        fz = vertical_load(i, par[P_MASS], par[P_WMASS], par[P_LF], par[P_LR], par[P_H], par[P_TRACK], ax, ay)
        fzs[i] = fz
        omega = inp[I_OMEGA + i]
        if first:
            domega = 0.0
        else:
            domega = (omega - st[S_OMEGA + i] + tau * st[S_DOMEGA + i]) / (tau + dt)
        torque = inp[I_TORQUE + i]
        if lag:
            ta = st[S_TACT + i]
            dtl = t - st[S_TPREV]
            torque_act = ta + dtl / (par[P_TLAG] + dtl) * (torque - ta)
        else:
            torque_act = torque
        y = torque_act - par[P_FROLL] * fz * math.tanh(omega / 0.5) * Rw - par[P_IW] * domega   # Eq. 10
        theta = st[S_THETA + i]
        P = st[S_P + i]
        e = y - Rw * theta                                  # Eq. 12
        K = P * Rw / (lf + Rw * P * Rw)                     # Eq. 14
        theta = theta + K * e                               # Eq. 13
        P = (1.0 - K * Rw) * P / lf                         # Eq. 15
        th[i] = theta
        new[S_P + i] = P
        new[S_OMEGA + i] = omega
        new[S_DOMEGA + i] = domega
        new[S_TACT + i] = torque_act
    if par[P_LOCK] != 0.0:
        # locked, braked wheels: force from the body (TireForceRLS.locked_wheel_forces)
        v_ref = inp[I_OMEGA] * Rw
        for i in range(1, 4):
            v_ref = max(v_ref, inp[I_OMEGA + i] * Rw)
        n_locked = 0
        lmask = 0
        for i in range(4):
            if ((inp[I_OMEGA + i] * Rw < par[P_LOCK_RATIO] * v_ref) and (inp[I_TORQUE + i] < 0.0)
                    and (v_ref > par[P_LOCK_SPEED])):
                n_locked += 1
                lmask |= 1 << i
        if 0 < n_locked < 4:
            rest_sum = 0.0
            fz_sum = 0.0
            for i in range(4):
                if lmask & (1 << i):
                    fz_sum += fzs[i]
                else:
                    rest_sum += th[i]
            rest = min(par[P_MASS] * ax - rest_sum, 0.0)
            for i in range(4):
                if lmask & (1 << i):
                    th[i] = rest * (fzs[i] / fz_sum)
    for i in range(4):
        new[S_THETA + i] = th[i]
    new[S_HASTACT] = 1.0
    new[S_HAST] = 1.0
    new[S_TPREV] = t


class FastRLSState:
    """The kernel's flat state; views ``theta``, ``P``, ``omega_prev``, ``domega``, ``t_prev`` like RLSState."""

    __slots__ = ("buf",)

    def __init__(self, buf):
        self.buf = buf

    theta = property(lambda self: self.buf[S_THETA:S_THETA + 4].copy())
    P = property(lambda self: self.buf[S_P:S_P + 4].copy())
    omega_prev = property(lambda self: self.buf[S_OMEGA:S_OMEGA + 4].copy())
    domega = property(lambda self: self.buf[S_DOMEGA:S_DOMEGA + 4].copy())
    t_prev = property(lambda self: float(self.buf[S_TPREV]) if self.buf[S_HAST] else None)
    torque_act = property(lambda self: self.buf[S_TACT:S_TACT + 4].copy() if self.buf[S_HASTACT] else None)


def state_buffer_from(rls: TireForceRLS, from_outputs: Mapping[str, float] | None = None) -> np.ndarray:
    s = TireForceRLS.initial_state(rls, from_outputs)
    buf = np.zeros(NSTATE)
    buf[S_THETA:S_THETA + 4] = s.theta
    buf[S_P:S_P + 4] = s.P
    return buf


class NumbaTireForceRLS(TireForceRLS):
    """TireForceRLS with the numba kernel (same constructor, initial_state/step interface)."""

    def __init__(self, vehicle=None, config=None):
        super().__init__(vehicle, config)
        self._par = pack_params(self)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> FastRLSState:
        return FastRLSState(state_buffer_from(self, from_outputs))

    def step(self, state: FastRLSState, inputs: Mapping[str, float]):
        inp = np.array([inputs[k] for k in _IN_KEYS], dtype=float)
        new = np.empty(NSTATE)
        out = np.empty(NOUT)
        rls_step(self._par, state.buf, inp, new, out)
        return FastRLSState(new), dict(zip(OUT_KEYS, out.tolist()))
