"""Square-root cubature Kalman filter, exactly as Table 2 of Chen et al. 2022 (after Arasaratnam and
Haykin 2009), as pure functions in the FilterPy manner: ``predict`` and ``update`` take the state and
its square-root factor and return new ones, nothing is mutated.

Shapes are validated: x (n,), S (n, n) lower triangular, S_Q (n, n), S_R (m, m), z (m,).
The models are vectorised over cubature points: ``f(X, u) -> X'`` and ``h(X, u) -> Z`` take an array
of points of shape (2n, n) and return (2n, n) and (2n, m).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.linalg import solve_triangular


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
    W = solve_triangular(S_Z, P_xz.T, lower=True)      # S_Z W = P_xz^T
    K = solve_triangular(S_Z.T, W, lower=False).T      # S_Z^T K^T = W
    x = x_pred + K @ (z - z_pred)                      # step 17
    S = tria(np.hstack([chi - K @ zeta, K @ S_R]))     # step 18
    return x, S, K, z_pred, S_Z
