"""cProfile of ``Estimator.step`` (RLS + ASRCKF + SP) over the cached serpentine log.

    python bench/profile_estimator.py [--samples 1000] [--top 30] [--sort tottime]
                                                    [--synthetic] [--out /tmp/vdse_bench/estimator.prof]

Prints (1) the top functions by own time (tottime) with their share of the profiled total, (2) the top
by cumulative time, (3) own time grouped by source area (numpy wrappers, scipy, vdse tire/vehicle,
state_ckf, mu_sp, ...). cProfile inflates the cost of many tiny calls, so shares are indicative: use
estimator_cost.py for absolute numbers. The raw profile is written to ``--out`` (open it with
``python -m pstats`` or snakeviz).
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import cProfile
import pstats
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator_cost import sensor_rows, simulated_log, synthetic_log  # noqa: E402
from vdse.estimator import Estimator  # noqa: E402


def area(filename: str, func: str) -> str:
    f = filename.replace("\\", "/")
    for key, name in (("/numpy/linalg", "numpy.linalg"), ("/numpy/", "numpy (python wrappers)"),
                      ("/scipy/", "scipy"), ("services/state_ckf/srckf", "state_ckf/srckf.py"),
                      ("services/state_ckf/model", "state_ckf/model.py"), ("services/state_ckf/core", "state_ckf/core.py"),
                      ("services/mu_sp", "mu_sp"), ("services/tire_force_rls", "tire_force_rls"),
                      ("vdse/tire", "vdse/tire.py"), ("vdse/vehicle", "vdse/vehicle.py"), ("vdse/", "vdse (other)"),
                      ("dataclasses", "dataclasses (replace)")):
        if key in f:
            return name
    if filename == "~":
        return "C builtins / numpy C calls"
    return "other python"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--sort", default="tottime")
    ap.add_argument("--synthetic", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu")
    a = ap.parse_args(argv)
    cols = synthetic_log() if a.synthetic else simulated_log("serpentine")
    rows = sensor_rows(cols, a.samples)
    est = Estimator(state_filter="asrckf", mu_method="sp")
    est.reset()
    for s in rows[:50]:
        est.step(s)
    est.reset()
    # CPU-time timer: on a shared machine the default (wall) timer charges other processes' time slices
    # to whatever function happened to be running
    pr = cProfile.Profile(time.process_time) if a.clock == "cpu" else cProfile.Profile()
    pr.enable()
    for s in rows:
        est.step(s)
    pr.disable()
    out = a.out or str(Path(os.environ.get("TMPDIR", "/tmp")) / "vdse_bench" / "estimator.prof")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    pr.dump_stats(out)

    st = pstats.Stats(pr)
    total = st.total_tt
    n = len(rows)
    print(f"== cProfile ({a.clock} clock) of Estimator.step, {n} samples: {total / n * 1e6:.0f} us/sample under the profiler, "
          f"{st.total_calls / n:.0f} function calls/sample ==")
    entries = []
    for (fn, line, func), (cc, nc, tt, ct, _) in st.stats.items():
        entries.append((fn, line, func, nc, tt, ct))

    def short(fn, line, func):
        f = fn.replace("\\", "/")
        for cut in ("/site-packages/", os.getcwd() + "/", "/lib/python3"):
            if cut in f:
                f = f.split(cut, 1)[1]
        return f"{f}:{line}({func})" if fn != "~" else func

    print(f"\n-- top {a.top} by own time --")
    print(f"{'own %':>6} {'own us/smp':>10} {'cum %':>6} {'calls/smp':>9}  function")
    for fn, line, func, nc, tt, ct in sorted(entries, key=lambda e: -e[4])[:a.top]:
        print(f"{tt / total:>6.1%} {tt / n * 1e6:>10.1f} {ct / total:>6.1%} {nc / n:>9.1f}  {short(fn, line, func)}")
    print(f"\n-- top {a.top} by cumulative time --")
    print(f"{'cum %':>6} {'cum us/smp':>10} {'calls/smp':>9}  function")
    for fn, line, func, nc, tt, ct in sorted(entries, key=lambda e: -e[5])[:a.top]:
        print(f"{ct / total:>6.1%} {ct / n * 1e6:>10.1f} {nc / n:>9.1f}  {short(fn, line, func)}")
    groups = defaultdict(lambda: [0.0, 0])
    for fn, line, func, nc, tt, ct in entries:
        g = groups[area(fn, func)]
        g[0] += tt
        g[1] += nc
    print("\n-- own time by area --")
    for name, (tt, nc) in sorted(groups.items(), key=lambda kv: -kv[1][0]):
        print(f"{tt / total:>6.1%} {tt / n * 1e6:>10.1f} us/smp {nc / n:>8.0f} calls/smp  {name}")
    print(f"\nraw profile: {out}")


if __name__ == "__main__":
    main()
