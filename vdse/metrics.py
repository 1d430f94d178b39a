"""Accuracy metrics of an estimates table against a log's truth columns (written to metrics.json).

* state: RMSE over all samples of vx, vy [m/s] and yaw rate [rad/s]; sideslip beta [deg] over the samples
  where the car moves (true vx >= ``BETA_MIN_SPEED`` = 1 m/s: beta = atan(vy/vx) is undefined at standstill);
* mu, per wheel, over the samples that lie more than ``settle`` (0.5 s) after the last change of the true mu
  under that wheel and where the car moves (true vx >= ``MU_MIN_SPEED``):

  - ``interval_coverage``: the share whose true mu lies in [mu_lo, mu_hi] (the interval is a 90 % one);
  - ``width``: the mean relative width (mu_hi - mu_lo) / mu_true, and ``width_observable`` on the
    observable samples;
  - ``observable``: the share of *observable* samples: those where the similarity principle fed the
    plant's truth (true slip, slip angle, F_x, F_z; Eq. 46-50, no rule) is within 3 % of the true mu
    (:func:`observable_mask`): what any estimator built on the similarity relation could see;
  - ``recall``: the share of observable samples that are valid and within 5 %; ``precision``: the share of
    valid samples within 5 %, and ``valid_max_err``, the largest error of a valid sample;
  - ``detection``: per change of the true mu under the wheel, the time from the wheel's arrival on the new
    surface to the first sample whose interval excludes the old mu, and whether the wheel carried more
    than half of the new mu within 0.1 s of arriving (the target counts those);
  - for comparison with the paper: ``max_rel_err``, ``p95_rel_err``, ``mean_rel_err`` of the valid samples
    and ``coverage`` = fraction of all samples flagged valid (null statistics without a counted sample);
* fx, per wheel: RMSE of the RLS force against the plant's tire force [N];
* errors: per state, RMSE, mean, median, p95 and max absolute error and the bias (:func:`vdse.consistency.error_stats`);
* consistency: the NEES of [v_X, v_Y, r] with the filter's full covariance over the run (time average, its
  chi-square 95 % bounds, the share of samples inside their own bounds) and the NIS of its innovations
  (:mod:`vdse.consistency`); `vdse evaluate` also averages the NEES over the noise seeds.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from services.common.params import WHEELS

from .consistency import anees_of_runs, error_stats, nis_of_values

SETTLE_S = 0.5
BETA_MIN_SPEED = 1.0
#: Friction metrics count samples from this true speed [m/s] (below it the friction stage claims nothing).
MU_MIN_SPEED = 3.0
#: A sample is observable when SP on the truth is within this; valid estimates are judged within MU_TOL.
OBSERVABLE_TOL = 0.03
MU_TOL = 0.05
#: A wheel "carries more than half of the new mu" when its true use exceeds this share within
#: DETECT_WINDOW s of arriving on the new surface.
DETECT_USE = 0.5
DETECT_WINDOW = 0.1


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def state_nees(est: Mapping[str, np.ndarray], log: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """Per-sample NEES of [v_X, v_Y, r] with the filter's full covariance (estimates' std and off-diagonal
    columns), or None when the estimates carry no covariance.

    Parameters
    ----------
    est, log : mappings of str to (n,) arrays

    Returns
    -------
    (n,) array or None
    """
    from .consistency import _quadratic

    need = ("vx_std", "vy_std", "yaw_rate_std", "cov_vx_vy", "cov_vx_yaw_rate", "cov_vy_yaw_rate")
    if not all(c in est for c in need):
        return None
    n = min(len(est["t"]), len(log["t"]))
    e = np.stack([np.asarray(est[c][:n], float) - np.asarray(log[f"true_{c}"][:n], float)
                  for c in ("vx", "vy", "yaw_rate")], axis=-1)
    sd = [np.asarray(est[c][:n], float) for c in need[:3]]
    p = np.empty((n, 3, 3))
    for i in range(3):
        p[:, i, i] = sd[i] ** 2
    for (i, j), c in (((0, 1), "cov_vx_vy"), ((0, 2), "cov_vx_yaw_rate"), ((1, 2), "cov_vy_yaw_rate")):
        p[:, i, j] = p[:, j, i] = np.asarray(est[c][:n], float)
    ok = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(p), axis=(1, 2))
    out = np.full(n, np.nan)
    if ok.any():
        out[ok] = _quadratic(e[ok], p[ok], "state NEES")
    return out


def _beta_rmse_deg(e, g) -> float:
    moving = np.abs(g["true_vx"]) >= BETA_MIN_SPEED
    if not moving.any():
        return float("nan")
    return float(np.degrees(_rmse(e["beta"][moving], g["true_beta"][moving])))


def settled_mask(t: np.ndarray, mu_true: np.ndarray, settle: float = SETTLE_S) -> np.ndarray:
    """True where more than ``settle`` seconds have passed since the last change of ``mu_true``."""
    change_t = np.full(len(t), -np.inf)
    last = -np.inf
    for k in range(1, len(t)):
        if mu_true[k] != mu_true[k - 1]:
            last = t[k]
        change_t[k] = last
    return (t - change_t) > settle


def observable_mask(log: Mapping[str, np.ndarray], vehicle=None) -> dict[str, np.ndarray]:
    """Per wheel: True where the similarity principle fed the plant's truth (true slip, slip angle, F_x and
    F_z; Eq. 46-50 without any validity rule) gives the true mu within ``OBSERVABLE_TOL``.

    Parameters
    ----------
    log : mapping of str to arrays
        A simulated log with the ``true_*`` columns.
    vehicle : VehicleConfig, optional
        The estimator's car (its tire gives the similarity curve); default the paper car.

    Returns
    -------
    dict of wheel to bool array
    """
    from services.mu_sp.core import SimilarityPrincipleFriction

    sp = SimilarityPrincipleFriction(vehicle)
    out = {}
    for w in WHEELS:
        slip, alpha = np.asarray(log[f"true_slip_{w}"]), np.asarray(log[f"true_alpha_{w}"])
        fx, fz = np.asarray(log[f"true_fx_{w}"]), np.asarray(log[f"true_fz_{w}"])
        lam_eq = sp.tire.equivalent_slip(slip, alpha)
        util = sp.tire.equivalent_utilization(slip, alpha, fx, fz)
        mu, _ = sp.mu_from_point(lam_eq, util)
        err = np.abs(np.asarray(mu) / np.asarray(log[f"true_mu_{w}"]) - 1.0)
        out[w] = np.isfinite(err) & (err <= OBSERVABLE_TOL) & (np.sign(fx) == np.sign(slip))
    return out


def detection_events(t, mu_true, lo, hi, use):
    """Each change of the true mu: (time of the change, delay until the interval first excludes the old mu
    (None when it never does before the next change), whether the wheel carried more than DETECT_USE of the
    new mu within DETECT_WINDOW of arriving)."""
    change = np.nonzero(np.diff(mu_true) != 0)[0] + 1
    bounds = list(change) + [len(t)]
    events = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        old = mu_true[a - 1]
        excluded = (old < lo[a:b]) | (old > hi[a:b])
        k = int(np.argmax(excluded)) if excluded.any() else None
        near = (t[a:b] - t[a]) <= DETECT_WINDOW
        excited = bool(np.any(use[a:b][near] > DETECT_USE))
        events.append({"t": float(t[a]), "from": float(old), "to": float(mu_true[a]),
                       "delay": None if k is None else float(t[a + k] - t[a]), "excited": excited})
    return events


def compute_metrics(est: Mapping[str, np.ndarray], log: Mapping[str, np.ndarray], settle: float = SETTLE_S,
                    observable: Mapping[str, np.ndarray] | None = None) -> dict:
    """The metrics of the module docstring.

    Parameters
    ----------
    est : mapping of str to arrays
        The estimates.csv columns.
    log : mapping of str to arrays
        The log with its truth columns.
    settle : float
        Friction samples count this long after a change of the true mu [s].
    observable : mapping of wheel to bool array, optional
        From :func:`observable_mask`; without it the observability statistics are null.

    Returns
    -------
    dict
        ``state``, ``mu`` (per wheel) and ``fx`` (per wheel).
    """
    n = min(len(est["t"]), len(log["t"]))
    e = {k: np.asarray(v, dtype=float)[:n] for k, v in est.items()}
    g = {k: np.asarray(v, dtype=float)[:n] for k, v in log.items()}
    out = {"samples": int(n), "state": {
        "vx_rmse": _rmse(e["vx"], g["true_vx"]),
        "vy_rmse": _rmse(e["vy"], g["true_vy"]),
        "yaw_rate_rmse": _rmse(e["yaw_rate"], g["true_yaw_rate"]),
        "beta_rmse_deg": _beta_rmse_deg(e, g),
    }, "errors": {}, "mu": {}, "fx": {}}
    moving = np.abs(g["true_vx"]) >= BETA_MIN_SPEED
    for c, tc, k, mask in (("vx", "true_vx", 1.0, None), ("vy", "true_vy", 1.0, None),
                           ("yaw_rate", "true_yaw_rate", 1.0, None), ("beta", "true_beta", 180.0 / np.pi, moving)):
        a, b = k * e[c], k * g[tc]
        out["errors"][c] = error_stats(a if mask is None else a[mask], b if mask is None else b[mask])
    eps = state_nees(e, g)
    out["consistency"] = {}
    if eps is not None and np.isfinite(eps).any():
        one = anees_of_runs([eps[np.isfinite(eps)]], 3)
        out["consistency"]["nees"] = {k: one[k] for k in ("mean", "mean_bounds", "inside", "verdict")}
    if "nis" in e and "nis_dof" in e:
        out["consistency"]["nis"] = nis_of_values(e["nis"], e["nis_dof"])
    t = g["t"]
    for w in WHEELS:
        if f"true_mu_{w}" in g:
            mu_t = g[f"true_mu_{w}"]
            valid = e[f"mu_valid_{w}"] > 0.5
            counted = settled_mask(t, mu_t, settle) & (np.abs(g["true_vx"]) >= MU_MIN_SPEED)
            mask = valid & counted
            rel_all = np.abs(e[f"mu_{w}"] - mu_t) / mu_t
            rel = rel_all[mask]
            d = {"max_rel_err": float(rel.max()) if rel.size else None,
                 "p95_rel_err": float(np.percentile(rel, 95)) if rel.size else None,
                 "mean_rel_err": float(rel.mean()) if rel.size else None,
                 "coverage": float(valid.mean()),
                 "counted": int(rel.size)}
            if f"mu_lo_{w}" in e:
                lo, hi = e[f"mu_lo_{w}"], e[f"mu_hi_{w}"]
                inside = (lo <= mu_t) & (mu_t <= hi)
                width = (hi - lo) / mu_t
                good = rel_all <= MU_TOL
                d["samples"] = int(counted.sum())
                d["interval_coverage"] = float(inside[counted].mean()) if counted.any() else None
                d["width"] = float(width[counted].mean()) if counted.any() else None
                d["valid_share"] = float(valid[counted].mean()) if counted.any() else None
                d["precision"] = float(good[mask].mean()) if mask.any() else None
                d["valid_max_err"] = float(rel_all[mask].max()) if mask.any() else None
                if observable is not None:
                    obs = observable[w][:n] & counted
                    d["observable"] = float(obs.sum() / max(counted.sum(), 1))
                    d["recall"] = float((valid & good)[obs].mean()) if obs.any() else None
                    d["width_observable"] = float(width[obs].mean()) if obs.any() else None
                if all(f"true_{q}_{w}" in g for q in ("fx", "fy", "fz")):
                    with np.errstate(invalid="ignore", divide="ignore"):   # a lost sample's row is NaN: not
                        use = np.hypot(g[f"true_fx_{w}"], g[f"true_fy_{w}"]) / (mu_t * g[f"true_fz_{w}"])  # excited
                    d["detection"] = detection_events(t, mu_t, lo, hi, use)
            out["mu"][w] = d
        if f"true_fx_{w}" in g:
            out["fx"][w] = {"rmse": _rmse(e[f"fx_{w}"], g[f"true_fx_{w}"])}
    return out
