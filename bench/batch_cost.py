"""Vehicle-samples per second of vdse.batch.BatchEstimator (N vehicles per kernel call) against the numpy
reference estimator and FilterPy's UKF, all measured in this run.

    python bench/batch_cost.py [--runs 5] [--sizes 1,10,100,1000] [--vehicle-samples 300000]
                                             [--scenario serpentine] [--cpu 0] [--parallel]

Each of the N vehicles replays the simulated log (bench/estimator_cost.py, 100 Hz, seed 0) with its steer
input perturbed by N(0, 1e-3 rad) noise, so the vehicles differ. One pass = T samples of all N vehicles,
T = min(log length, vehicle-samples / N) (so every pass is about the same amount of work); median of
>= 5 passes. Modes: ``step_array`` (one kernel call per sample on prebuilt (len(MEASURED), N) arrays),
``step`` (dict of (N,) arrays in and out), ``run_array`` (all T samples in one kernel call). Clock: process CPU time (the sum over threads, so a ``prange`` kernel shows its total
work, not its wall time); ``--parallel`` adds the prange kernels and reports their wall time too (on this
shared 2-core machine that depends on the other load). The numpy reference and the UKF step are per single
vehicle (they have no batch mode): us per vehicle-sample.
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import estimator_cost as ec  # noqa: E402
from estimator_cost import git_state, machine, make_ukf, record_stage_inputs  # noqa: E402

from vdse.batch import BatchEstimator  # noqa: E402
from vdse.estimator import Estimator  # noqa: E402
from services.common.logformat import ESTIMATES, MEASURED  # noqa: E402

TARGET_VSPS = 200_000.0


def timed2(fn, runs):
    """(cpu seconds, wall seconds) per pass."""
    cpu, wall = [], []
    for _ in range(runs):
        gc.collect()
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return cpu, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--sizes", default="1,10,100,1000")
    ap.add_argument("--vehicle-samples", type=int, default=300_000, help="work per pass (T = this / N)")
    ap.add_argument("--ref-samples", type=int, default=600, help="samples per pass of the numpy / UKF references")
    ap.add_argument("--scenario", default="serpentine")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin; --parallel never pins)")
    ap.add_argument("--parallel", action="store_true", help="also time the prange kernel (both cores)")
    a = ap.parse_args(argv)
    runs = max(a.runs, 5)
    if a.cpu >= 0 and not a.parallel and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {a.cpu})
    cols = ec.simulated_log(a.scenario)
    L = len(cols["t"])
    sizes = [int(s) for s in a.sizes.split(",")]
    import numba
    print("== vdse batch estimator cost ==")
    print(machine())
    print(f"numba {numba.__version__}, threads {numba.get_num_threads()}")
    print(git_state())
    print(f"inputs: simulate({a.scenario!r}, 100 Hz, seed 0), {L} samples; {runs} passes per bench, median; "
          f"clock: process CPU time; load average at start {os.getloadavg()[0]:.2f}")

    # ---- single-vehicle references, per vehicle-sample
    rows = ec.sensor_rows(cols, a.ref_samples)
    nr = len(rows)
    ref = Estimator(state_filter="asrckf", mu_method="sp")

    def ref_full():
        ref.reset()
        for s in rows:
            ref.step(s)

    ref_full()
    us_ref = statistics.median(ec.timed(ref_full, runs)) / nr * 1e6
    ckf_ins, _ = record_stage_inputs(ref, rows)
    new_filter, u_pred, us, zs, Rs = make_ukf(ref, rows, ckf_ins)

    def ukf():
        f = new_filter()
        f.update(zs[0], R=Rs[0], u=us[0])
        for k in range(1, nr):
            f.predict(u_pred[k].dt, u=u_pred[k])
            f.update(zs[k], R=Rs[k], u=us[k])

    ukf()
    us_ukf = statistics.median(ec.timed(ukf, runs)) / nr * 1e6
    print(f"numpy reference Estimator.step: {us_ref:9.1f} us/vehicle-sample ({1e6 / us_ref:,.0f}/s)   "
          f"FilterPy UKF step: {us_ukf:9.1f} us ({1e6 / us_ukf:,.0f}/s)   [{nr} samples/pass]")
    print()
    hdr = (f"{'N':>6}{'T':>6}  {'mode':<22}{'us/veh-sample':>14}{'veh-samples/s':>15}{'vs numpy':>10}"
           f"{'/UKF':>9}{'target':>9}")
    print(hdr)
    rng = np.random.default_rng(0)
    base = np.stack([cols[k] for k in MEASURED], axis=1)          # (L, NMEAS)
    i_steer = MEASURED.index("steer")
    worst = 0.0
    for N in sizes:
        T = max(10, min(L, a.vehicle_samples // N))
        sens = np.ascontiguousarray(np.repeat(base[:T, :, None], N, axis=2))
        sens[:, i_steer, :] += rng.normal(scale=1e-3, size=(T, N))
        dicts = [{k: sens[t, j] for j, k in enumerate(MEASURED)} for t in range(T)]
        modes = [("step_array serial", False, "array"), ("step dict serial", False, "dict"),
                 ("run_array serial", False, "run")]
        if a.parallel:
            modes += [("step_array prange", True, "array"), ("run_array prange", True, "run")]
        for label, par, kind in modes:
            be = BatchEstimator(N, parallel=par)
            out = np.empty((len(ESTIMATES), N))
            outs = np.empty((T, len(ESTIMATES), N))

            def run():
                be.reset()
                if kind == "array":
                    for t in range(T):
                        be.step_array(sens[t], out)
                elif kind == "run":
                    be.run_array(sens, outs)
                else:
                    for t in range(T):
                        be.step(dicts[t])

            run()  # warm-up (and compile/load)
            cpu, wall = timed2(run, runs)
            u = statistics.median(cpu) / (T * N) * 1e6
            vsps = 1e6 / u
            print(f"{N:>6}{T:>6}  {label:<22}{u:>14.2f}{vsps:>15,.0f}{us_ref / u:>9.0f}x{u / us_ukf:>9.4f}"
                  f"{'MET' if vsps >= TARGET_VSPS else 'NOT MET':>9}")
            if par:
                uw = statistics.median(wall) / (T * N) * 1e6
                print(f"{'':>6}{'':>6}  {'  (prange, wall time)':<22}{uw:>14.2f}{1e6 / uw:>15,.0f}{us_ref / uw:>9.0f}x"
                      f"{uw / us_ukf:>9.4f}{'MET' if 1e6 / uw >= TARGET_VSPS else 'NOT MET':>9}")
        # sanity: vehicle 0 of the batch equals the single-vehicle reference on its own inputs
        if N == sizes[0]:
            be = BatchEstimator(N)
            ref.reset()
            for t in range(min(T, nr)):
                o = be.step_array(sens[t])
                r = ref.step({k: float(sens[t, j, 0]) for j, k in enumerate(MEASURED)})
                worst = max(worst, max(abs(o[j, 0] - r[c]) / max(1.0, abs(r[c])) for j, c in enumerate(ESTIMATES)))
    print()
    print(f"target: >= {TARGET_VSPS:,.0f} vehicle-samples/s; agreement of batch vehicle 0 with the numpy reference: "
          f"max rel/abs error {worst:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
