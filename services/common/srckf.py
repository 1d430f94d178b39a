"""Square-root cubature Kalman filter, exactly as Table 2 of Chen et al. 2022 (after Arasaratnam and
Haykin 2009), twice on purpose:

* :func:`predict` / :func:`update`: the library's public filter, generic over any models ``f`` and ``h``,
  pure functions in the FilterPy manner (take the state and its square-root factor, return new ones,
  nothing mutated), shapes validated: x (n,), S (n, n) lower triangular, S_Q (n, n), S_R (m, m), z (m,);
  ``f(X, u) -> X'`` and ``h(X, u) -> Z`` take the (2n, n) cubature points and return (2n, n), (2n, m).
  It is readable numpy with Tria by Householder QR, and it is the test oracle of the compiled filter.
* the compiled algebra of the same steps for small n and m (:func:`cubature_points_into`,
  :func:`tria_mgs`, :func:`time_update`, :func:`measurement_update`), model-free: the caller evaluates its
  model at the points. state_ckf's kernel is built from these; tests check them against the oracle step by
  step and both against the exact Kalman filter on a linear model (for which a correct CKF is exact).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .jit import njit


def unit_cubature_points(n: int) -> np.ndarray:
    """Eq. 19: xi_i = sqrt(n) [1]_i, the 2n columns of sqrt(n) [I, -I]; returned as rows, shape (2n, n)."""
    eye = np.eye(n)
    return np.sqrt(n) * np.vstack([eye, -eye])


def tria(A: np.ndarray) -> np.ndarray:
    """Tria(A) = C, lower triangular with C C^T = A A^T: the R factor of QR(A^T), transposed (Sec. 3.2).

    The diagonal is made non-negative, so the factor is unique (QR leaves the row signs of R free);
    this does not change C C^T.
    """
    R = np.linalg.qr(A.T, mode="r")
    n = A.shape[0]
    R = R[:n, :]
    signs = np.where(np.diag(R) < 0.0, -1.0, 1.0)
    return (R * signs[:, None]).T


def cubature_points(x: np.ndarray, S: np.ndarray, xi: np.ndarray | None = None) -> np.ndarray:
    """Table 2, steps 2 and 8: X_i = S xi_i + x, as rows (2n, n)."""
    if xi is None:
        xi = unit_cubature_points(x.shape[0])
    return x[None, :] + xi @ S.T


def _check(x, S, name_noise, S_noise, dim):
    x = np.asarray(x, dtype=float)
    S = np.asarray(S, dtype=float)
    n = x.shape[0]
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    if S.shape != (n, n):
        raise ValueError(f"S must be ({n}, {n}), got {S.shape}")
    S_noise = np.asarray(S_noise, dtype=float)
    if S_noise.shape != (dim, dim):
        raise ValueError(f"{name_noise} must be ({dim}, {dim}), got {S_noise.shape}")
    return x, S, S_noise


def predict(x, S, f: Callable, S_Q, u=None, xi=None):
    """Time update, Table 2 steps 2-7. Returns (x_pred, S_pred)."""
    x, S, S_Q = _check(x, S, "S_Q", S_Q, np.shape(x)[0])
    n = x.shape[0]
    X = cubature_points(x, S, xi)                      # step 2
    Xp = np.asarray(f(X, u), dtype=float)              # step 3
    if Xp.shape != X.shape:
        raise ValueError(f"f must return shape {X.shape}, got {Xp.shape}")
    x_pred = Xp.mean(axis=0)                           # step 4
    chi = (Xp - x_pred).T / np.sqrt(2 * n)             # step 5, (n, 2n)
    S_pred = tria(np.hstack([chi, S_Q]))               # steps 6-7
    return x_pred, S_pred


def update(x_pred, S_pred, z, h: Callable, S_R, u=None, xi=None):
    """Measurement update, Table 2 steps 8-18. Returns (x, S, K, z_pred, S_Z)."""
    z = np.asarray(z, dtype=float)
    m = z.shape[0]
    x_pred, S_pred, S_R = _check(x_pred, S_pred, "S_R", S_R, m)
    n = x_pred.shape[0]
    X = cubature_points(x_pred, S_pred, xi)            # step 8
    Z = np.asarray(h(X, u), dtype=float)               # step 9
    if Z.shape != (2 * n, m):
        raise ValueError(f"h must return shape {(2 * n, m)}, got {Z.shape}")
    z_pred = Z.mean(axis=0)                            # step 10
    zeta = (Z - z_pred).T / np.sqrt(2 * n)             # step 11, (m, 2n)
    S_Z = tria(np.hstack([zeta, S_R]))                 # steps 12-13
    chi = (X - x_pred).T / np.sqrt(2 * n)              # step 14
    P_xz = chi @ zeta.T                                # step 15
    # step 16: K = (P_xz / S_Z^T) / S_Z, i.e. K S_Z S_Z^T = P_xz, by two triangular solves
    from scipy.linalg import solve_triangular     # here: the stages import this module for its kernels only
    W = solve_triangular(S_Z, P_xz.T, lower=True)      # S_Z W = P_xz^T
    K = solve_triangular(S_Z.T, W, lower=False).T      # S_Z^T K^T = W
    x = x_pred + K @ (z - z_pred)                      # step 17
    S = tria(np.hstack([chi - K @ zeta, K @ S_R]))     # step 18
    return x, S, K, z_pred, S_Z


# ---------------------------------------------------------------------------------- compiled algebra
@njit
def tria_mgs(A, L):
    """Tria(A) (Sec. 3.2): L (n x n, lower, non-negative diagonal) with L L^T = A A^T, for A of shape (n, k),
    by modified Gram-Schmidt on the rows of A (the same unique factor as :func:`tria`). A is overwritten (its
    rows become the orthonormal basis)."""
    n, k = A.shape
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
def cubature_points_into(x, S, X):
    """Table 2, steps 2 and 8: X_i = x + sqrt(n) S e_i and X_{n+i} = x - sqrt(n) S e_i, as the rows of X (2n, n)."""
    n = x.shape[0]
    c = math.sqrt(n)
    for i in range(n):
        for j in range(n):
            cS = c * S[j, i]
            X[i, j] = x[j] + cS
            X[n + i, j] = x[j] - cS


@njit
def _mean_rows(P, m, out):
    """out[j] = mean over the rows of P[:, j] for j < m (summed in row order, then divided)."""
    r = P.shape[0]
    for j in range(m):
        acc = 0.0
        for p in range(r):
            acc += P[p, j]
        out[j] = acc / r


@njit
def time_update(Xp, sqrt_q, x, S):
    """Table 2, steps 4-7, from the propagated points Xp (2n, n) and the diagonal square root of Q (n,):
    x = mean of Xp, S = Tria([chi, S_Q]) with chi = (Xp - x)^T / sqrt(2n). Writes x (n,) and S (n, n)."""
    r, n = Xp.shape
    _mean_rows(Xp, n, x)
    A = np.zeros((n, r + n))
    w = math.sqrt(r)
    for j in range(n):
        for p in range(r):
            A[j, p] = (Xp[p, j] - x[j]) / w
        A[j, r + j] = sqrt_q[j]
    tria_mgs(A, S)


@njit
def normalized_innovation_squared(innovation, S_z):
    """NIS = nu^T (S_z S_z^T)^-1 nu = |S_z^-1 nu|^2, S_z lower triangular (forward substitution).

    Parameters
    ----------
    innovation : (m,) array
        z - z_pred.
    S_z : (m, m) array
        Lower-triangular square root of the innovation covariance (from :func:`measurement_update`).

    Returns
    -------
    float
    """
    m = innovation.shape[0]
    y = np.empty(m)
    acc2 = 0.0
    for i in range(m):
        acc = innovation[i]
        for j in range(i):
            acc -= S_z[i, j] * y[j]
        y[i] = acc / S_z[i, i]
        acc2 += y[i] * y[i]
    return acc2


@njit
def measurement_update(x, X, Z, z, sqrt_r, x_new, S_new, innovation, S_z):
    """Table 2, steps 10-18, from the cubature points X (2n, n) of the prior (x, S) and their predicted
    measurements Z (2n, m); sqrt_r (m,) the diagonal square root of R. Writes the posterior x_new (n,),
    S_new (n, n), the innovation z - z_pred (m,) and the innovation covariance's square root S_z (m, m)."""
    r, n = X.shape
    m = z.shape[0]
    w = math.sqrt(r)
    zp = np.empty(m)
    _mean_rows(Z, m, zp)                                     # step 10
    zeta = np.empty((m, r))
    A = np.zeros((m, r + m))
    for j in range(m):
        for p in range(r):
            zeta[j, p] = (Z[p, j] - zp[j]) / w                # step 11
            A[j, p] = zeta[j, p]
        A[j, r + j] = sqrt_r[j]
    tria_mgs(A, S_z)                                          # steps 12-13
    chi = np.empty((n, r))
    for j in range(n):
        for p in range(r):
            chi[j, p] = (X[p, j] - x[j]) / w                  # step 14
    Pxz = np.empty((n, m))                                    # step 15
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for p in range(r):
                acc += chi[i, p] * zeta[j, p]
            Pxz[i, j] = acc
    # step 16: K S_z S_z^T = P_xz, as S_z W = P_xz^T (forward) and S_z^T K^T = W (back substitution)
    W = np.empty((m, n))
    for i in range(m):
        for c in range(n):
            acc = Pxz[c, i]
            for j in range(i):
                acc -= S_z[i, j] * W[j, c]
            W[i, c] = acc / S_z[i, i]
    KT = np.empty((m, n))
    for i in range(m - 1, -1, -1):
        for c in range(n):
            acc = W[i, c]
            for j in range(i + 1, m):
                acc -= S_z[j, i] * KT[j, c]
            KT[i, c] = acc / S_z[i, i]
    for j in range(m):
        innovation[j] = z[j] - zp[j]
    for i in range(n):                                        # step 17
        acc = 0.0
        for j in range(m):
            acc += KT[j, i] * innovation[j]
        x_new[i] = x[i] + acc
    A2 = np.empty((n, r + m))                                 # step 18
    for i in range(n):
        for p in range(r):
            acc = 0.0
            for j in range(m):
                acc += KT[j, i] * zeta[j, p]
            A2[i, p] = chi[i, p] - acc
        for j in range(m):
            A2[i, r + j] = KT[j, i] * sqrt_r[j]
    tria_mgs(A2, S_new)
