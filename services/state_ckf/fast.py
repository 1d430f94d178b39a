"""Numba-compiled SRCKF / ASRCKF step: the numerics of :mod:`services.state_ckf.core` (``inputs_of`` with the
wheel-speed measurement z_4, ``_to_cg``, the mu floor, ``adaptive_noise``, ``outputs``), of
:mod:`services.state_ckf.model` (f, h), :mod:`services.state_ckf.srckf` (predict, update, tria),
:mod:`services.common.vehicle` and the lateral Magic Formula of :mod:`services.common.tire`, written as scalar loops.

Same results as the numpy reference up to rounding (transcendental functions, summation order, Tria by
modified Gram-Schmidt instead of Householder QR: the same unique lower factor with a non-negative
diagonal). One deliberate rounding-only shortcut: the model uses tan(alpha) = v_yw / max(|v_xw|, V_MIN)
exactly instead of tan(arctan(.)), and sign(alpha) = sign of that quotient.

``njit(cache=True, fastmath=False, error_model="numpy")`` (IEEE arithmetic; a division by zero gives inf/nan
as in numpy instead of raising); without numba the same kernels run as (slow) Python.

Layouts (flat float64 arrays, so one kernel also serves a batch of vehicles, see :mod:`vdse.batch`):

* parameters ``par`` (NPAR): :func:`pack_params`;
* state ``st`` (NSTATE): flags, t_prev, x, S (row-major), u(k-1) (steer, omega, fx, fz, mu), z(k-1)[:3];
* inputs ``inp`` (NIN): t, ax, ay, yaw_rate, steer, omega[4], fx[4], mu[4], has_mu;
* outputs ``out`` (NOUT): t, vx, vy, yaw_rate, beta, per wheel (fx, fy, fz, slip, alpha), cov[9].
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from services.common.params import GRAVITY, WHEELS, VehicleConfig

from .core import ASRCKFStateFilter, SRCKFStateFilter, StateFilterConfig

try:
    import numba as _numba

    def njit(fn=None, **kw):
        kw.setdefault("cache", True)
        kw.setdefault("fastmath", False)
        kw.setdefault("error_model", "numpy")   # x/0 gives inf/nan as in numpy (and no zero-division branches)
        if fn is None:
            return lambda f: _numba.njit(**kw)(f)
        return _numba.njit(**kw)(fn)
except ImportError:  # pragma: no cover - exercised only without numba
    _numba = None

    def njit(fn=None, **kw):
        return (lambda f: f) if fn is None else fn


def numba_available() -> bool:
    """True when the kernels are compiled by numba (else they run as plain Python)."""
    return _numba is not None


V_MIN = 0.5
G = GRAVITY

# ---------------------------------------------------------------- parameter layout
P_MASS, P_WMASS, P_LF, P_LR, P_TRACK, P_IZ, P_IW, P_H, P_RW, P_FROLL = range(10)
P_B = 10            # b0..b6
P_THETA = 17
P_C0 = 18
P_QFIX = 19
P_RFIX = 22
P_CQ = 25           # 9, row-major 3x3
P_DQ = 34
P_KAPPA = 37
P_RHO = 40
P_CR1, P_DR1, P_CR21, P_DR21, P_CR22, P_DR22, P_CR3, P_DR3 = range(43, 51)
P_QMIN = 51
P_QMAX = 54
P_RMIN = 57
P_RMAX = 60
P_ADAPT = 63
P_MU0 = 64
P_STD0 = 65
P_WSM = 68
P_WSTD, P_WGAIN, P_WGATE_U, P_WGATE_STD, P_MUFLOOR, P_MUMIN, P_MUMAX, P_WGATE_MU = range(69, 77)
P_LSV, P_LSQ = 77, 78       # low-speed process noise on v_X: speed, (m/s)^2 per step
P_RELAX = 79                # lateral relaxation length sigma_alpha [m] (0: off)
NPAR = 80

# state layout
S_HASX, S_HASU, S_HASZ, S_TPREV = 0, 1, 2, 3
S_X = 4
S_S = 7
S_USTEER = 16
S_UOMEGA = 17
S_UFX = 21
S_UFZ = 25
S_UMU = 29
S_Z = 33
S_UCOEF = 36        # lateral MF (B, C, D, E) per wheel of u(k-1), 16
S_UCS = 52          # cos, sin of u(k-1).steer
S_HASLAG = 54       # relaxed slip angles known
S_ALAG = 55         # relaxed slip angle per wheel [rad], 4
NSTATE = 59

# inputs layout
I_T, I_AX, I_AY, I_R, I_STEER = range(5)
I_OMEGA = 5
I_FX = 9
I_MU = 13
I_HASMU = 17
NIN = 18

NOUT = 5 + 20 + 9

_IN_KEYS = ("t", "ax", "ay", "yaw_rate", "steer", *(f"omega_{w}" for w in WHEELS), *(f"fx_{w}" for w in WHEELS))
_IN_KEYS_MU = _IN_KEYS + tuple(f"mu_{w}" for w in WHEELS)
_NO_MU = [1.0, 1.0, 1.0, 1.0, 0.0]
OUT_KEYS = ("t", "vx", "vy", "yaw_rate", "beta",
            *(f"{q}_{w}" for w in WHEELS for q in ("fx", "fy", "fz", "slip", "alpha")))


def pack_params(vehicle: VehicleConfig, config: StateFilterConfig, adaptive: bool, slip_stiffness: float) -> np.ndarray:
    """The float parameter vector of the kernel. ``adaptive``: Eq. 20-22 noise (ASRCKF with config.adaptive)."""
    p, t, c = vehicle.vehicle, vehicle.tire, config
    par = np.zeros(NPAR)
    par[:10] = (p.mass, p.wheel_mass, p.lf, p.lr, p.track, p.yaw_inertia, p.wheel_inertia, p.cg_height,
                p.wheel_radius, p.rolling_resistance)
    par[P_B:P_B + 7] = t.b
    par[P_THETA] = t.theta_x / t.theta_y
    par[P_C0] = slip_stiffness
    par[P_QFIX:P_QFIX + 3] = c.q_fixed
    par[P_RFIX:P_RFIX + 3] = c.r_fixed
    par[P_CQ:P_CQ + 9] = c.c_q
    par[P_DQ:P_DQ + 3] = c.d_q
    par[P_KAPPA:P_KAPPA + 3] = c.kappa
    par[P_RHO:P_RHO + 3] = c.rho
    par[P_CR1:P_DR3 + 1] = (c.c_r1, c.d_r1, c.c_r21, c.d_r21, c.c_r22, c.d_r22, c.c_r3, c.d_r3)
    par[P_QMIN:P_QMIN + 3] = c.q_min
    par[P_QMAX:P_QMAX + 3] = c.q_max
    par[P_RMIN:P_RMIN + 3] = c.r_min
    par[P_RMAX:P_RMAX + 3] = c.r_max
    par[P_ADAPT] = 1.0 if adaptive else 0.0
    par[P_MU0] = c.initial_mu
    par[P_STD0:P_STD0 + 3] = c.initial_std
    par[P_WSM] = 1.0 if c.wheel_speed_measurement else 0.0
    par[P_WSTD:P_MUMAX + 1] = (c.wheel_speed_std, c.wheel_slip_std_gain, c.wheel_gate_util, c.wheel_gate_std,
                               c.mu_floor_margin, c.mu_min, c.mu_max)
    par[P_WGATE_MU] = float(getattr(c, "wheel_gate_mu_floor", 0.0))
    par[P_LSV] = c.low_speed
    par[P_LSQ] = c.low_speed_q_vx
    par[P_RELAX] = c.lateral_relaxation
    return par


# ---------------------------------------------------------------- vehicle and tire (scalar)
@njit
def vertical_load(i, mass, wheel_mass, lf, lr, h, track, ax, ay):
    """Eq. 8 for wheel ``i`` (services.common.vehicle.vertical_loads), same operation order; shared by the kernels."""
    L = lf + lr
    ms = mass - 4.0 * wheel_mass
    front = i < 2
    l_other = lr if front else lf
    sign_x = -1.0 if front else 1.0
    side = 1.0 if i % 2 == 0 else -1.0
    static = wheel_mass * G + ms * G * l_other / (2.0 * L)
    long_t = sign_x * ms * ax * h / (2.0 * L)
    lat_t = -side * ms * ay * h * l_other / (track * L)
    return static + long_t + lat_t


@njit
def vertical_loads(par, ax, ay, fz):
    """Eq. 8 for the four wheels."""
    for i in range(4):
        fz[i] = vertical_load(i, par[P_MASS], par[P_WMASS], par[P_LF], par[P_LR], par[P_H], par[P_TRACK], ax, ay)


@njit
def lateral_coefficients(par, fz, coef):
    """Per wheel (B, C, D, E) of the lateral MF at max(fz, 0) (tire.lateral_force -> fy0_mag), coef (4, 4)."""
    b0 = par[P_B]
    for i in range(4):
        f = max(max(fz[i], 0.0), 1.0) / 1000.0
        D = par[P_B + 1] * (f * f) + par[P_B + 2] * f
        bcd = par[P_B + 3] * math.sin(2.0 * math.atan(f / par[P_B + 4]))
        coef[i, 0] = bcd / (b0 * D)
        coef[i, 1] = b0
        coef[i, 2] = D
        coef[i, 3] = par[P_B + 5] * f + par[P_B + 6]


@njit
def _sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x  # 0.0 (and nan) as np.sign


@njit(inline="always")
def lateral_force_q(theta, slip, q, coef, i, mu_s):
    """tire.lateral_force for one wheel with tan(alpha) = q (alpha = arctan q); mu_s = max(mu, 1e-3)."""
    lam = abs(slip)
    ty = theta * abs(q)
    s = math.sqrt(lam * lam + ty * ty)
    alpha_eq = math.atan(s / ((1.0 + lam) * theta))
    sin_eta = ty / s if s > 1e-9 else 0.0
    bx = coef[i, 0] * (alpha_eq / mu_s)
    y0 = coef[i, 2] * math.sin(coef[i, 1] * math.atan(bx - coef[i, 3] * (bx - math.atan(bx))))
    return -_sign(q) * (mu_s * y0) * sin_eta


@njit(inline="always")
def wheel_velocity(par, i, vx, vy, r, cs, sn):
    """Eq. 6 for wheel i at one state: (v_xw, v_yw) in the wheel frame (cs, sn: cos, sin of the steer,
    front wheels only)."""
    side = 1.0 if i % 2 == 0 else -1.0
    half = 0.5 * par[P_TRACK]
    ux = vx - r * side * half
    if i < 2:
        uy = vy + r * par[P_LF]
        return ux * cs + uy * sn, -ux * sn + uy * cs
    return ux, vy - r * par[P_LR]


@njit(inline="always")
def accelerations(par, vx, vy, r, cs, sn, omega, fx, coef, mu_s, vxw, wants_kin, slip_out, q_out, fy_out,
                  relax, alag, gain):
    """VehicleModel._accelerations at one point: returns (a_X, a_Y, r'); v_xw per wheel into ``vxw``; with
    ``wants_kin`` also slip ratio, tan(alpha) (kinematic) and F_y per wheel. With ``relax`` F_y is taken at
    the relaxed slip angle alag + gain (alpha - alag) of model.relaxed_slip_angle (Eq. R1)."""
    half = 0.5 * par[P_TRACK]
    Rw = par[P_RW]
    theta = par[P_THETA]
    FX = 0.0
    FY = 0.0
    MZ = 0.0
    for i in range(4):
        front = i < 2
        side = 1.0 if i % 2 == 0 else -1.0
        xi = par[P_LF] if front else -par[P_LR]
        v_xw, v_yw = wheel_velocity(par, i, vx, vy, r, cs, sn)
        if front:
            c, s = cs, sn
        else:
            c, s = 1.0, 0.0
        vxw[i] = v_xw
        wr = omega[i] * Rw
        den = max(max(wr, v_xw), V_MIN)
        slip = (wr - v_xw) / den
        q = v_yw / max(abs(v_xw), V_MIN)
        if relax:
            fy = lateral_force_q(theta, slip, math.tan(alag[i] + gain[i] * (math.atan(q) - alag[i])), coef, i,
                                 mu_s[i])
        else:
            fy = lateral_force_q(theta, slip, q, coef, i, mu_s[i])
        if wants_kin:
            slip_out[i] = slip
            q_out[i] = q
            fy_out[i] = fy
        if front:
            fbx = fx[i] * c - fy * s
            fby = fx[i] * s + fy * c
        else:
            fbx = fx[i]
            fby = fy
        FX += fbx
        FY += fby
        MZ += xi * fby - side * half * fbx
    return FX / par[P_MASS], FY / par[P_MASS], MZ / par[P_IZ]


@njit
def to_cg(par, v, steer, r, out):
    """core._to_cg for one point (front: (v - r lf s)/c + side, rear: v + side)."""
    to_cg_cs(par, v, math.cos(steer), math.sin(steer), r, out)


@njit
def to_cg_cs(par, v, c, s, r, out):
    """to_cg with c, s = cos, sin of the steer angle given."""
    for i in range(4):
        side = (1.0 if i % 2 == 0 else -1.0) * 0.5 * par[P_TRACK] * r
        if i < 2:
            out[i] = (v[i] - r * par[P_LF] * s) / c + side
        else:
            out[i] = v[i] + side


# ---------------------------------------------------------------- square-root filter pieces
@njit
def tria(A, n, k, L):
    """L (n x n, lower, non-negative diagonal) with L L^T = A[:n, :k] A[:n, :k]^T, by modified Gram-Schmidt on
    the rows of A. A is overwritten (its rows become the orthonormal basis)."""
    for i in range(n):
        for j in range(i):
            c = 0.0
            for m in range(k):
                c += A[i, m] * A[j, m]
            L[i, j] = c
            for m in range(k):
                A[i, m] -= c * A[j, m]
        nrm = 0.0
        for m in range(k):
            nrm += A[i, m] * A[i, m]
        nrm = math.sqrt(nrm)
        L[i, i] = nrm
        for j in range(i + 1, n):
            L[i, j] = 0.0
        if nrm > 0.0:
            for m in range(k):
                A[i, m] /= nrm
        else:
            for m in range(k):
                A[i, m] = 0.0


@njit
def noise_q(par, zq, mu_max, Q):
    if par[P_ADAPT] == 0.0:
        for i in range(3):
            Q[i] = par[P_QFIX + i]
        return
    a0, a1, a2 = abs(zq[0]), abs(zq[1]), abs(zq[2])
    for i in range(3):
        v = par[P_CQ + 3 * i] * a0 + par[P_CQ + 3 * i + 1] * a1 + par[P_CQ + 3 * i + 2] * a2
        v = (v + par[P_DQ + i]) / (par[P_KAPPA + i] * mu_max + par[P_RHO + i])
        Q[i] = min(max(v, par[P_QMIN + i]), par[P_QMAX + i])


@njit
def noise_r(par, zr, R):
    if par[P_ADAPT] == 0.0:
        for i in range(3):
            R[i] = par[P_RFIX + i]
        return
    ax, ay, r = abs(zr[0]), abs(zr[1]), abs(zr[2])
    R[0] = par[P_CR1] * (par[P_DR1] - ax)
    R[1] = par[P_CR21] * (par[P_DR21] - ay) + par[P_CR22] * (par[P_DR22] - r)
    R[2] = par[P_CR3] * (par[P_DR3] - r)
    for i in range(3):
        R[i] = min(max(R[i], par[P_RMIN + i]), par[P_RMAX + i])


# work buffer layout of ckf_step_wk (views carved out of one float array)
_W_SIZES = (("mu", 4), ("fz", 4), ("z", 4), ("lam", 4), ("vw", 4), ("v", 4), ("coef", 16), ("mu_s", 4),
            ("x", 3), ("S", 9), ("vxw", 4), ("kin1", 4), ("kin2", 4), ("kin3", 4), ("X", 18), ("Q", 3),
            ("pmu_s", 4), ("Xp", 18), ("A", 30), ("Rn", 4), ("Z", 24), ("vcg", 4), ("zp", 4), ("Au", 40),
            ("zeta", 24), ("SZ", 16), ("chi", 18), ("Pxz", 12), ("W", 12), ("KT", 12), ("innov", 4), ("xn", 3),
            ("A2", 30), ("Sn", 9), ("gain", 4), ("alag", 4))
_off = 0
W_OFF = {}
for _name, _n in _W_SIZES:
    W_OFF[_name] = _off
    _off += _n
NWORK = _off
(W_MU, W_FZ, W_Z, W_LAM, W_VW, W_V, W_COEF, W_MUS, W_X, W_S, W_VXW, W_K1, W_K2, W_K3, W_XX, W_Q, W_PMUS, W_XP,
 W_A, W_RN, W_ZZ, W_VCG, W_ZP, W_AU, W_ZETA, W_SZ, W_CHI, W_PXZ, W_WW, W_KT, W_INNOV, W_XN, W_A2, W_SN, W_GAIN,
 W_ALAG) = (
    W_OFF[k] for k, _ in _W_SIZES)


@njit
def ckf_step(par, st, inp, new, out):
    """One SRCKFStateFilter/ASRCKFStateFilter.step: state ``st`` -> ``new`` (may not alias), outputs -> ``out``."""
    ckf_step_wk(par, st, inp, new, out, np.empty(NWORK))


@njit
def ckf_step_wk(par, st, inp, new, out, wk):
    """ckf_step with a caller-provided work buffer ``wk`` (NWORK floats, contents irrelevant)."""
    SQ6 = math.sqrt(6.0)
    C3 = math.sqrt(3.0)
    t = inp[I_T]
    ax = inp[I_AX]
    ay = inp[I_AY]
    yr = inp[I_R]
    steer = inp[I_STEER]
    Rw = par[P_RW]
    omega = inp[I_OMEGA:I_OMEGA + 4]
    fx = inp[I_FX:I_FX + 4]
    # ---- inputs_of
    mu = wk[W_MU:W_MU + 4]
    floor = par[P_MUFLOOR] * math.hypot(ax, ay) / G
    for i in range(4):
        m = min(max(inp[I_MU + i], par[P_MUMIN]), par[P_MUMAX]) if inp[I_HASMU] != 0.0 else par[P_MU0]
        mu[i] = max(m, floor)
    fz = wk[W_FZ:W_FZ + 4]
    vertical_loads(par, ax, ay, fz)
    cs = math.cos(steer)
    sn = math.sin(steer)
    z = wk[W_Z:W_Z + 4]
    z[0] = ax
    z[1] = ay
    z[2] = yr
    m_z = 3
    w1 = -1
    w2 = -1
    r4 = 0.0
    if par[P_WSM] != 0.0:
        lam = wk[W_LAM:W_LAM + 4]
        vw = wk[W_VW:W_VW + 4]
        lam_max = 0.0
        for i in range(4):
            lam[i] = min(max(fx[i] / (par[P_C0] * max(fz[i], 1.0)), -0.05), 0.05)
            vw[i] = omega[i] * Rw / (1.0 + lam[i])
            lam_max = max(lam_max, abs(lam[i])) if i > 0 else abs(lam[i])
        v = wk[W_V:W_V + 4]
        to_cg_cs(par, vw, cs, sn, yr, v)
        for i in range(4):          # the wheels of rank 1 and 2 of np.argsort(v, kind="stable")
            rank = 0
            for j in range(4):
                if v[j] < v[i] or (v[j] == v[i] and j < i):
                    rank += 1
            if rank == 1:
                w1 = i
            elif rank == 2:
                w2 = i
        v4 = 0.5 * (v[w1] + v[w2])
        sd = par[P_WSTD] + par[P_WGAIN] * abs(v4) * lam_max + (v[w2] - v[w1])
        u1 = abs(fx[w1]) / (max(fz[w1], 1.0) * max(mu[w1], par[P_WGATE_MU]))
        u2 = abs(fx[w2]) / (max(fz[w2], 1.0) * max(mu[w2], par[P_WGATE_MU]))
        slow = par[P_LSV] > 0.0 and st[S_HASX] != 0.0 and abs(st[S_X]) < par[P_LSV]
        if max(u1, u2) > par[P_WGATE_U] and not slow:
            sd = max(sd, par[P_WGATE_STD])
        z[3] = v4
        m_z = 4
        r4 = sd * sd
    coef = wk[W_COEF:W_COEF + 16].reshape((4, 4))
    lateral_coefficients(par, fz, coef)
    mu_s = wk[W_MUS:W_MUS + 4]
    for i in range(4):
        mu_s[i] = max(mu[i], 1e-3)

    x = wk[W_X:W_X + 3]
    S = wk[W_S:W_S + 9].reshape((3, 3))
    vxw = wk[W_VXW:W_VXW + 4]
    kin1 = wk[W_K1:W_K1 + 4]
    kin2 = wk[W_K2:W_K2 + 4]
    kin3 = wk[W_K3:W_K3 + 4]
    X = wk[W_XX:W_XX + 18].reshape((6, 3))
    if st[S_HASX] == 0.0:
        x[0] = (omega[0] + omega[1] + omega[2] + omega[3]) / 4.0 * Rw
        x[1] = 0.0
        x[2] = yr
        for i in range(3):
            for j in range(3):
                S[i, j] = par[P_STD0 + i] if i == j else 0.0
    elif st[S_HASU] == 0.0:
        for i in range(3):
            x[i] = st[S_X + i]
            for j in range(3):
                S[i, j] = st[S_S + 3 * i + j]
    else:
        # ---- predict with u(k-1), dt = t - t_prev, Q(k-1)
        dt = t - st[S_TPREV]
        relax_p = st[S_HASLAG] != 0.0
        pmu = st[S_UMU:S_UMU + 4]
        Q = wk[W_Q:W_Q + 3]
        noise_q(par, st[S_Z:S_Z + 3], (pmu[0] + pmu[1] + pmu[2] + pmu[3]) / 4.0, Q)
        if par[P_LSV] > 0.0:
            Q[0] += par[P_LSQ] * max(0.0, 1.0 - abs(st[S_X]) / par[P_LSV])
        pcoef = st[S_UCOEF:S_UCOEF + 16].reshape((4, 4))
        pmu_s = wk[W_PMUS:W_PMUS + 4]
        for i in range(4):
            pmu_s[i] = max(pmu[i], 1e-3)
        pcs = st[S_UCS]
        psn = st[S_UCS + 1]
        pomega = st[S_UOMEGA:S_UOMEGA + 4]
        pfx = st[S_UFX:S_UFX + 4]
        xs = st[S_X:S_X + 3]
        for i in range(3):
            for j in range(3):
                cS = C3 * st[S_S + 3 * j + i]
                X[i, j] = xs[j] + cS
                X[3 + i, j] = xs[j] - cS
        Xp = wk[W_XP:W_XP + 18].reshape((6, 3))
        zero = wk[W_GAIN:W_GAIN + 4]        # predict: F_y at the relaxed slip angles of u(k-1) (gain 0)
        for i in range(4):
            zero[i] = 0.0
        for p in range(6):
            vx, vy, r = X[p, 0], X[p, 1], X[p, 2]
            a_x, a_y, rdot = accelerations(par, vx, vy, r, pcs, psn, pomega, pfx, pcoef, pmu_s, vxw, False,
                                           kin1, kin2, kin3, relax_p, st[S_ALAG:S_ALAG + 4], zero)
            Xp[p, 0] = vx + dt * (r * vy + a_x)
            Xp[p, 1] = vy + dt * (-r * vx + a_y)
            Xp[p, 2] = r + dt * rdot
        for j in range(3):
            acc = 0.0
            for p in range(6):
                acc += Xp[p, j]
            x[j] = acc / 6.0
        A = wk[W_A:W_A + 27].reshape((3, 9))
        for j in range(3):
            for p in range(6):
                A[j, p] = (Xp[p, j] - x[j]) / SQ6
            for q in range(3):
                A[j, 6 + q] = math.sqrt(Q[j]) if q == j else 0.0
        tria(A, 3, 9, S)

    # ---- update with z(k), u(k), R(k); relaxation gain from the predicted mean's wheel speeds
    gain = wk[W_GAIN:W_GAIN + 4]
    alag = wk[W_ALAG:W_ALAG + 4]
    relax = st[S_HASLAG] != 0.0        # set only with P_RELAX > 0, after a first update
    if relax:
        dtu = max(t - st[S_TPREV], 0.0)
        for i in range(4):
            vxw[i] = wheel_velocity(par, i, x[0], x[1], x[2], cs, sn)[0]
            alag[i] = st[S_ALAG + i]
            gain[i] = 1.0 - math.exp(-abs(vxw[i]) * dtu / par[P_RELAX])
    Rn = wk[W_RN:W_RN + 4]
    noise_r(par, z, Rn)
    Rn[3] = r4
    for i in range(3):
        for j in range(3):
            cS = C3 * S[j, i]
            X[i, j] = x[j] + cS
            X[3 + i, j] = x[j] - cS
    Z = wk[W_ZZ:W_ZZ + 24].reshape((6, 4))
    vcg = wk[W_VCG:W_VCG + 4]
    for p in range(6):
        a_x, a_y, _ = accelerations(par, X[p, 0], X[p, 1], X[p, 2], cs, sn, omega, fx, coef, mu_s, vxw, False,
                                    kin1, kin2, kin3, relax, alag, gain)
        Z[p, 0] = a_x
        Z[p, 1] = a_y
        Z[p, 2] = X[p, 2]
        if m_z == 4:
            to_cg_cs(par, vxw, cs, sn, yr, vcg)
            Z[p, 3] = (vcg[w1] + vcg[w2]) / 2.0
    zp = wk[W_ZP:W_ZP + 4]
    for j in range(m_z):
        acc = 0.0
        for p in range(6):
            acc += Z[p, j]
        zp[j] = acc / 6.0
    k = 6 + m_z
    A = wk[W_AU:W_AU + 4 * k].reshape((4, k))
    zeta = wk[W_ZETA:W_ZETA + 24].reshape((4, 6))
    sqR = wk[W_INNOV:W_INNOV + 4]
    for j in range(m_z):
        sqR[j] = math.sqrt(Rn[j])
    for j in range(m_z):
        for p in range(6):
            zeta[j, p] = (Z[p, j] - zp[j]) / SQ6
            A[j, p] = zeta[j, p]
        for q in range(m_z):
            A[j, 6 + q] = sqR[j] if q == j else 0.0
    SZ = wk[W_SZ:W_SZ + 16].reshape((4, 4))
    tria(A, m_z, k, SZ)
    chi = wk[W_CHI:W_CHI + 18].reshape((3, 6))
    for j in range(3):
        for p in range(6):
            chi[j, p] = (X[p, j] - x[j]) / SQ6
    Pxz = wk[W_PXZ:W_PXZ + 12].reshape((3, 4))
    for i in range(3):
        for j in range(m_z):
            acc = 0.0
            for p in range(6):
                acc += chi[i, p] * zeta[j, p]
            Pxz[i, j] = acc
    # K S_Z S_Z^T = P_xz: S_Z W = P_xz^T (forward), S_Z^T K^T = W (back)
    W = wk[W_WW:W_WW + 12].reshape((4, 3))
    for i in range(m_z):
        for c in range(3):
            acc = Pxz[c, i]
            for j in range(i):
                acc -= SZ[i, j] * W[j, c]
            W[i, c] = acc / SZ[i, i]
    KT = wk[W_KT:W_KT + 12].reshape((4, 3))
    for i in range(m_z - 1, -1, -1):
        for c in range(3):
            acc = W[i, c]
            for j in range(i + 1, m_z):
                acc -= SZ[j, i] * KT[j, c]
            KT[i, c] = acc / SZ[i, i]
    xn = wk[W_XN:W_XN + 3]
    for i in range(3):
        acc = 0.0
        for j in range(m_z):
            acc += KT[j, i] * (z[j] - zp[j])
        xn[i] = x[i] + acc
    A2 = wk[W_A2:W_A2 + 3 * k].reshape((3, k))
    for i in range(3):
        for p in range(6):
            acc = 0.0
            for j in range(m_z):
                acc += KT[j, i] * zeta[j, p]
            A2[i, p] = chi[i, p] - acc
        for j in range(m_z):
            A2[i, 6 + j] = KT[j, i] * sqR[j]
    Sn = wk[W_SN:W_SN + 9].reshape((3, 3))
    tria(A2, 3, k, Sn)

    # ---- new state
    new[S_HASX] = 1.0
    new[S_HASU] = 1.0
    new[S_HASZ] = 1.0
    new[S_TPREV] = t
    for i in range(3):
        new[S_X + i] = xn[i]
        for j in range(3):
            new[S_S + 3 * i + j] = Sn[i, j]
        new[S_Z + i] = z[i]
    new[S_USTEER] = steer
    new[S_UCS] = cs
    new[S_UCS + 1] = sn
    for i in range(4):
        new[S_UOMEGA + i] = omega[i]
        new[S_UFX + i] = fx[i]
        new[S_UFZ + i] = fz[i]
        new[S_UMU + i] = mu[i]
        for j in range(4):
            new[S_UCOEF + 4 * i + j] = coef[i, j]

    # ---- outputs (F_y at the new relaxed slip angles: alag + gain (alpha(x_n) - alag))
    accelerations(par, xn[0], xn[1], xn[2], cs, sn, omega, fx, coef, mu_s, vxw, True, kin1, kin2, kin3,
                  relax, alag, gain)
    if par[P_RELAX] > 0.0:
        new[S_HASLAG] = 1.0
        for i in range(4):
            a = math.atan(kin2[i])
            new[S_ALAG + i] = alag[i] + gain[i] * (a - alag[i]) if relax else a
    else:
        new[S_HASLAG] = 0.0
        for i in range(4):
            new[S_ALAG + i] = 0.0
    out[0] = t
    out[1] = xn[0]
    out[2] = xn[1]
    out[3] = xn[2]
    out[4] = math.atan2(xn[1], max(abs(xn[0]), 1e-3))
    for i in range(4):
        o = 5 + 5 * i
        out[o] = fx[i]
        out[o + 1] = kin3[i]
        out[o + 2] = fz[i]
        out[o + 3] = kin1[i]
        out[o + 4] = math.atan(kin2[i])
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for m in range(3):
                acc += Sn[i, m] * Sn[j, m]
            out[25 + 3 * i + j] = acc


# ---------------------------------------------------------------- Python interface
class FastCKFState:
    """The kernel's flat state; read-only views ``x``, ``S``, ``t_prev`` like StateFilterState."""

    __slots__ = ("buf",)

    def __init__(self, buf: np.ndarray):
        self.buf = buf

    @property
    def x(self):
        return self.buf[S_X:S_X + 3].copy() if self.buf[S_HASX] else None

    @property
    def S(self):
        return self.buf[S_S:S_S + 9].reshape(3, 3).copy() if self.buf[S_HASX] else None

    @property
    def t_prev(self):
        return None if not self.buf[S_HASX] else float(self.buf[S_TPREV])


def state_buffer_from(ref_filter: SRCKFStateFilter, from_outputs: Mapping[str, float] | None) -> np.ndarray:
    """Kernel state equal to ``ref_filter.initial_state(from_outputs)``."""
    buf = np.zeros(NSTATE)
    s = SRCKFStateFilter.initial_state(ref_filter, from_outputs)
    if s.x is not None:
        buf[S_HASX] = 1.0
        buf[S_X:S_X + 3] = s.x
        buf[S_S:S_S + 9] = np.asarray(s.S, dtype=float).ravel()
        buf[S_TPREV] = s.t_prev
    return buf


class _NumbaMixin:
    def _setup(self):
        adaptive = isinstance(self, ASRCKFStateFilter) and self.config.adaptive
        self._par = pack_params(self.vehicle, self.config, adaptive, self.slip_stiffness)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> FastCKFState:
        return FastCKFState(state_buffer_from(self, from_outputs))

    def step(self, state: FastCKFState, inputs: Mapping[str, float]):
        try:
            vals = [inputs[k] for k in _IN_KEYS_MU]
            vals.append(1.0)
        except KeyError:
            vals = [inputs[k] for k in _IN_KEYS]
            vals += _NO_MU
        inp = np.array(vals, dtype=float)
        new = np.empty(NSTATE)
        out = np.empty(NOUT)
        ckf_step(self._par, state.buf, inp, new, out)
        v = out.tolist()
        d = dict(zip(OUT_KEYS, v))
        d["cov"] = v[25:]
        return FastCKFState(new), d


class NumbaSRCKFStateFilter(_NumbaMixin, SRCKFStateFilter):
    """SRCKFStateFilter with the numba kernel (same constructor, initial_state/step/outputs interface)."""

    def __init__(self, vehicle=None, config=None):
        SRCKFStateFilter.__init__(self, vehicle, config)
        self._setup()


class NumbaASRCKFStateFilter(_NumbaMixin, ASRCKFStateFilter):
    """ASRCKFStateFilter with the numba kernel (same constructor, initial_state/step/outputs interface)."""

    def __init__(self, vehicle=None, config=None):
        ASRCKFStateFilter.__init__(self, vehicle, config)
        self._setup()


NUMBA_STATE_FILTERS = {"asrckf": NumbaASRCKFStateFilter, "srckf": NumbaSRCKFStateFilter}
