"""Partitioned similarity principle (Section 4, Eq. 37-50): the baseline mu'-lambda' curve, its three
blocks and the inversion of a measured point (lambda', mu'_utilize) into mu_max.

The block constants are derived at start-up from the configured tire (so another tire gives other
constants); :func:`derive_baseline` documents each one:

* baseline curve (Eq. 44): mu'_0(lambda') = Y_0(lambda')/F_z of the longitudinal MF at mu_max,0 = 1;
* block-II line (Eq. 45): least-squares fit ``k_lambda lambda' + b_lambda`` of the baseline on
  [lambda'_peak, 1] (the paper "obtained [it] through the method of parameter fitting");
* peak point P (Sec. 4.3: "the intersection of the two lines in block I and block II"): where that line
  meets the rising branch of the baseline curve, so the partitioned baseline is continuous;
* k_lambda1 = mu'_P / lambda'_P (slope of l1, through the origin and P);
* k_lambda2 = k_lambda + b_lambda (slope of l2, through the origin and the line's value at lambda' = 1,
  full sliding);
* k_mu = mu_max,0 / mu'(1) = 1 / k_lambda2, the ratio of peak to sliding friction.

With the paper's numbers these relations hold exactly (0.9815/0.14 = 7.0107, -0.1403+1.0011 = 0.8608,
1/0.8608 = 1.1617), which is how we read the garbled text.

Block III. The paper's rule mu_max = k_mu mu'_utilize assumes the baseline is flat beyond lambda' = 1.
For the Table 1 tire it is not (mu'_0(2) = 0.76 vs mu'_0(1) = 0.86), and the rule misestimates mu by up to
~12 % at mu = 0.5 (tests/test_mu_sp.py prints it). ``block3_rule = "curve"`` (default) inverts the
similarity relation mu'_utilize = mu mu'_0(lambda'/mu) on the baseline's descending branch beyond
lambda'/mu = 1, which is the same principle applied to the curve itself; ``"paper"`` keeps Eq. 50.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from vdse.tire import MagicFormulaTire

_BISECT_ITERS = 60


@dataclass(frozen=True)
class SimilarityBaseline:
    peak_slip: float          # lambda' at the maximum of the baseline curve
    peak_mu: float            # its maximum mu'_0
    k_lambda: float           # block-II line slope (Eq. 45)
    b_lambda: float           # block-II line intercept
    p_slip: float             # peak point P
    p_mu: float
    k_lambda1: float          # slope of l1
    k_lambda2: float          # slope of l2
    k_mu: float               # peak / sliding friction ratio
    initial_slope: float      # d mu'_0 / d lambda' at 0 (a ray steeper than this meets no point)


def derive_baseline(tire: MagicFormulaTire, n_fit: int = 2001) -> SimilarityBaseline:
    f = tire.mu_x0
    res = minimize_scalar(lambda x: -float(f(x)), bounds=(1e-4, 1.0), method="bounded",
                          options={"xatol": 1e-10})
    peak_slip, peak_mu = float(res.x), float(f(res.x))
    lam = np.linspace(peak_slip, 1.0, n_fit)
    k_lambda, b_lambda = np.polyfit(lam, f(lam), 1)
    g = lambda x: float(f(x)) - (k_lambda * x + b_lambda)
    if g(peak_slip) > 0:     # the line passes below the peak: it meets the rising branch before it
        p_slip = brentq(g, 1e-6, peak_slip, xtol=1e-14)
    else:                    # the line passes above the peak: use the peak itself
        p_slip = peak_slip
    p_mu = float(k_lambda * p_slip + b_lambda)
    k_lambda2 = float(k_lambda + b_lambda)
    h = 1e-7
    return SimilarityBaseline(peak_slip=peak_slip, peak_mu=peak_mu, k_lambda=float(k_lambda),
                              b_lambda=float(b_lambda), p_slip=float(p_slip), p_mu=p_mu,
                              k_lambda1=p_mu / p_slip, k_lambda2=k_lambda2, k_mu=1.0 / k_lambda2,
                              initial_slope=float(f(h)) / h)


def _bisect(fun, lo, hi, iters=_BISECT_ITERS):
    """Vectorised bisection for a root of ``fun`` that is >0 at lo and <0 at hi (element-wise)."""
    lo = np.array(lo, dtype=float)
    hi = np.array(hi, dtype=float)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        pos = fun(mid) > 0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
    return 0.5 * (lo + hi)


def ray_intersection_block1(tire: MagicFormulaTire, base: SimilarityBaseline, k):
    """Intersection A of the ray mu' = k lambda' (Eq. 49) with the baseline curve in block I (Eq. 44).

    mu'_0(u)/u decreases on the rising branch, so for k in [k_lambda1, initial_slope) the root is unique.
    Returns (lambda'_A, mu'_A).
    """
    k = np.asarray(k, dtype=float)
    u = _bisect(lambda x: tire.mu_x0(x) - k * x, np.full(k.shape, 1e-9), np.full(k.shape, base.p_slip))
    return u, k * u


def ray_intersection_block2(base: SimilarityBaseline, k):
    """Intersection B of the ray mu' = k lambda' with the block-II line (Eq. 45, 49)."""
    u = base.b_lambda / (np.asarray(k, dtype=float) - base.k_lambda)
    return u, k * u


def block3_curve_mu(tire: MagicFormulaTire, lam_eq, mu_util, mu_hi=2.0):
    """Block III by the similarity relation itself: solve mu mu'_0(lambda'/mu) = mu'_util with lambda'/mu >= 1.

    g(mu) = mu mu'_0(lambda'/mu) increases with mu on that branch (mu'_0 decreasing beyond the peak).
    The search is over mu in [mu_lo, lambda'] (u = lambda'/mu in [1, lambda'/mu_lo]).
    """
    lam_eq = np.asarray(lam_eq, dtype=float)
    mu_util = np.asarray(mu_util, dtype=float)
    mu_lo = np.full(lam_eq.shape, 1e-3)
    mu_top = np.maximum(lam_eq, 2e-3)
    # root of mu_util - g(mu): positive at mu_lo (g small), negative at mu_top (g = lam_eq f(1) >= mu_util in block III)
    return _bisect(lambda m: mu_util - m * tire.mu_x0(lam_eq / m), mu_lo, mu_top)
