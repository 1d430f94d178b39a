"""What the similarity principle could reach with perfect inputs: SP fed the plant's truth.

    python bench/mu_oracle.py [--scenarios clothoid_split_mu,serpentine,split_accel_brake] [--seed 0] [--tol 0.03]

Replays each scenario's simulator truth (``true_vx``, ``true_slip_*``, ``true_alpha_*``, ``true_fx_*``,
``true_fz_*``; no sensor noise, no RLS, no state filter, no lag) through ``SimilarityPrincipleFriction``
(services/mu_sp/core.py) with the shipped ``[friction]`` rules, and prints per wheel:

* ``use>0.5``: share of samples whose true friction use sqrt(F_x^2 + F_y^2) / (mu F_z) exceeds 0.5;
* ``raw ok``: share of all samples whose raw SP estimate (Eq. 46-50, no validity rule) is within ``--tol``
  of the true mu. No validity rule can flag more samples than this without flagging wrong ones, so it
  bounds the coverage any SP-based rule could reach at that accuracy (``mu_coverage``, `vdse evaluate`);
* ``flagged``: share flagged valid by the shipped rules on truth, and the p95 / max relative error of those;
* ``all p95``: the p95 relative error if every sample were flagged (the raw estimate through the stage's
  low-pass filter ``tau``, the last value held where Eq. 48-50 have no intersection): coverage 100 %, at
  this accuracy;
* ``sens p50``: median over samples with use > 0.05 of |d ln F / d ln mu| at the true slip (the
  similarity curve's sensitivity to mu; Eq. 37-39 scaling): a 1 % force error is a 1/sens % mu error.

The estimator's own inputs are worse than these (RLS lag, v_X error, noise), so its figures lie below.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.mu_sp import core as mc  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from services.common.params import WHEELS, load_vehicle  # noqa: E402


def truth_messages(log):
    """State messages of mu_sp's input schema built from the simulator's truth (cov: a certain v_X)."""
    n = len(log["t"])
    for i in range(n):
        m = {"t": float(log["t"][i]), "vx": float(log["true_vx"][i]), "cov": [1e-8, 0, 0, 0, 1e-8, 0, 0, 0, 1e-8]}
        for w in WHEELS:
            for name in ("slip", "alpha", "fx", "fz"):
                m[f"{name}_{w}"] = float(log[f"true_{name}_{w}"][i])
        yield m


def sensitivity(tire, slip, alpha, mu):
    """|d ln F / d ln mu| of the similarity-scaled combined force at fixed (slip, alpha), by a 1 % step.
    F(mu) = mu F_z mu'_0(lambda' / mu) (Eq. 37-39 with the cornering stiffness unchanged by mu)."""
    _, lam_eq, _, _, _ = tire.theoretical_slip(slip, alpha)
    y = lambda m: m * tire.mu_x0(np.asarray(lam_eq) / m)   # noqa: E731
    f0, f1 = y(mu), y(mu * 1.01)
    return np.abs(np.log(np.maximum(f1, 1e-12) / np.maximum(f0, 1e-12))) / np.log(1.01)


def all_flagged(raw, t, tau):
    """The stage's low-pass of the raw estimate (services/mu_sp/core.py step) as if every sample were valid;
    NaN raw values (no intersection) hold the last output; NaN until the first finite raw value."""
    out = np.full(len(raw), np.nan)
    y = np.nan
    for i in range(len(raw)):
        if np.isfinite(raw[i]):
            dt = t[i] - t[i - 1] if i else 0.0
            y = raw[i] if not np.isfinite(y) else y + dt / (tau + dt) * (raw[i] - y) if tau > 0 else raw[i]
        out[i] = y
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="clothoid_split_mu,serpentine,split_accel_brake")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tol", type=float, default=0.03, help="relative accuracy a counted sample must have")
    a = ap.parse_args(argv)
    est = mc.make_friction_estimator("sp", load_vehicle())
    print(f"== vdse bench: mu_oracle (SP on the plant's truth; accuracy {100 * a.tol:g} %)")
    print(f"{'scenario':<20}{'wheel':>6}{'use>0.5':>9}{'raw ok':>8}{'flagged':>9}{'p95':>8}{'max':>8}{'all p95':>9}{'sens p50':>10}")
    for name in a.scenarios.split(","):
        log = ev.simulate_cached(name, seed=a.seed)
        state = est.initial_state()
        raw = np.empty((len(log["t"]), 4))
        flag = np.empty_like(raw)
        mu_out = np.empty_like(raw)
        for i, m in enumerate(truth_messages(log)):
            raw[i], _, _, _ = est.rules(state, m)
            state, out = est.step(state, m)
            flag[i] = [out[f"mu_valid_{w}"] for w in WHEELS]
            mu_out[i] = [out[f"mu_{w}"] for w in WHEELS]
        for j, w in enumerate(WHEELS):
            mu = log[f"true_mu_{w}"]
            use = np.hypot(log[f"true_fx_{w}"], log[f"true_fy_{w}"]) / (mu * log[f"true_fz_{w}"])
            err_raw = np.abs(raw[:, j] / mu - 1.0)
            ok = np.isfinite(err_raw) & (err_raw <= a.tol)
            f = flag[:, j] > 0.5
            err = np.abs(mu_out[f, j] / mu[f] - 1.0)
            lp = all_flagged(raw[:, j], log["t"], est.config.tau)
            e_all = np.abs(lp / mu - 1.0)
            e_all = e_all[np.isfinite(e_all)]
            sens = sensitivity(est.tire, log[f"true_slip_{w}"], log[f"true_alpha_{w}"], mu)
            sens = sens[use > 0.05]
            p95 = f"{100 * np.percentile(err, 95):.2f}%" if f.any() else "n/a"
            mx = f"{100 * err.max():.2f}%" if f.any() else "n/a"
            print(f"{name:<20}{w:>6}{100 * np.mean(use > 0.5):8.1f}%{100 * ok.mean():7.1f}%"
                  f"{100 * f.mean():8.1f}%{p95:>8}{mx:>8}{100 * np.percentile(e_all, 95):8.1f}%{np.median(sens) if len(sens) else float('nan'):10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
