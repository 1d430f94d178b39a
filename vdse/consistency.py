"""Is the filter's covariance honest? NEES over runs, NIS per run, and error statistics beside the RMSE.

Definitions (Bar-Shalom, Li, Kirubarajan, "Estimation with Applications to Tracking and Navigation", 5.4):

- NEES of run r at sample k: ``eps_rk = e_rk^T P_rk^-1 e_rk`` with the estimation error ``e = x_hat - x_true``
  (n states) and the filter's covariance ``P``. For a consistent filter eps_rk ~ chi2(n). The average over
  R independent runs (noise seeds) ``ANEES_k = mean_r eps_rk`` has ``R ANEES_k ~ chi2(R n)``: its two-sided
  95 % interval is ``[chi2.ppf(0.025, R n) / R, chi2.ppf(0.975, R n) / R]``; a consistent filter has about
  95 % of its samples inside. The average over all samples and runs has ``N R mean ~ chi2(N R n)`` if the
  samples were independent (they are not quite: a filter's errors are correlated in time, so this
  interval is narrow; the per-sample share is the robust test).
- NIS of one run at sample k: ``nu_k^T S_k^-1 nu_k`` with the innovation ``nu`` (m measurements) and its
  predicted covariance ``S``; ~ chi2(m) per sample, the time average ``N mean ~ chi2(N m)`` for white
  innovations (that is what the test checks: the innovations of a consistent filter are white).
- Above the upper bound: the filter is overconfident (its covariance too small); below the lower bound:
  underconfident (too large).

All functions take numpy arrays, check shapes and values, and raise ValueError (naming what is wrong) on
bad input.
"""
from __future__ import annotations

import numpy as np
from scipy.special import gammaincinv

#: Two-sided probability of the bounds.
LEVEL = 0.95


def chi2_quantile(p, dof):
    """The chi-square distribution's p-quantile with ``dof`` degrees of freedom, 2 P^-1(dof / 2, p) (P the
    regularised lower incomplete gamma function): what ``scipy.stats.chi2.ppf`` computes, without the
    ~0.5 s that importing ``scipy.stats`` adds to every command that reports consistency.

    Parameters
    ----------
    p : float or array
        Probability in [0, 1].
    dof : float or array
        Degrees of freedom (> 0).

    Returns
    -------
    float or array
    """
    return 2.0 * gammaincinv(np.asarray(dof, dtype=float) / 2.0, p)


def _bounds(dof: float, scale: float, level: float = LEVEL) -> tuple[float, float]:
    a = (1.0 - level) / 2.0
    return float(chi2_quantile(a, dof) / scale), float(chi2_quantile(1.0 - a, dof) / scale)


def _quadratic(v: np.ndarray, c: np.ndarray, what: str) -> np.ndarray:
    """v^T C^-1 v for stacks of vectors ``v`` (..., n) and matrices ``c`` (..., n, n)."""
    if v.shape[-1:] * 2 != c.shape[-2:] or v.shape[:-1] != c.shape[:-2]:
        raise ValueError(f"{what}: vectors {v.shape} and covariances {c.shape} do not match "
                         f"(expected (..., n) and (..., n, n))")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(c))):
        raise ValueError(f"{what}: non-finite values")
    try:
        sol = np.linalg.solve(c, v[..., None])[..., 0]
    except np.linalg.LinAlgError:
        raise ValueError(f"{what}: a covariance is singular") from None
    q = np.einsum("...i,...i->...", v, sol)
    if np.any(q < 0):
        idx = np.unravel_index(int(np.argmin(q)), q.shape)
        raise ValueError(f"{what}: covariance at index {tuple(int(i) for i in idx)} is not positive definite")
    return q


