"""Prototype of the proposed SRCKF optimisations, measured in-process (nothing in the package is edited).

    python bench/proto_fast_srckf.py [--runs 5] [--samples 1000] [--cpu 0]

It monkeypatches, inside this process only:

* ``services.state_ckf.srckf.predict/update`` by :func:`fast_predict` / :func:`fast_update` below: the same
  Table 2 steps, but cubature points by a column broadcast (xi is +-sqrt(n) I, so xi @ S.T = +-sqrt(n) S.T,
  bit-identical), mean by sum/2n (bit-identical to ndarray.mean), no re-validation of shapes, Tria by a
  pure-Python modified Gram-Schmidt on the n (= 3 or 4) rows of the compound matrix (the same lower
  factor as the sign-fixed R of QR(A^T), without np.linalg.qr/triu/where), and the gain by scalar
  forward/back substitution instead of two scipy ``solve_triangular`` calls;
* ``model``: ``VehicleModel._accelerations`` by :func:`lean_accelerations` (see its docstring);
* optionally (``services.common.tire.lateral_coefficients``) a one-entry memo keyed on the bytes of F_z: the state
  filter evaluates the lateral MF coefficients three times per sample for the same F_z(k) / F_z(k-1).

and reports us/sample of the full estimator with each patch, and the largest absolute and relative
difference of every estimate column (vx, vy, yaw_rate, beta, fx, fz, slip, alpha, mu, mu_valid) from the
unpatched estimator over the log.
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import math
import statistics
import sys
from operator import mul
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator_cost import sensor_rows, simulated_log, timed  # noqa: E402

import services.state_ckf.srckf as srckf  # noqa: E402
import services.common.tire as vtire  # noqa: E402
from vdse.estimator import Estimator  # noqa: E402
from services.common.logformat import ESTIMATES  # noqa: E402

_sqrt = math.sqrt


def tria_rows(rows):
    """Lower-triangular L with L L^T = A A^T for A given as a list of n row lists (modified Gram-Schmidt;
    non-negative diagonal, like srckf.tria)."""
    n = len(rows)
    L = [[0.0] * n for _ in range(n)]
    qs = []
    for i in range(n):
        v = rows[i]
        Li = L[i]
        for j in range(i):
            qj = qs[j]
            c = sum(map(mul, v, qj))
            Li[j] = c
            v = [a - c * b for a, b in zip(v, qj)]
        nrm = _sqrt(sum(map(mul, v, v)))
        Li[i] = nrm
        qs.append([a / nrm for a in v] if nrm > 0.0 else [0.0] * len(v))
    return L


def fast_tria(A):
    return np.array(tria_rows(A.tolist()))


def _cubature(x, S):
    c = _sqrt(x.shape[0])
    ST = c * S.T
    return np.concatenate((x + ST, x - ST))


def fast_predict(x, S, f, S_Q, u=None, xi=None):
    n = x.shape[0]
    X = _cubature(x, S)
    Xp = f(X, u)
    x_pred = Xp.sum(axis=0) / (2 * n)
    chi = (Xp - x_pred).T / _sqrt(2 * n)
    S_pred = np.array(tria_rows([a + b for a, b in zip(chi.tolist(), S_Q.tolist())]))
    return x_pred, S_pred


def fast_update(x_pred, S_pred, z, h, S_R, u=None, xi=None):
    n = x_pred.shape[0]
    X = _cubature(x_pred, S_pred)
    Z = h(X, u)
    m = Z.shape[1]
    z_pred = Z.sum(axis=0) / (2 * n)
    sq = _sqrt(2 * n)
    zeta = (Z - z_pred).T / sq
    zl = zeta.tolist()
    SR = S_R.tolist()
    SZ = tria_rows([a + b for a, b in zip(zl, SR)])
    chi = (X - x_pred).T / sq
    P = (chi @ zeta.T).tolist()                        # (n, m)
    K = []
    for p in P:                                        # K S_Z S_Z^T = P_xz, row by row
        w = [0.0] * m
        for i in range(m):
            Si = SZ[i]
            s = p[i]
            for j in range(i):
                s -= Si[j] * w[j]
            w[i] = s / Si[i]
        k = [0.0] * m
        for i in range(m - 1, -1, -1):
            s = w[i]
            for j in range(i + 1, m):
                s -= SZ[j][i] * k[j]
            k[i] = s / SZ[i][i]
        K.append(k)
    Ka = np.array(K)
    x = x_pred + Ka @ (z - z_pred)
    rows = [a + b for a, b in zip((chi - Ka @ zeta).tolist(), (Ka @ S_R).tolist())]
    S = np.array(tria_rows(rows))
    return x, S, Ka, z_pred, np.array(SZ)


_orig_latcoef = vtire.lateral_coefficients
_memo = {}


def memo_lateral_coefficients(b, fz_newton):
    fz = np.asarray(fz_newton, dtype=float)
    key = (id(b), fz.shape, fz.tobytes())
    c = _memo.get(key)
    if c is None:
        if len(_memo) > 4:
            _memo.clear()
        c = _memo[key] = _orig_latcoef(b, fz)
    return c


from services.state_ckf.model import VehicleModel  # noqa: E402
from services.common.vehicle import V_MIN  # noqa: E402

_FRONT4 = np.array([True, True, False, False])
_SIDE4 = np.array([1.0, -1.0, 1.0, -1.0])
_cache_u = {}


def _per_input(self, u):
    """Everything of _accelerations that depends on u only (steer, F_z, mu), once per ModelInputs."""
    key = id(u)
    hit = _cache_u.get(key)
    if hit is not None and hit[0] is u:
        return hit[1]
    p, tire = self.p, self.tire
    d = np.where(_FRONT4, u.steer, 0.0)
    c, s = np.cos(d), np.sin(d)
    fz = np.maximum(np.asarray(u.fz, dtype=float), 0.0)
    mu = np.maximum(u.mu, 1e-3)
    lc = _orig_latcoef(tire.params.b, fz)
    fx = u.fx
    const = (c, s, mu, lc.B, lc.C, lc.D, lc.E, fx * c, fx * s, np.asarray(u.omega) * p.wheel_radius)
    if len(_cache_u) > 8:
        _cache_u.clear()
    _cache_u[key] = (u, const)
    return const


def lean_accelerations(self, X, u):
    """Same operations in the same order as VehicleModel._accelerations (wheel_velocities, slip_ratio,
    slip_angles, MagicFormulaTire.lateral_force, body_forces, yaw_moment), minus: per-u constants computed
    once (cos/sin of the steer, F_z clamp, lateral MF coefficients, fx c, fx s, omega R), the unused
    lambda'/cos(eta) of theoretical_slip, np.broadcast_to, np.asarray/np.where on constants, and the
    second evaluation of the body-frame tire forces in yaw_moment."""
    p, tire = self.p, self.tire
    c, s, mu, B, C, D, E, fxc, fxs, wr = _per_input(self, u)
    vx = X[..., 0][..., None]
    vy = X[..., 1][..., None]
    r = X[..., 2][..., None]
    half = 0.5 * p.track
    xi = np.where(_FRONT4, p.lf, -p.lr)
    ux = vx - r * _SIDE4 * half
    uy = vy + r * xi
    v_xw, v_yw = ux * c + uy * s, -ux * s + uy * c
    den = np.maximum(np.maximum(wr, v_xw), V_MIN)
    slip = (wr - v_xw) / den
    alpha = np.arctan(v_yw / np.maximum(np.abs(v_xw), V_MIN))
    lam = np.abs(slip)
    ty = tire.theta * np.abs(np.tan(alpha))
    sv = np.sqrt(lam**2 + ty**2)
    alpha_eq = np.arctan(sv / ((1.0 + lam) * tire.theta))
    pos = sv > 1e-9
    sin_eta = np.where(pos, ty / np.where(pos, sv, 1.0), 0.0)
    bx = B * (alpha_eq / mu)
    fy = -np.sign(alpha) * (mu * (D * np.sin(C * np.arctan(bx - E * (bx - np.arctan(bx)))))) * sin_eta
    fbx = fxc - fy * s
    fby = fxs + fy * c
    yi = _SIDE4 * 0.5 * p.track
    mz = (xi * fby - yi * fbx).sum(axis=-1)
    return fbx.sum(axis=-1) / p.mass, fby.sum(axis=-1) / p.mass, mz / p.yaw_inertia, v_xw


PATCHES = {
    "model": [(VehicleModel, "_accelerations", lean_accelerations)],
    "srckf": [(srckf, "predict", fast_predict), (srckf, "update", fast_update)],
    "latcoef": [(vtire, "lateral_coefficients", memo_lateral_coefficients)],
}


def apply(names):
    saved = []
    for name in names:
        for mod, attr, new in PATCHES[name]:
            saved.append((mod, attr, getattr(mod, attr)))
            setattr(mod, attr, new)
    return saved


def restore(saved):
    for mod, attr, old in reversed(saved):
        setattr(mod, attr, old)


def run(rows):
    est = Estimator(state_filter="asrckf", mu_method="sp")
    return np.array([[r[c] for c in ESTIMATES] for r in map(est.step, rows)])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--cpu", type=int, default=0)
    a = ap.parse_args(argv)
    if a.cpu >= 0:
        os.sched_setaffinity(0, {a.cpu})
    rows = sensor_rows(simulated_log("serpentine"), a.samples)
    n = len(rows)
    ref = run(rows)
    est = Estimator(state_filter="asrckf", mu_method="sp")

    def full():
        est.reset()
        for s in rows:
            est.step(s)

    print(f"== prototype patches, {n} samples, median of {max(a.runs, 5)} passes ==")
    base = None
    for combo in ([], ["srckf"], ["latcoef"], ["model"], ["srckf", "model"]):
        saved = apply(combo)
        try:
            out = run(rows)
            full()
            t = statistics.median(timed(full, max(a.runs, 5))) / n * 1e6
        finally:
            restore(saved)
        base = base or t
        d = np.abs(out - ref)
        rel = d / np.maximum(np.abs(ref), 1e-300)
        rel[d == 0] = 0.0
        worst = ESTIMATES[int(np.argmax(d.max(axis=0)))]
        print(f"{'+'.join(combo) or 'baseline':<16} {t:8.1f} us/sample  {base / t:5.2f}x   "
              f"max|diff| {d.max():.2e} (col {worst}), max rel {rel.max():.2e}")


if __name__ == "__main__":
    main()
