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
For the Table 1 tire it is not (mu'_0(2) = 0.76 vs mu'_0(1) = 0.86), and the rule misestimates mu by 26 % at
mu = 0.2 and 10 % at mu = 0.5 at lambda = 0.9 (tests/test_mu_sp.py prints it). ``block3_rule = "curve"`` (default) inverts the
similarity relation mu'_utilize = mu mu'_0(lambda'/mu) on the baseline's descending branch beyond
lambda'/mu = 1, which is the same principle applied to the curve itself; ``"paper"`` keeps Eq. 50.

Block II. Eq. 45's line is a least-squares fit of the baseline between its peak and full sliding; where the
curve is not straight there, the line misreads mu. On the paper car's tire it is within 0.2 % of the curve;
on the SUV's fitted tire (a rounder peak) it is 6.6 % low at lambda'/mu = 0.1 and 5.7 % at 1, and under
ABS on 0.2 the SUV's front-left mu read 9 % high for seconds, outside its interval on 28 % of the samples.
``block2_rule = "curve"`` (default) uses the curve there too (the inversion then meets the curve where the
ray does, by the same ray table as block III); ``"paper"`` keeps Eq. 45 and 49.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.jit import njit
from services.common.tire import MagicFormulaTire, mu_x0

#: ``FrictionConfig.block2_rule`` and ``block3_rule`` codes in the parameter record (the index of the choice).
BLOCK2_CURVE, BLOCK2_PAPER = 0.0, 1.0
BLOCK3_CURVE, BLOCK3_PAPER = 0.0, 1.0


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
    peak_slip = tire.peak_slip()
    peak_mu = float(f(peak_slip))
    lam = np.linspace(peak_slip, 1.0, n_fit)
    k_lambda, b_lambda = np.polyfit(lam, f(lam), 1)
    g = lambda x: float(f(x)) - (k_lambda * x + b_lambda)
    if g(peak_slip) > 0:     # the line passes below the peak: it meets the rising branch before it
        lo, hi = 1e-6, peak_slip      # g(lo) < 0 < g(hi): bisection to the last bit (scipy costs a stage ~0.2 s of its start)
        for _ in range(64):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if g(mid) < 0 else (lo, mid)
        p_slip = 0.5 * (lo + hi)
    else:                    # the line passes above the peak: use the peak itself
        p_slip = peak_slip
    p_mu = float(k_lambda * p_slip + b_lambda)
    k_lambda2 = float(k_lambda + b_lambda)
    h = 1e-7
    return SimilarityBaseline(peak_slip=peak_slip, peak_mu=peak_mu, k_lambda=float(k_lambda),
                              b_lambda=float(b_lambda), p_slip=float(p_slip), p_mu=p_mu,
                              k_lambda1=p_mu / p_slip, k_lambda2=k_lambda2, k_mu=1.0 / k_lambda2,
                              initial_slope=float(f(h)) / h)


#: :meth:`RayTable.of`'s tables, by the tire's parameters, the most recently built last; at most
#: ``RAY_TABLES_MAX`` (~3.2 MB each) are kept, so a fleet process serving many vehicle files stays bounded.
_RAY_TABLES: dict = {}
RAY_TABLES_MAX = 8


class RayTable:
    """Inverse of the ray slope k(u) = mu'_0(u)/u along the whole baseline curve.

    k(u) decreases strictly in u > 0 (concave rising branch, then a falling branch), so the ray
    mu' = k lambda' (Eq. 49) meets the curve exactly once. The inverse is tabulated once at start-up
    on a log-spaced grid (relative interpolation error < 1e-8) so each sample costs one binary search
    (:func:`ray_slip`). ``slopes`` (increasing) and ``log_slips`` are the table.
    """

    def __init__(self, tire: MagicFormulaTire, u_min: float = 1e-6, u_max: float = 50.0, n: int = 200_001):
        u = np.geomspace(u_min, u_max, n)
        k = tire.mu_x0(u) / u
        if not np.all(np.diff(k) < 0):
            raise ValueError("baseline curve: mu'_0(u)/u is not strictly decreasing; the similarity rays are ambiguous")
        self.slopes = np.ascontiguousarray(k[::-1])
        self.log_slips = np.ascontiguousarray(np.log(u)[::-1])

    @classmethod
    def of(cls, tire: MagicFormulaTire) -> "RayTable":
        """The table of ``tire``, built once per tire parameters in a process (every friction estimator of
        a calibration or an evaluation would otherwise tabulate the same 200,001 points again); read-only.

        Parameters
        ----------
        tire : MagicFormulaTire

        Returns
        -------
        RayTable
        """
        table = _RAY_TABLES.get(tire.params)
        if table is None:
            table = cls(tire)
            table.slopes.flags.writeable = False
            table.log_slips.flags.writeable = False
            _RAY_TABLES[tire.params] = table
            while len(_RAY_TABLES) > RAY_TABLES_MAX:
                del _RAY_TABLES[next(iter(_RAY_TABLES))]
        return table

    def slip(self, k):
        """u with mu'_0(u)/u = k (clipped to the table's range), for arrays."""
        return np.exp(np.interp(k, self.slopes, self.log_slips))


@njit
def table_interp(x, xp, fp):
    """np.interp(x, xp, fp) for one x and increasing xp, as numpy computes it (binary search for the last
    xp[j] <= x, then slope (x - xp[j]) + fp[j]; clamped outside; nan passes)."""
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
def ray_slip(slopes, log_slips, k):
    """The slip u where the ray mu' = k lambda' meets the baseline curve (the :class:`RayTable` inverse)."""
    return math.exp(table_interp(k, slopes, log_slips))


@njit
def similarity_block(par, k):
    """The block of Fig. 4 that the ray of slope k falls in: 1 (linear, above l1), 2 (between l1 and l2),
    3 (beyond full sliding), or 0 when the ray is steeper than the baseline's initial slope (no intersection)."""
    if k >= par.initial_slope:
        return 0
    if k >= par.k_lambda1:
        return 1
    if k > par.k_lambda2:
        return 2
    return 3


@njit
def mu_from_point(par, slopes, log_slips, lam_eq, mu_util):
    """Eq. 48-50: mu_max of a measured point (lambda', mu'_utilize) and its block (nan in block 0).

    The ray k = mu'_utilize / lambda' (Eq. 48) meets the baseline in A (block I, the curve itself below P,
    Eq. 44 and 49) or B (block II: the fitted line, Eq. 45 and 49, with ``block2_rule = "paper"``, else the
    curve); mu_max = mu'_utilize / mu'_A or / mu'_B (Eq. 50). Block III: the paper's k_mu mu'_utilize (``block3_rule = "paper"``) or the similarity relation
    on the curve's descending branch (``"curve"``, the default; module docstring).
    """
    k = mu_util / max(lam_eq, 1e-9)
    block = similarity_block(par, k)
    if block == 0:
        return math.nan, block
    if block == 1:
        kc = min(max(k, par.k_lambda1), par.initial_slope)
        u = min(ray_slip(slopes, log_slips, kc), par.p_slip)
        return mu_util / (kc * u), block
    if block == 2:
        if par.block2_rule != BLOCK2_PAPER:
            return mu_util / mu_x0(par.tire, ray_slip(slopes, log_slips, k)), block
        kc = min(max(k, par.k_lambda2), par.k_lambda1)
        u = par.b_lambda / (kc - par.k_lambda)
        return mu_util / (kc * u), block
    if par.block3_rule == BLOCK3_PAPER:
        return par.k_mu * mu_util, block
    return mu_util / mu_x0(par.tire, ray_slip(slopes, log_slips, k)), block



@njit
def partitioned_baseline(par, x):
    """The partitioned baseline psi(x) of Fig. 4 at the normalised slip x = lambda' / mu (x >= 0): the curve
    mu'_0 in block I (x <= lambda'_P), in block II (up to full sliding, x = 1) the curve too
    (``block2_rule = "curve"``, the default) or the fitted line of Eq. 45 (``"paper"``), and
    beyond it the curve itself (``block3_rule = "curve"``) or the line's value at 1 (``"paper"``: Eq. 50's
    k_mu = 1 / psi(1)). mu psi(lambda'/mu) is the utilisation the similarity principle predicts on a road of
    peak friction mu; inverting it for one point is Eq. 48-50 (:func:`mu_from_point`)."""
    if x <= par.p_slip:
        return mu_x0(par.tire, x)
    if x <= 1.0:
        if par.block2_rule != BLOCK2_PAPER:
            return mu_x0(par.tire, x)
        return par.k_lambda * x + par.b_lambda
    if par.block3_rule == BLOCK3_PAPER:
        return par.k_lambda2
    return mu_x0(par.tire, x)
