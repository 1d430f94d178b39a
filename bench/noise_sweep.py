"""How far the filter's noise tuning can move beta: the fixed-noise SRCKF with Q and R scaled over a grid.

    python bench/noise_sweep.py [--scenarios serpentine,clothoid_split_mu] [--q 0.1,1,10] [--r 0.01,0.1,1,10]

Replays each scenario (100 Hz, seed 0) through RLS -> SRCKF -> SP (numba kernels, mu fed back as in
vdse replay) with ``q_fixed`` x Q-scale and ``r_fixed`` x R-scale, and prints the beta RMSE [deg] over the
samples with true v_X >= 1 m/s (the metric of vdse evaluate). If no scaling takes beta much below the
default's, the beta error is not a matter of Q and R, and an adaptive Q/R (Eq. 20-22) cannot beat the
SRCKF by much either: the ASRCKF <= 0.7 x SRCKF target of the evaluation issue is then out of reach of
noise tuning (docs/evaluation.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.mu_sp.core import make_friction_estimator  # noqa: E402
from services.sensor_sim import core as sim  # noqa: E402
from services.state_ckf.core import StateFilterConfig, make_state_filter  # noqa: E402
from services.tire_force_rls.core import make_tire_force_estimator  # noqa: E402
from services.common.logformat import MEASURED  # noqa: E402
from services.common.params import WHEELS, load_vehicle  # noqa: E402


def beta_rmse(veh, cfg: StateFilterConfig, log) -> float:
    rls = make_tire_force_estimator(veh, None, "numba")
    ckf = make_state_filter("srckf", veh, cfg, "numba")
    fr = make_friction_estimator("sp", veh, None, "numba")
    rs, cs, fs = rls.initial_state(), ckf.initial_state(), fr.initial_state()
    mu, beta = {}, []
    for k in range(len(log["t"])):
        s = {c: float(log[c][k]) for c in MEASURED}
        rs, f = rls.step(rs, s)
        cs, o = ckf.step(cs, {**s, **f, **mu})
        fs, m = fr.step(fs, o)
        mu = {f"mu_{w}": m[f"mu_{w}"] for w in WHEELS}
        beta.append(o["beta"])
    keep = np.asarray(log["true_vx"]) >= 1.0
    err = np.degrees(np.asarray(beta) - np.asarray(log["true_beta"]))[keep]
    return float(np.sqrt(np.mean(err ** 2)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="serpentine,clothoid_split_mu")
    ap.add_argument("--q", default="0.1,1,10")
    ap.add_argument("--r", default="0.01,0.1,1,10")
    args = ap.parse_args(argv)
    veh = load_vehicle()
    names = [s for s in args.scenarios.split(",") if s]
    logs = {s: sim.simulate(sim.load_scenario(s), rate_hz=100, seed=0) for s in names}
    base = StateFilterConfig()
    print("== vdse bench: noise_sweep (SRCKF, q_fixed x Q-scale, r_fixed x R-scale; beta RMSE [deg], v_X >= 1 m/s)")
    print(f"{'Q-scale':>8} {'R-scale':>8} " + " ".join(f"{s:>18}" for s in names))
    for qs in (float(x) for x in args.q.split(",")):
        for rsc in (float(x) for x in args.r.split(",")):
            cfg = dataclasses.replace(base, q_fixed=tuple(q * qs for q in base.q_fixed),
                                      r_fixed=tuple(r * rsc for r in base.r_fixed))
            print(f"{qs:>8g} {rsc:>8g} " + " ".join(f"{beta_rmse(veh, cfg, logs[s]):>18.4f}" for s in names),
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
