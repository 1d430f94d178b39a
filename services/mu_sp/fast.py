"""Numba-compiled friction step: :class:`SimilarityPrincipleFriction` (Eq. 46-50 with the RayTable inverse)
and :class:`SlipSlopeFriction` of :mod:`services.mu_sp.core`, as scalar loops with the same numerics.

The RayTable lookup ``exp(np.interp(k, table_k, table_logu))`` is reimplemented as numpy's interp does it
(binary search for the last table point <= k, then slope (x - x_j) + y_j; clamped outside; nan passes).

Layouts (flat float64, one kernel also serves a batch, see :mod:`vdse.batch`):

* parameters ``par`` (NPAR): :func:`pack_params`; the ray table (``table_k``, ``table_logu``) separately;
* state ``st`` (NSTATE): mu[4], seen[4], has_t, t_prev, K[4], P[4] (slip-slope RLS), run[4], fx_prev[4],
  has_fx, hold_until (the vehicle force-transient hold);
* inputs ``inp`` (NIN): t, vx, slip[4], alpha[4], fx[4], fz[4];
* outputs ``out`` (NOUT): t, then per wheel (mu, mu_valid).
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from services.state_ckf.fast import _sign, njit, numba_available  # noqa: F401  (numba_available re-exported)
from services.common.params import WHEELS

from .core import FrictionConfig, SimilarityPrincipleFriction, SlipSlopeFriction, _FrictionEstimator

# parameter layout
(P_KIND, P_VMIN, P_FZMIN, P_COSMIN, P_UTILMIN, P_SLIPMIN, P_MULO, P_MUHI, P_TAU, P_MU0, P_B3PAPER,
 P_SSLF, P_SSMIN, P_SSMAX, P_K0, P_THETA, P_BX, P_CX, P_DX, P_EX, P_KL1, P_KL2, P_ISLOPE, P_PSLIP,
 P_BL, P_KL, P_KMU, P_KEXC, P_RATE, P_PERSIST, P_SIGK, P_TRATE, P_THOLD) = range(33)
NPAR = 33
KIND_SP, KIND_SS = 0.0, 1.0

S_MU, S_SEEN, S_HAST, S_TPREV, S_K, S_P, S_RUN, S_FXPREV, S_HASFX, S_HOLD = 0, 4, 8, 9, 10, 14, 18, 22, 26, 27
NSTATE = 28

I_T, I_VX, I_SLIP, I_ALPHA, I_FX, I_FZ, I_VARVX = 0, 1, 2, 6, 10, 14, 18
NIN = 19   # I_VARVX: P_vx of the state filter, or -1 when the message has no covariance
NOUT = 9

_IN_KEYS = ("t", "vx", *(f"slip_{w}" for w in WHEELS), *(f"alpha_{w}" for w in WHEELS),
            *(f"fx_{w}" for w in WHEELS), *(f"fz_{w}" for w in WHEELS))
OUT_KEYS = ("t", *(f"{q}_{w}" for w in WHEELS for q in ("mu", "mu_valid")))


def pack_params(est: _FrictionEstimator) -> np.ndarray:
    c: FrictionConfig = est.config
    b = est.baseline
    tire = est.tire
    par = np.zeros(NPAR)
    par[P_KIND] = KIND_SS if isinstance(est, SlipSlopeFriction) else KIND_SP
    par[P_VMIN], par[P_FZMIN], par[P_COSMIN] = c.v_min, c.fz_min, c.cos_eta_min
    par[P_UTILMIN], par[P_SLIPMIN], par[P_MULO], par[P_MUHI] = c.util_min, c.slip_min, c.mu_lo, c.mu_hi
    par[P_TAU], par[P_MU0] = c.tau, c.initial_mu
    par[P_B3PAPER] = 1.0 if c.block3_rule == "paper" else 0.0
    par[P_SSLF], par[P_SSMIN], par[P_SSMAX] = c.ss_forgetting, c.ss_slip_min, c.ss_slip_max
    par[P_K0] = getattr(est, "k0", 1.0)
    par[P_THETA] = tire.theta
    par[P_BX], par[P_CX], par[P_DX], par[P_EX] = tire._bx, tire._cx, tire._dx_per_fz, tire._ex
    par[P_KL1], par[P_KL2], par[P_ISLOPE], par[P_PSLIP] = b.k_lambda1, b.k_lambda2, b.initial_slope, b.p_slip
    par[P_BL], par[P_KL], par[P_KMU] = b.b_lambda, b.k_lambda, b.k_mu
    par[P_KEXC] = est.k_excitation
    # optional extensions of FrictionConfig (force-rate and persistence conditions): off when absent
    par[P_RATE] = float(getattr(c, "max_force_rate", -1.0))
    par[P_PERSIST] = float(getattr(c, "persist", 1.0))
    par[P_SIGK] = float(getattr(c, "slip_sigma_factor", 0.0))
    par[P_TRATE] = float(getattr(c, "transient_rate", 0.0))
    par[P_THOLD] = float(getattr(c, "transient_hold", 0.0))
    return par


@njit
def interp(x, xp, fp):
    """np.interp(x, xp, fp) for one x, xp increasing (numpy's compiled_base.c arr_interp)."""
    n = xp.shape[0]
    if math.isnan(x):
        return x
    if x > xp[n - 1]:
        return fp[n - 1]
    if x < xp[0]:
        return fp[0]
    lo = 0
    hi = n
    while lo < hi:                       # last j with xp[j] <= x
        mid = lo + ((hi - lo) >> 1)
        if x >= xp[mid]:
            lo = mid + 1
        else:
            hi = mid
    j = lo - 1
    if j == n - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    res = slope * (x - xp[j]) + fp[j]
    if math.isnan(res):
        res = slope * (x - xp[j + 1]) + fp[j + 1]
        if math.isnan(res) and fp[j] == fp[j + 1]:
            res = fp[j]
    return res


@njit
def mu_x0(par, u):
    """tire.mu_x0: the normalised longitudinal MF at the nominal load."""
    bx = par[P_BX] * u
    return par[P_DX] * math.sin(par[P_CX] * math.atan(bx - par[P_EX] * (bx - math.atan(bx))))


@njit
def sp_raw(par, tk, tl, slip, alpha, fx, fz):
    """SimilarityPrincipleFriction.raw_estimate for one wheel: (mu, valid)."""
    lam = abs(slip)
    ta = abs(math.tan(alpha))
    ty = par[P_THETA] * ta
    s = math.sqrt(lam * lam + ty * ty)
    lam_eq = s / max(1.0 + lam - s, 1e-3)
    cos_eta = lam / s if s > 1e-9 else 1.0
    mu_util = abs(fx) / (max(cos_eta, 1e-6) * max(fz, 1.0))
    k = mu_util / max(lam_eq, 1e-9)
    kl1, kl2, isl = par[P_KL1], par[P_KL2], par[P_ISLOPE]
    if k >= isl:
        block = 0
    elif k >= kl1:
        block = 1
    elif k > kl2:
        block = 2
    else:
        block = 3
    if block == 0:
        mu = math.nan
    elif block == 1:
        kc = min(max(k, kl1), isl)
        u = min(math.exp(interp(kc, tk, tl)), par[P_PSLIP])
        mu = mu_util / (kc * u)
    elif block == 2:
        kc = min(max(k, kl2), kl1)
        u = par[P_BL] / (kc - par[P_KL])
        mu = mu_util / (kc * u)
    elif par[P_B3PAPER] != 0.0:
        mu = par[P_KMU] * mu_util
    else:
        u = math.exp(interp(k, tk, tl))
        mu = mu_util / mu_x0(par, u)
    valid = ((cos_eta >= par[P_COSMIN]) and (k <= par[P_KEXC]) and (mu_util >= par[P_UTILMIN])
             and (lam_eq >= par[P_SLIPMIN]) and block > 0)
    valid = valid and (_sign(fx) == _sign(slip))
    return mu, valid


@njit
def friction_step(par, tk, tl, st, inp, new, out):
    """One _FrictionEstimator.step (SP or SS by par[P_KIND]): state ``st`` -> ``new``, outputs -> ``out``."""
    t = inp[I_T]
    vx = inp[I_VX]
    dt = 0.0 if st[S_HAST] == 0.0 else max(t - st[S_TPREV], 0.0)
    tau = par[P_TAU]
    a = dt / (tau + dt) if tau > 0 else 1.0
    out[0] = t
    hold_until = st[S_HOLD]
    if par[P_TRATE] > 0.0 and st[S_HASFX] != 0.0 and dt > 0.0:
        dsum = 0.0
        fzsum = 0.0
        for i in range(4):
            dsum += inp[I_FX + i] - st[S_FXPREV + i]
            fzsum += inp[I_FZ + i]
        if abs(dsum) > par[P_TRATE] * fzsum * dt:
            hold_until = t + par[P_THOLD]
    held = t < hold_until
    for i in range(4):
        slip = inp[I_SLIP + i]
        fx = inp[I_FX + i]
        fz = inp[I_FZ + i]
        K = st[S_K + i]
        P = st[S_P + i]
        if par[P_KIND] == KIND_SS:
            lam = abs(slip)
            util = abs(fx) / max(fz, 1.0)
            excited = (lam >= par[P_SSMIN]) and (lam <= par[P_SSMAX])
            if excited:
                lf = par[P_SSLF]
                gain = P * lam / (lf + lam * P * lam)
                K = K + gain * (util - lam * K)
                P = (1.0 - gain * lam) * P / lf
            raw = K / par[P_K0]
            valid = excited
        else:
            raw, valid = sp_raw(par, tk, tl, slip, inp[I_ALPHA + i], fx, fz)
        valid = valid and (vx >= par[P_VMIN]) and (fz >= par[P_FZMIN])
        valid = valid and math.isfinite(raw) and (raw >= par[P_MULO]) and (raw <= par[P_MUHI])
        if par[P_RATE] >= 0.0 and st[S_HASFX] != 0.0 and dt > 0.0:
            valid = valid and abs(fx - st[S_FXPREV + i]) <= par[P_RATE] * fz * dt
        if inp[I_VARVX] >= 0.0:
            sig = math.sqrt(inp[I_VARVX]) / max(vx, par[P_VMIN], 1e-3)
            valid = valid and abs(slip) >= par[P_SIGK] * sig
        valid = valid and not held
        run = st[S_RUN + i] + 1.0 if valid else 0.0
        valid = valid and run >= par[P_PERSIST]
        new[S_RUN + i] = run
        new[S_FXPREV + i] = fx
        mu = st[S_MU + i]
        seen = st[S_SEEN + i] != 0.0
        if valid:
            mu_new = mu + a * (raw - mu) if seen else raw
        else:
            mu_new = mu
        new[S_MU + i] = mu_new
        new[S_SEEN + i] = 1.0 if (seen or valid) else 0.0
        new[S_K + i] = K
        new[S_P + i] = P
        out[1 + 2 * i] = mu_new
        out[2 + 2 * i] = 1.0 if valid else 0.0
    new[S_HAST] = 1.0
    new[S_TPREV] = t
    new[S_HASFX] = 1.0
    new[S_HOLD] = hold_until


class FastFrictionState:
    """The kernel's flat state; views ``mu``, ``seen``, ``t_prev``, ``aux`` like FrictionState."""

    __slots__ = ("buf",)

    def __init__(self, buf):
        self.buf = buf

    @property
    def mu(self):
        return self.buf[S_MU:S_MU + 4].copy()

    @property
    def seen(self):
        return self.buf[S_SEEN:S_SEEN + 4] != 0.0

    @property
    def t_prev(self):
        return float(self.buf[S_TPREV]) if self.buf[S_HAST] else None

    @property
    def aux(self):
        return (self.buf[S_K:S_K + 4].copy(), self.buf[S_P:S_P + 4].copy())


def state_buffer_from(est: _FrictionEstimator, from_outputs: Mapping[str, float] | None = None) -> np.ndarray:
    """Kernel state equal to the reference ``initial_state(from_outputs)``."""
    s = _FrictionEstimator.initial_state(est, from_outputs)
    buf = np.zeros(NSTATE)
    buf[S_HOLD] = s.hold_until
    buf[S_MU:S_MU + 4] = s.mu
    buf[S_SEEN:S_SEEN + 4] = s.seen
    if s.aux:
        buf[S_K:S_K + 4] = s.aux[0]
        buf[S_P:S_P + 4] = s.aux[1]
    return buf


def ray_table_arrays(est: _FrictionEstimator):
    return np.ascontiguousarray(est.rays._k, dtype=float), np.ascontiguousarray(est.rays._logu, dtype=float)


class _NumbaFriction:
    def _setup(self):
        self._par = pack_params(self)
        self._tk, self._tl = ray_table_arrays(self)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> FastFrictionState:
        return FastFrictionState(state_buffer_from(self, from_outputs))

    def step(self, state: FastFrictionState, msg: Mapping[str, float]):
        cov = msg.get("cov")
        var_vx = max(float(cov[0]), 0.0) if cov is not None and len(cov) == 9 else -1.0
        vals = [msg[k] for k in _IN_KEYS]
        vals.append(var_vx)
        inp = np.array(vals, dtype=float)
        new = np.empty(NSTATE)
        out = np.empty(NOUT)
        friction_step(self._par, self._tk, self._tl, state.buf, inp, new, out)
        return FastFrictionState(new), dict(zip(OUT_KEYS, out.tolist()))


class NumbaSimilarityPrincipleFriction(_NumbaFriction, SimilarityPrincipleFriction):
    """SimilarityPrincipleFriction with the numba kernel (same constructor and interface)."""

    def __init__(self, vehicle=None, config=None):
        SimilarityPrincipleFriction.__init__(self, vehicle, config)
        self._setup()


class NumbaSlipSlopeFriction(_NumbaFriction, SlipSlopeFriction):
    """SlipSlopeFriction with the numba kernel (same constructor and interface)."""

    def __init__(self, vehicle=None, config=None):
        SlipSlopeFriction.__init__(self, vehicle, config)
        self._setup()


NUMBA_FRICTION_ESTIMATORS = {"sp": NumbaSimilarityPrincipleFriction, "ss": NumbaSlipSlopeFriction}
