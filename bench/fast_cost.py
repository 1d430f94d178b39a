"""Per-sample cost of the numba estimator (services/*/fast.py, vdse/batch.py) against the numpy reference
and FilterPy's UKF, all measured in this run.

    python bench/fast_cost.py [--runs 5] [--samples 1500] [--scenario serpentine] [--cpu 0]

Setup, clock and inputs as bench/estimator_cost.py (imported from it: simulated log, prebuilt sensor dicts,
process CPU time, one pinned core, BLAS threads = 1, median of >= 5 passes, warm-up pass not timed; numba
compile time is not timed either: the kernels are compiled (or loaded from cache) before).

* numpy full      - ``vdse.estimator.Estimator(asrckf, sp).step`` (the reference)
* numba stages    - the same Estimator with its three stages replaced by NumbaTireForceRLS,
                    NumbaASRCKFStateFilter, NumbaSimilarityPrincipleFriction (dict in / dict out per stage)
* numba fused     - ``vdse.batch.FusedEstimator.step``: sensors dict -> estimate row, one kernel call
* kernel only     - ``vdse.batch.batch_step`` for one vehicle on prebuilt arrays (no dicts): the compiled floor
* stages alone    - each numpy / numba stage on its recorded inputs
* ukf             - FilterPy UKF predict+update on the same model (bench/estimator_cost.py make_ukf)
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import estimator_cost as ec  # noqa: E402
from estimator_cost import TARGET_RATIO, TARGET_SPS, machine, git_state, record_stage_inputs, make_ukf  # noqa: E402

from services.mu_sp.fast import NumbaSimilarityPrincipleFriction  # noqa: E402
from services.state_ckf.fast import NumbaASRCKFStateFilter, numba_available  # noqa: E402
from services.tire_force_rls.fast import NumbaTireForceRLS  # noqa: E402
from vdse.batch import FusedEstimator, batch_step  # noqa: E402
from vdse.estimator import Estimator  # noqa: E402
from services.common.logformat import ESTIMATES, MEASURED  # noqa: E402


def numba_estimator() -> Estimator:
    est = Estimator(state_filter="asrckf", mu_method="sp")
    est.rls = NumbaTireForceRLS(est.vehicle, est.rls.config)
    est.ckf = NumbaASRCKFStateFilter(est.vehicle, est.ckf.config)
    est.friction = NumbaSimilarityPrincipleFriction(est.vehicle, est.friction.config)
    est.reset()
    return est


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--samples", type=int, default=1500, help="samples per pass (default 1500; 0 = whole log)")
    ap.add_argument("--scenario", default="serpentine")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    a = ap.parse_args(argv)
    runs = max(a.runs, 5)
    if a.cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {a.cpu})
    rows = ec.sensor_rows(ec.simulated_log(a.scenario), a.samples or None)
    n = len(rows)
    print("== vdse numba estimator cost ==")
    print(machine())
    import numba
    print(f"numba {numba.__version__} (compiled: {numba_available()}), njit(cache=True, fastmath=False)")
    print(git_state())
    print(f"inputs: simulate({a.scenario!r}, 100 Hz, seed 0), {n} samples/pass, {runs} passes per bench, median")
    print(f"clock: {'wall' if ec.CLOCK == 'wall' else 'process CPU time (process_time)'}; "
          f"load average at start {os.getloadavg()[0]:.2f}")

    ref = Estimator(state_filter="asrckf", mu_method="sp")
    fast = numba_estimator()
    fused = FusedEstimator(state_filter="asrckf", mu_method="sp")

    def run_est(est):
        def f():
            est.reset()
            step = est.step
            for s in rows:
                step(s)
        return f

    # sanity: the numba paths reproduce the reference on this log
    ref.reset()
    fast.reset()
    fused.reset()
    worst = 0.0
    for s in rows:
        r, f1, f2 = ref.step(s), fast.step(s), fused.step(s)
        for c in ESTIMATES:
            d = max(abs(f1[c] - r[c]), abs(f2[c] - r[c])) / max(1.0, abs(r[c]))
            worst = max(worst, d)

    b = fused.batch
    sens_all = np.array([[[s[k]] for k in MEASURED] for s in rows])      # (n, NMEAS, 1)
    out = np.empty((len(ESTIMATES), 1))

    def kernel_only():
        b.reset()
        args = (b.rls_par, b.ckf_par, b.fr_par, b.tabs_k, b.tabs_l, b.tab_idx, b.rls_st, b.ckf_st, b.fr_st,
                b.last_mu, b.has_mu)
        for k in range(n):
            batch_step(*args, sens_all[k], out)

    benches = {}
    for name, fn in (("numpy full (reference)", run_est(ref)), ("numba stages (3 dict calls)", run_est(fast)),
                     ("numba fused (1 call/sample)", run_est(fused)), ("numba kernel only (arrays)", kernel_only)):
        fn()  # warm-up
        benches[name] = ec.timed(fn, runs)

    ckf_ins, states = record_stage_inputs(ref, rows)

    def stage(obj, inputs):
        def f():
            st = obj.initial_state()
            step = obj.step
            for x in inputs:
                st, _ = step(st, x)
        return f

    for name, obj, ins in (("  numpy RLS", ref.rls, rows), ("  numba RLS", fast.rls, rows),
                           ("  numpy CKF", ref.ckf, ckf_ins), ("  numba CKF", fast.ckf, ckf_ins),
                           ("  numpy SP", ref.friction, states), ("  numba SP", fast.friction, states)):
        fn = stage(obj, ins)
        fn()
        benches[name] = ec.timed(fn, runs)

    new_filter, u_pred, us, zs, Rs = make_ukf(ref, rows, ckf_ins)

    def ukf():
        f = new_filter()
        f.update(zs[0], R=Rs[0], u=us[0])
        for k in range(1, n):
            f.predict(u_pred[k].dt, u=u_pred[k])
            f.update(zs[k], R=Rs[k], u=us[k])

    ukf()
    benches["FilterPy UKF predict+update"] = ec.timed(ukf, runs)

    med = {k: statistics.median(v) / n * 1e6 for k, v in benches.items()}
    print()
    print(f"{'bench':<34}{'us/sample':>11}{'samples/s':>13}{'min..max us':>18}")
    for k, v in benches.items():
        lo, hi = min(v) / n * 1e6, max(v) / n * 1e6
        print(f"{k:<34}{med[k]:>11.2f}{1e6 / med[k]:>13,.0f}{f'{lo:.2f}..{hi:.2f}':>18}")
    u_ukf = med["FilterPy UKF predict+update"]
    u_ref = med["numpy full (reference)"]
    print()
    for k in ("numba stages (3 dict calls)", "numba fused (1 call/sample)", "numba kernel only (arrays)"):
        r = med[k] / u_ukf
        sps = 1e6 / med[k]
        print(f"{k:<30} speed-up vs numpy {u_ref / med[k]:7.1f}x   ratio to UKF step {r:.4f} "
              f"({'MET' if r <= TARGET_RATIO else 'NOT MET'} <= {TARGET_RATIO})   "
              f"{sps:,.0f} samples/s ({'MET' if sps >= TARGET_SPS else 'NOT MET'} >= {TARGET_SPS:,.0f})")
    for s in ("RLS", "CKF", "SP"):
        print(f"stage {s:<4} numpy {med[f'  numpy {s}']:8.1f} us   numba {med[f'  numba {s}']:6.2f} us   "
              f"{med[f'  numpy {s}'] / med[f'  numba {s}']:6.1f}x")
    if ec.WALL:
        print(f"wall/cpu time of all timed passes: {sum(ec.WALL) / sum(ec.CPU):.2f} (1.00 = the core was not shared)")
    print(f"agreement: max |numba - numpy| / max(1, |numpy|) over all estimate columns = {worst:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
