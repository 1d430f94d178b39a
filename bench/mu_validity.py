"""Why SP reads no mu where the tires do work: which validity rule of mu_sp rejects the samples with a
high true friction use.

    python bench/mu_validity.py [--scenario clothoid_split_mu] [--use 0.5] [--seed 0]

Replays the scenario (100 Hz, numpy reference, ASRCKF+SP with the shipped defaults) and, for every wheel-sample
whose true friction use sqrt(F_x^2 + F_y^2) / (mu F_z) exceeds ``--use``, reads the rule masks of
``SimilarityPrincipleFriction.rules`` (services/mu_sp/core.py; every rule but persistence, rule 8). Prints how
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
from services.common.params import WHEELS  # noqa: E402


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
            _, masks, _, _ = self.rules(state, msg)          # the core's own rules, one mask each
            for j, w in enumerate(WHEELS):
                if use[w][i] <= a.use:
                    continue
                failed = [name for name in sorted(masks) if not masks[name][j]]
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
