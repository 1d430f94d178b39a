"""Prototype of the proposed SRCKF optimisations, measured in-process (nothing in the package is edited).

    /tmp/venv/bin/python bench/proto_fast_srckf.py [--runs 5] [--samples 1000] [--cpu 0]

It monkeypatches, inside this process only:

* ``services.state_ckf.srckf.predict/update`` by :func:`fast_predict` / :func:`fast_update` below: the same
  Table 2 steps, but cubature points by a column broadcast (xi is +-sqrt(n) I, so xi @ S.T = +-sqrt(n) S.T,
  bit-identical), mean by sum/2n (bit-identical to ndarray.mean), no re-validation of shapes, Tria by a
  pure-Python modified Gram-Schmidt on the n (= 3 or 4) rows of the compound matrix (the same lower
  factor as the sign-fixed R of QR(A^T), without np.linalg.qr/triu/where), and the gain by scalar
  forward/back substitution instead of two scipy ``solve_triangular`` calls;
* optionally (``vdse.tire.lateral_coefficients``) a one-entry memo keyed on the bytes of F_z: the state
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
import vdse.tire as vtire  # noqa: E402
from vdse.estimator import Estimator  # noqa: E402
from vdse.logformat import ESTIMATES  # noqa: E402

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


PATCHES = {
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
    for combo in ([], ["srckf"], ["latcoef"], ["srckf", "latcoef"]):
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
