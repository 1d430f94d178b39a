"""Why SP reads no mu where the tires do work: which validity rule of mu_sp rejects the samples with a
high true friction use.

    python bench/mu_validity.py [--scenario clothoid_split_mu] [--use 0.5] [--seed 0]

Replays the scenario (100 Hz, numpy reference, ASRCKF+SP with the shipped defaults) and, for every wheel-sample
whose true friction use sqrt(F_x^2 + F_y^2) / (mu F_z) exceeds ``--use``, evaluates the rules of
``services/mu_sp/core.py`` one by one on the estimated inputs (the persistence rule 8 excluded). Prints how
many such samples there are, how often each rule fails (a sample may fail several), and per wheel the first
rule that fails. A rule that fails almost everywhere is where the observability is lost (the excitation rule:
the point lies where the similarity curves of every mu nearly coincide).
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.mu_sp import core as mc  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse.params import WHEELS  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="clothoid_split_mu")
    ap.add_argument("--use", type=float, default=0.5, help="true friction use above which a sample counts")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    log = ev.simulate_cached(a.scenario, seed=a.seed)
    use = {w: np.hypot(log[f"true_fx_{w}"], log[f"true_fy_{w}"]) / (log[f"true_mu_{w}"] * log[f"true_fz_{w}"])
           for w in WHEELS}
    row = {round(float(t), 6): i for i, t in enumerate(log["t"])}
    fails: Counter = Counter()
    first: Counter = Counter()
    n = Counter()
    step = mc._FrictionEstimator.step

    def audited(self, state, msg):
        i = row.get(round(float(msg["t"]), 6))
        if isinstance(self, mc.SimilarityPrincipleFriction) and i is not None:
            c = self.config
            lam, alpha = mc._wheel(msg, "slip"), mc._wheel(msg, "alpha")
            fx, fz = mc._wheel(msg, "fx"), mc._wheel(msg, "fz")
            _, lam_eq, _, cos_eta, _ = self.tire.theoretical_slip(lam, alpha)
            mu_util = np.abs(fx) / (np.maximum(cos_eta, 1e-6) * np.maximum(fz, 1.0))
            mu, block = self.mu_from_point(lam_eq, mu_util)
            k = mu_util / np.maximum(lam_eq, 1e-9)
            cov = msg.get("cov")
            sig = np.sqrt(max(float(cov[0]), 0.0)) / max(float(msg["vx"]), c.v_min, 1e-3) if cov is not None else 0.0
            dt = 0.0 if state.t_prev is None else float(msg["t"]) - state.t_prev
            for j, w in enumerate(WHEELS):
                if use[w][i] <= a.use:
                    continue
                rules = [
                    ("1 speed", float(msg["vx"]) >= c.v_min), ("2 load", fz[j] >= c.fz_min),
                    ("3 cos_eta", cos_eta[j] >= c.cos_eta_min), ("4 excitation", k[j] <= self.k_excitation),
                    ("4 util_min", mu_util[j] >= c.util_min), ("4 slip_min", lam_eq[j] >= c.slip_min),
                    ("4 on the curve", block[j] > 0), ("4 force with slip", np.sign(fx[j]) == np.sign(lam[j])),
                    ("5 range", bool(np.isfinite(mu[j]) and c.mu_lo <= mu[j] <= c.mu_hi)),
                    ("6 force rate", state.fx_prev is None or dt <= 0
                     or abs(fx[j] - state.fx_prev[j]) <= c.max_force_rate * fz[j] * dt),
                    ("7 slip sigma", abs(lam[j]) >= c.slip_sigma_factor * sig),
                    ("9 transient", float(msg["t"]) >= state.hold_until)]
                failed = [name for name, ok in rules if not ok]
                n[w] += 1
                for name in failed:
                    fails[name] += 1
                first[(w, failed[0] if failed else "none (rule 8 or valid)")] += 1
        return step(self, state, msg)

    mc._FrictionEstimator.step = audited
    try:
        est = ev.run_method(log, "ASRCKF+SP", backend="numpy")
    finally:
        mc._FrictionEstimator.step = step
    total = sum(n.values())
    print(f"== vdse bench: mu_validity ({a.scenario}, seed {a.seed}: wheel-samples with true friction use > {a.use:g})")
    print(f"wheel-samples: {total} ({', '.join(f'{w} {n[w]}' for w in WHEELS)}); "
          f"flagged valid: {int(sum((est[f'mu_valid_{w}'] > 0.5).sum() for w in WHEELS))} of all {4 * len(log['t'])}")
    print("rule failures (a sample may fail several):")
    for name, v in sorted(fails.items()):
        print(f"  {name:<20} {v:6d}  ({100 * v / max(total, 1):.0f} %)")
    print("first failing rule, per wheel:")
    for (w, name), v in sorted(first.items()):
        print(f"  {w}  {name:<24} {v:6d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
