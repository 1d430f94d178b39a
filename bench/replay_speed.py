"""How fast the estimator runs in one process: `vdse replay` with no flags, and against a FilterPy UKF step.

    python bench/replay_speed.py [--scenario clothoid_split_mu] [--runs 5] [--ukf-samples 300]

Measures, on one core, in this process:

* ``replay``: the estimator chain (RLS -> ASRCKF -> SP, the compiled kernels `vdse replay` runs) over a
  simulated log: samples per second and microseconds per sample (best of ``--runs``; the kernels are
  compiled or loaded from the cache before the clock starts);
* ``command``: the whole ``vdse replay`` command on that log as a CSV (reading, estimating, writing): samples
  per second of the log;
* ``ukf``: one predict + update of FilterPy's UnscentedKalmanFilter (Merwe sigma points) on the paper's 3-state
  model (the filter's own process and measurement kernels, called per sigma point, with F_y at the kinematic
  slip angles; the estimator's filter carries the four relaxed slip angles and the gyro offset too, 8 states),
  per sample;
* ``ratio``: replay microseconds per sample / UKF microseconds per step (the issue's target: <= 0.35).

Prints the figures and writes them to bench/results/replay_speed.json (vdse/benchinfo.py).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def _best(fn, runs):
    best = np.inf
    for _ in range(runs):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def ukf_step_us(log, n: int) -> float:
    """Microseconds per predict+update of FilterPy's UKF on the paper's 3-state model (the filter's process and
    measurement kernels with F_y at the kinematic slip angles: the estimator's own filter has 8 states)."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from services.common.layout import new_record
    from services.state_ckf import core as ckf
    from services.state_ckf.model import MODEL_INPUTS, measurement_model, process_model
    from vdse.estimator import Estimator

    est = Estimator()
    rows = est.replay({k: v[:n] for k, v in log.items()})
    filt = ckf.make_state_filter("asrckf")
    par = filt.params[0]
    u = new_record(MODEL_INPUTS)[0]
    dt = float(log["t"][1] - log["t"][0])

    from services.state_ckf.model import N_STATES
    X1 = np.zeros((1, N_STATES))      # the filter's state row; the relaxed slip angles unused (u.relax = 0)
    Xp1 = np.empty((1, N_STATES))

    def fx(x, dt_, **kw):
        X1[0, :3] = x
        process_model(par, u, X1, Xp1)
        return Xp1[0, :3].copy()

    def hx(x, **kw):
        X1[0, :3] = x
        Z = np.empty((1, 3))
        measurement_model(par, u, X1, Z)
        return Z[0]

    pts = MerweScaledSigmaPoints(3, alpha=1e-3, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(dim_x=3, dim_z=3, dt=dt, fx=fx, hx=hx, points=pts)
    ukf.x = np.array([rows["vx"][0], 0.0, 0.0])
    ukf.Q = np.diag([1e-4, 1e-4, 1e-6])
    ukf.R = np.diag([1e-2, 1e-2, 1e-5])
    inputs = [ckf.INPUTS.pack({**{c: float(log[c][k]) for c in log if not c.startswith("true")},
                               **{f"fx_{w}": float(rows[f"fx_{w}"][k]) for w in ("fl", "fr", "rl", "rr")}})[0]
              for k in range(n)]

    def run():
        for k in range(n):
            ckf.model_inputs(par, inputs[k], u)
            u["dt"] = dt
            u["relax"] = 0.0          # the paper's 3-state model: F_y at the kinematic slip angles
            ukf.predict()
            ukf.update(np.array([log["ax"][k], log["ay"][k], log["yaw_rate"][k]]))

    run()
    return 1e6 * _best(run, 3) / n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="clothoid_split_mu")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--ukf-samples", type=int, default=300)
    ap.add_argument("--out", default=None, help="JSON file (default bench/results/replay_speed.json)")
    a = ap.parse_args(argv)
    from vdse import benchinfo
    from vdse import evaluation as ev
    from vdse.estimator import Estimator

    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]}) if hasattr(os, "sched_setaffinity") else None
    print(f"== vdse bench: replay_speed ({benchinfo.machine_line()})")
    log = ev.simulate_cached(a.scenario, seed=0, rate_hz=100.0)
    n = len(log["t"])
    Estimator().replay({k: v[:10] for k, v in log.items()})        # compile or load the kernels
    t = _best(lambda: Estimator().replay(log), a.runs)
    us = 1e6 * t / n
    with tempfile.TemporaryDirectory() as d:
        from services.common.logformat import MEASURED, TRUTH, write_csv
        csv = os.path.join(d, "log.csv")
        write_csv(csv, log, (*MEASURED, *TRUTH))
        cmd = [sys.executable, "-m", "vdse", "replay", "--input", csv, "--out", os.path.join(d, "out")]
        subprocess.run(cmd, check=True, capture_output=True)        # warm the cache
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        wall = time.perf_counter() - t0
    ukf = ukf_step_us(log, a.ukf_samples)
    figures = {"scenario": a.scenario, "samples": n, "replay_us_per_sample": round(us, 3),
               "replay_samples_per_s": round(1e6 / us), "command_samples_per_s": round(n / wall),
               "command_wall_s": round(wall, 3), "ukf_us_per_step": round(ukf, 1), "ratio_to_ukf": round(us / ukf, 4)}
    print(f"replay (estimator chain, one core): {us:.2f} us/sample, {1e6 / us:,.0f} samples/s (target >= 20,000)")
    print(f"vdse replay command on {n} samples (CSV in and out): {wall:.2f} s wall, {n / wall:,.0f} samples/s")
    print(f"FilterPy UKF predict+update, 3-state model: {ukf:.1f} us/step")
    print(f"ratio replay / UKF step: {us / ukf:.4f} (target <= 0.35)")
    p = benchinfo.write_result("replay_speed", figures, "python bench/replay_speed.py", a.out)
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
