"""Accuracy metrics of an estimates table against a log's truth columns (written to metrics.json).

* state: RMSE over all samples of vx, vy [m/s] and yaw rate [rad/s]; sideslip beta [deg] over the samples
  where the car moves (true vx >= ``BETA_MIN_SPEED`` = 1 m/s: beta = atan(vy/vx) is undefined at standstill);
* mu, per wheel: relative errors |mu_est - mu_true| / mu_true over the samples flagged valid that lie
  more than ``settle`` (0.5 s) after the last change of the true mu under that wheel: max, 95th
  percentile and mean; coverage = fraction of *all* samples flagged valid. With no counted sample the
  error statistics are null;
* fx, per wheel: RMSE of the RLS force against the plant's tire force [N].
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from services.common.params import WHEELS

SETTLE_S = 0.5
BETA_MIN_SPEED = 1.0


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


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


def compute_metrics(est: Mapping[str, np.ndarray], log: Mapping[str, np.ndarray], settle: float = SETTLE_S) -> dict:
    n = min(len(est["t"]), len(log["t"]))
    e = {k: np.asarray(v, dtype=float)[:n] for k, v in est.items()}
    g = {k: np.asarray(v, dtype=float)[:n] for k, v in log.items()}
    out = {"samples": int(n), "state": {
        "vx_rmse": _rmse(e["vx"], g["true_vx"]),
        "vy_rmse": _rmse(e["vy"], g["true_vy"]),
        "yaw_rate_rmse": _rmse(e["yaw_rate"], g["true_yaw_rate"]),
        "beta_rmse_deg": _beta_rmse_deg(e, g),
    }, "mu": {}, "fx": {}}
    t = g["t"]
    for w in WHEELS:
        if f"true_mu_{w}" in g:
            valid = e[f"mu_valid_{w}"] > 0.5
            mask = valid & settled_mask(t, g[f"true_mu_{w}"], settle)
            rel = np.abs(e[f"mu_{w}"][mask] - g[f"true_mu_{w}"][mask]) / g[f"true_mu_{w}"][mask]
            out["mu"][w] = {
                "max_rel_err": float(rel.max()) if rel.size else None,
                "p95_rel_err": float(np.percentile(rel, 95)) if rel.size else None,
                "mean_rel_err": float(rel.mean()) if rel.size else None,
                "coverage": float(valid.mean()),
                "counted": int(rel.size),
            }
        if f"true_fx_{w}" in g:
            out["fx"][w] = {"rmse": _rmse(e[f"fx_{w}"], g[f"true_fx_{w}"])}
    return out