def cov_from_rows(rows) -> np.ndarray:
    """The wire's ``cov`` field (row-major 3x3 as 9 floats, one row per sample) as (N, 3, 3) matrices.

    Parameters
    ----------
    rows : array_like, shape (N, 9) or (9,)

    Returns
    -------
    ndarray, shape (N, 3, 3)
    """
    a = np.asarray(rows, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 9:
        raise ValueError(f"cov rows: shape {a.shape}, expected (N, 9)")
    return a.reshape(-1, 3, 3)


def nees(errors, covariances, level: float = LEVEL) -> dict:
    """NEES of each sample averaged over runs (ANEES), with its chi-square bounds.

    Parameters
    ----------
    errors : array_like, shape (R, N, n) or (N, n)
        Estimate minus truth of R runs (e.g. noise seeds of one scenario) at N samples; (N, n) is one run.
    covariances : array_like, shape (R, N, n, n) or (N, n, n)
        The filter's covariance of each estimate.
    level : float
        Two-sided probability of the bounds (default 0.95).

    Returns
    -------
    dict
        ``per_sample``: ANEES at each sample (N,); ``bounds``: its (lo, hi) for R runs and n states;
        ``inside``: share of samples with ANEES inside the bounds; ``mean``: ANEES over all samples
        and runs; ``mean_bounds``: bounds of that mean if samples were independent; ``runs``, ``samples``,
        ``states``; ``verdict``: "consistent" / "overconfident" / "underconfident" from the mean and
        ``mean_bounds``.
    """
    e = np.asarray(errors, dtype=float)
    p = np.asarray(covariances, dtype=float)
    if e.ndim == 2:
        e, p = e[None], p[None]
    if e.ndim != 3 or p.ndim != 4:
        raise ValueError(f"nees: errors {np.shape(errors)} and covariances {np.shape(covariances)}: expected "
                         f"(R, N, n) and (R, N, n, n)")
    r, n_s, n = e.shape
    if r < 1 or n_s < 1 or n < 1:
        raise ValueError("nees: no samples")
    return anees_of_runs(_quadratic(e, p, "nees"), n, level)


def nis(innovations, innovation_covariances, level: float = LEVEL) -> dict:
    """NIS of one run: per sample, its time average and their chi-square bounds.

    Parameters
    ----------
    innovations : array_like, shape (N, m)
        Measurement minus predicted measurement.
    innovation_covariances : array_like, shape (N, m, m)
        The filter's predicted innovation covariance S.
    level : float
        Two-sided probability of the bounds (default 0.95).

    Returns
    -------
    dict
        ``per_sample`` (N,), ``bounds`` of one sample (chi2 with m dof), ``inside`` (share of samples
        inside them), ``mean`` (time average), ``mean_bounds`` (N m dof, over N), ``samples``,
        ``measurements``, ``verdict`` (from the mean and ``mean_bounds``).
    """
    v = np.asarray(innovations, dtype=float)
    s = np.asarray(innovation_covariances, dtype=float)
    if v.ndim != 2 or s.ndim != 3:
        raise ValueError(f"nis: innovations {v.shape} and covariances {s.shape}: expected (N, m) and (N, m, m)")
    n_s, m = v.shape
    if n_s < 1 or m < 1:
        raise ValueError("nis: no samples")
    eps = _quadratic(v, s, "nis")
    lo, hi = _bounds(m, 1.0, level)
    mean = float(eps.mean())
    mlo, mhi = _bounds(n_s * m, n_s, level)
    return {"per_sample": eps, "bounds": (lo, hi), "inside": float(np.mean((eps >= lo) & (eps <= hi))),
            "mean": mean, "mean_bounds": (mlo, mhi), "samples": n_s, "measurements": m,
            "verdict": _verdict(mean, mlo, mhi)}


def _verdict(mean: float, lo: float, hi: float) -> str:
    if mean > hi:
        return "overconfident"
    if mean < lo:
        return "underconfident"
    return "consistent"


def error_stats(estimate, truth) -> dict:
    """Absolute-error statistics of one signal beside its RMSE.

    Parameters
    ----------
    estimate, truth : array_like, shape (N,)
        Samples where both are finite count (others are ignored and counted in ``ignored``).

    Returns
    -------
    dict
        ``rmse``, ``mean`` (mean absolute error), ``median``, ``p95`` (95th percentile of the absolute
        error, linear interpolation), ``max``, ``bias`` (mean signed error), ``counted``, ``ignored``;
        the statistics are None when no sample counts.
    """
    x = np.asarray(estimate, dtype=float)
    y = np.asarray(truth, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"error_stats: estimate {x.shape} and truth {y.shape}: expected two (N,) arrays")
    ok = np.isfinite(x) & np.isfinite(y)
    e = x[ok] - y[ok]
    out = {"counted": int(ok.sum()), "ignored": int((~ok).sum())}
    if e.size == 0:
        return {"rmse": None, "mean": None, "median": None, "p95": None, "max": None, "bias": None, **out}
    a = np.abs(e)
    return {"rmse": float(np.sqrt(np.mean(e * e))), "mean": float(a.mean()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max()), "bias": float(e.mean()), **out}


def nis_of_values(values, dof, level: float = LEVEL) -> dict:
    """NIS of one run from the filter's own per-sample NIS values (the ``nis``, ``nis_dof`` estimate columns),
    whose number of measurements may change from sample to sample (the wheel-speed and standstill rows).

    Parameters
    ----------
    values : array_like, shape (N,)
        nu^T S^-1 nu of each update.
    dof : array_like, shape (N,)
        Its number of measurement rows.
    level : float
        Two-sided probability of the bounds (default 0.95).

    Returns
    -------
    dict
        ``inside`` (share of samples inside their own chi2(dof) bounds), ``mean_per_dof`` (sum of NIS over the
        sum of dof: 1 for a consistent filter), ``mean_bounds`` (of that ratio for white innovations),
        ``samples``, ``verdict``; finite samples with dof >= 1 count.
    """
    v = np.asarray(values, dtype=float)
    d = np.asarray(dof, dtype=float)
    if v.shape != d.shape or v.ndim != 1:
        raise ValueError(f"nis_of_values: values {v.shape} and dof {d.shape}: expected two (N,) arrays")
    ok = np.isfinite(v) & np.isfinite(d) & (d >= 1)
    v, d = v[ok], d[ok]
    if not v.size:
        return {"inside": None, "mean_per_dof": None, "mean_bounds": None, "samples": 0, "verdict": None}
    a = (1.0 - level) / 2.0
    lo, hi = chi2_quantile(a, d), chi2_quantile(1.0 - a, d)
    total = float(d.sum())
    mlo, mhi = _bounds(total, total, level)
    ratio = float(v.sum() / total)
    return {"inside": float(np.mean((v >= lo) & (v <= hi))), "mean_per_dof": ratio, "mean_bounds": (mlo, mhi),
            "samples": int(v.size), "verdict": _verdict(ratio, mlo, mhi)}


def anees_of_runs(eps_runs, states: int, level: float = LEVEL) -> dict:
    """ANEES over runs from each run's per-sample NEES (:func:`nees` of one run, ``per_sample``): the same
    statistic as :func:`nees` over all runs, for runs computed apart (e.g. in worker processes).

    Parameters
    ----------
    eps_runs : sequence of array_like, each shape (N,)
        Per-sample NEES of R runs of the same samples (runs of different length are cut to the shortest).
    states : int
        n, the state dimension.
    level : float

    Returns
    -------
    dict
        ``per_sample`` (N,), ``bounds``, ``inside``, ``mean``, ``mean_bounds``, ``runs``, ``samples``,
        ``verdict`` as :func:`nees`.
    """
    runs = [np.asarray(e, dtype=float) for e in eps_runs]
    if not runs:
        raise ValueError("anees_of_runs: no runs")
    n_s = min(len(e) for e in runs)
    if n_s < 1:
        raise ValueError("anees_of_runs: no samples")
    eps = np.stack([e[:n_s] for e in runs])
    r = eps.shape[0]
    per = eps.mean(axis=0)
    lo, hi = _bounds(r * states, r, level)
    mean = float(eps.mean())
    mlo, mhi = _bounds(r * n_s * states, r * n_s, level)
    return {"per_sample": per, "bounds": (lo, hi), "inside": float(np.mean((per >= lo) & (per <= hi))),
            "mean": mean, "mean_bounds": (mlo, mhi), "runs": r, "samples": n_s, "states": states,
            "verdict": _verdict(mean, mlo, mhi)}
