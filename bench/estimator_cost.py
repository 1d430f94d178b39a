"""Per-sample cost of the in-process estimator (RLS + ASRCKF + SP) against FilterPy's UKF.

    python bench/estimator_cost.py [--runs 7] [--samples N] [--scenario serpentine]
                                                 [--cpu 0] [--synthetic] [--no-cache]

What is timed (process CPU time by default, see timed(); one process pinned to one core, BLAS threads = 1):

* full   - ``vdse.estimator.Estimator(state_filter="asrckf", mu_method="sp").step(sensors)`` over the
           whole log, after ``reset()``; sensors are prebuilt dicts of Python floats (dict building is
           not timed). One run = one pass over the log; the median over ``--runs`` (>= 5) is reported.
* stages - each stage alone on the inputs it sees inside the full estimator (recorded in one
           untimed pass), so the split is exact and its sum vs. the full step shows the glue cost
           (dict merges, ``estimate_row``): RLS ``TireForceRLS.step``, CKF ``ASRCKFStateFilter.step``,
           SP ``SimilarityPrincipleFriction.step``.
* ukf    - reference: ``filterpy.kalman.UnscentedKalmanFilter`` (``MerweScaledSigmaPoints(3, alpha=1e-3,
           beta=2, kappa=0)``) on the same 3-state model (``services.state_ckf.model.VehicleModel.f/h``
           wrapped for one point, as FilterPy calls fx(x, dt, **fx_args) / hx(x, **hx_args)), same
           z and model inputs u(k) (precomputed, not timed), fixed Q/R of the SRCKF baseline (plus, when
           the state filter has the wheel-speed measurement z_4, that sample's variance r4 as R[3,3]).
           Timed: ``predict(dt, u=u_prev)`` + ``update(z, u=u)``. This is the *cheapest* reasonable
           UKF step (no tire-force RLS, no friction, no adaptive noise), so ours/UKF is conservative.

Inputs: ``services.sensor_sim.core.simulate(load_scenario(scenario), rate_hz=100, seed=0)``, cached as
``$TMPDIR/vdse_bench/<scenario>_100hz_seed0.npz`` (``--no-cache`` re-simulates; ``--synthetic`` uses a
closed-form sinusoidal steer/torque input instead, no simulator needed).
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import gc
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vdse.estimator import MU_KEYS, Estimator  # noqa: E402
from services.common.logformat import MEASURED  # noqa: E402

TARGET_SPS = 20_000.0
TARGET_RATIO = 0.35


# ---------------------------------------------------------------- inputs
def cache_path(scenario: str) -> Path:
    return Path(tempfile.gettempdir()) / "vdse_bench" / f"{scenario}_100hz_seed0.npz"


def simulated_log(scenario: str, use_cache: bool = True) -> dict[str, np.ndarray]:
    p = cache_path(scenario)
    if use_cache and p.exists():
        with np.load(p) as z:
            if all(k in z for k in MEASURED):
                return {k: z[k] for k in MEASURED}
    from services.sensor_sim.core import load_scenario, simulate
    log = simulate(load_scenario(scenario), rate_hz=100, seed=0)
    cols = {k: np.asarray(log[k], dtype=float) for k in MEASURED}
    p.parent.mkdir(parents=True, exist_ok=True)
    np.savez(p, **cols)
    return cols


def synthetic_log(n: int = 3000, rate_hz: float = 100.0) -> dict[str, np.ndarray]:
    """Smooth serpentine-like inputs at ~20 m/s (self-consistent enough to keep every stage active)."""
    t = np.arange(n) / rate_hz
    v = 20.0 + 2.0 * np.sin(0.2 * t)
    steer = 0.05 * np.sin(2 * np.pi * 0.4 * t)
    r = v * steer / 2.5
    R = 0.3
    cols = {"t": t, "steer": steer, "ax": 0.4 * np.cos(0.2 * t), "ay": v * r, "yaw_rate": r}
    for i, w in enumerate(("fl", "fr", "rl", "rr")):
        side = 1.0 if w.endswith("l") else -1.0
        cols[f"omega_{w}"] = (v - side * 0.75 * r) * 1.02 / R
        cols[f"torque_{w}"] = 120.0 + 40.0 * np.sin(0.5 * t + i)
    return {k: np.asarray(cols[k], dtype=float) for k in MEASURED}


def sensor_rows(cols: dict[str, np.ndarray], n: int | None) -> list[dict[str, float]]:
    m = len(cols["t"]) if n is None else min(n, len(cols["t"]))
    return [{k: float(cols[k][i]) for k in MEASURED} for i in range(m)]


# ---------------------------------------------------------------- timing helpers
def timed(fn, runs: int) -> list[float]:
    """Seconds per pass. CPU time of this process (``time.process_time``) by default: the machine is shared,
    and wall time then also counts the time the scheduler gives to other processes. ``VDSE_BENCH_CLOCK=wall``
    switches to ``time.perf_counter``; both are recorded in WALL / CPU for the report."""
    out = []
    for _ in range(runs):
        gc.collect()
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        w, c = time.perf_counter() - w0, time.process_time() - c0
        WALL.append(w)
        CPU.append(c)
        out.append(w if CLOCK == "wall" else c)
    return out


WALL: list[float] = []
CPU: list[float] = []
CLOCK = os.environ.get("VDSE_BENCH_CLOCK", "cpu")


def git_state() -> str:
    import subprocess
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no",
                                "--", "vdse", "services"], capture_output=True, text=True).stdout.split("\n")
        dirty = [d[3:] for d in dirty if d.strip()]
        return f"code: git {head}" + (f" + uncommitted {', '.join(dirty)}" if dirty else " (clean)")
    except (OSError, subprocess.CalledProcessError):
        return "code: (not a git checkout)"


def cpu_model() -> str:
    """The CPU model from /proc/cpuinfo ("?" where there is none); one helper for every bench."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "?"


def machine() -> str:
    cpu = cpu_model()
    import scipy
    import filterpy
    return (f"cpu: {cpu} ({os.cpu_count()} logical cpus, pinned to {sorted(os.sched_getaffinity(0))})\n"
            f"python {platform.python_version()} ({platform.python_implementation()}), numpy {np.__version__}, "
            f"scipy {scipy.__version__}, filterpy {filterpy.__version__}")


# ---------------------------------------------------------------- benches
def record_stage_inputs(est: Estimator, rows):
    """One untimed pass through the full chain, recording each stage's inputs exactly as step() builds them."""
    est.reset()
    ckf_ins, states, out = [], [], []
    for s in rows:
        est.rls_state, force = est.rls.step(est.rls_state, s)
        ckf_in = {**s, **force}
        if est.last_mu is not None:
            ckf_in.update({k: est.last_mu[k] for k in MU_KEYS})
        est.ckf_state, state = est.ckf.step(est.ckf_state, ckf_in)
        est.mu_state, mu = est.friction.step(est.mu_state, state)
        est.last_mu = mu
        ckf_ins.append(ckf_in)
        states.append(state)
        out.append(state)
    return ckf_ins, states


def make_ukf(est: Estimator, rows, ckf_ins):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    ckf = est.ckf
    model = ckf.model
    us, zs, Rs = [], [], []
    for ci in ckf_ins:
        res = ckf.inputs_of(ci, 0.0)          # (u, z) or, with the wheel-speed measurement, (u, z, r4)
        u, z = res[0], res[1]
        r4 = res[2] if len(res) > 2 else None
        us.append(u)
        zs.append(z)
        Rs.append(np.diag(list(ckf.config.r_fixed) + ([] if r4 is None else [r4])))
    dim_z = len(zs[0])
    ts = [r["t"] for r in rows]
    # u_prev with its dt, as the SRCKF's predict uses it (precomputed: the UKF loop times only the filter)
    u_pred = [None] + [replace(us[k - 1], dt=ts[k] - ts[k - 1]) for k in range(1, len(us))]

    def fx(x, dt, u):
        return model.f(x[None, :], u)[0]

    def hx(x, u):
        return model.h(x[None, :], u)[0]

    Q = np.diag(ckf.config.q_fixed)
    x0 = np.array([float(np.mean(us[0].omega)) * est.vehicle.vehicle.wheel_radius, 0.0, zs[0][2]])
    P0 = np.diag(np.square(ckf.config.initial_std))

    def new_filter():
        pts = MerweScaledSigmaPoints(3, alpha=1e-3, beta=2.0, kappa=0.0)
        f = UnscentedKalmanFilter(dim_x=3, dim_z=dim_z, dt=0.01, hx=hx, fx=fx, points=pts)
        f.x = x0.copy()
        f.P = P0.copy()
        f.Q = Q.copy()
        f.R = Rs[0].copy()
        return f

    return new_filter, u_pred, us, zs, Rs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=7, help="timed passes per bench (median reported, >= 5)")
    ap.add_argument("--samples", type=int, default=None, help="samples per pass (default: whole log)")
    ap.add_argument("--scenario", default="serpentine")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    ap.add_argument("--synthetic", action="store_true", help="synthetic inputs instead of the simulator")
    ap.add_argument("--no-cache", action="store_true", help="re-simulate even if the cached log exists")
    a = ap.parse_args(argv)
    runs = max(a.runs, 5)
    if a.cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {a.cpu})

    cols = synthetic_log() if a.synthetic else simulated_log(a.scenario, use_cache=not a.no_cache)
    rows = sensor_rows(cols, a.samples)
    n = len(rows)
    src = "synthetic" if a.synthetic else f"simulate({a.scenario!r}, 100 Hz, seed 0)"
    print("== vdse estimator cost ==")
    print(machine())
    print(git_state())
    print(f"inputs: {src}, {n} samples/pass, {runs} passes per bench, median reported")
    print(f"clock: {'wall (perf_counter)' if CLOCK == 'wall' else 'process CPU time (process_time)'}; "
          f"load average at start {os.getloadavg()[0]:.2f}")

    est = Estimator(state_filter="asrckf", mu_method="sp")

    def full():
        est.reset()
        step = est.step
        for s in rows:
            step(s)

    full()  # warm-up
    t_full = timed(full, runs)

    ckf_ins, states = record_stage_inputs(est, rows)

    def rls_only():
        st = est.rls.initial_state()
        step = est.rls.step
        for s in rows:
            st, _ = step(st, s)

    def ckf_only():
        st = est.ckf.initial_state()
        step = est.ckf.step
        for ci in ckf_ins:
            st, _ = step(st, ci)

    def sp_only():
        st = est.friction.initial_state()
        step = est.friction.step
        for m in states:
            st, _ = step(st, m)

    t_rls, t_ckf, t_sp = (timed(f, runs) for f in (rls_only, ckf_only, sp_only))

    new_filter, u_pred, us, zs, Rs = make_ukf(est, rows, ckf_ins)

    def ukf():
        f = new_filter()
        f.update(zs[0], R=Rs[0], u=us[0])
        for k in range(1, n):
            f.predict(u_pred[k].dt, u=u_pred[k])
            f.update(zs[k], R=Rs[k], u=us[k])
        return f

    fu = ukf()  # warm-up + sanity
    t_ukf = timed(ukf, runs)

    # sanity: the two filters estimate the same thing
    ckf_vx = np.array([m["vx"] for m in states])
    f = new_filter()
    f.update(zs[0], R=Rs[0], u=us[0])
    ukf_vx = [f.x[0]]
    for k in range(1, n):
        f.predict(u_pred[k].dt, u=u_pred[k])
        f.update(zs[k], R=Rs[k], u=us[k])
        ukf_vx.append(f.x[0])
    dvx = float(np.sqrt(np.mean((np.array(ukf_vx) - ckf_vx) ** 2)))

    med = lambda ts: statistics.median(ts) / n * 1e6  # us/sample
    spread = lambda ts: (min(ts) / n * 1e6, max(ts) / n * 1e6)
    us_full, us_rls, us_ckf, us_sp, us_ukf = map(med, (t_full, t_rls, t_ckf, t_sp, t_ukf))
    glue = us_full - (us_rls + us_ckf + us_sp)

    print()
    print(f"{'bench':<34}{'us/sample':>11}{'samples/s':>12}{'min..max us':>18}")
    def line(name, u, ts):
        lo, hi = spread(ts)
        print(f"{name:<34}{u:>11.1f}{1e6 / u:>12,.0f}{f'{lo:.1f}..{hi:.1f}':>18}")
    line("full estimator (RLS+ASRCKF+SP)", us_full, t_full)
    line("  RLS  (TireForceRLS.step)", us_rls, t_rls)
    line("  CKF  (ASRCKFStateFilter.step)", us_ckf, t_ckf)
    line("  SP   (SimilarityPrinciple.step)", us_sp, t_sp)
    print(f"{'  glue (full - sum of stages)':<34}{glue:>11.1f}")
    line("FilterPy UKF predict+update", us_ukf, t_ukf)
    print()
    print("stage split of full: " + ", ".join(f"{k} {v / us_full:.0%}" for k, v in
                                            (("RLS", us_rls), ("CKF", us_ckf), ("SP", us_sp), ("glue", glue))))
    ratio = us_full / us_ukf
    print(f"ratio full / UKF step        = {ratio:.3f}   (target <= {TARGET_RATIO})  "
          f"{'MET' if ratio <= TARGET_RATIO else 'NOT MET'}")
    print(f"ratio CKF stage / UKF step   = {us_ckf / us_ukf:.3f}")
    sps = 1e6 / us_full
    print(f"full estimator throughput    = {sps:,.0f} samples/s   (target >= {TARGET_SPS:,.0f})  "
          f"{'MET' if sps >= TARGET_SPS else f'NOT MET, needs {sps and TARGET_SPS / sps:.1f}x'}")
    if WALL:
        print(f"wall/cpu time of all timed passes: {sum(WALL) / sum(CPU):.2f} (1.00 = the core was not shared)")
    print(f"sanity: RMS(vx_UKF - vx_ASRCKF) = {dvx:.3g} m/s over {n} samples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
