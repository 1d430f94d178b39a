"""Start-up cost of the compiled estimator: first run (empty compile cache), warm start, a stage ready to serve.

    python bench/startup.py [--runs 3] [--json FILE]

All in fresh processes, with numba's cache in a temporary folder (``NUMBA_CACHE_DIR``), so that the first run
really compiles and the machine's own cache is left alone:

* ``import``: ``python -c 'import vdse.cli'`` (the interpreter, numpy, numba, zenoh): the floor of any command;
* ``replay cold``: ``python -m vdse replay`` of a 1-s log with the cache empty: every kernel is compiled;
* ``replay warm``: the same again (median of ``--runs``): the kernels are loaded from the cache;
* ``stage ready``: each estimator stage started as ``python -m services.<stage>`` on loopback, warm cache,
  timed from the start of the process until its liveliness token is seen (it declares the token after its
  warm-up step has loaded the kernels, so it serves from then on); median of ``--runs``; target <= 2 s.

Wall-clock times (``time.perf_counter``), so the load of the machine counts: run it on a quiet host.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout, whichever is installed
from vdse.benchinfo import machine_line, write_result  # noqa: E402
from vdse.pipeline.measure import REPO, STAGES  # noqa: E402

TARGET_READY_S = 2.0


def timed(argv: list[str], env: dict) -> float:
    """Wall time [s] of a process run to its end (it must exit 0)."""
    t0 = time.perf_counter()
    subprocess.run(argv, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=REPO)
    return time.perf_counter() - t0


def stage_ready(env: dict, logs: Path) -> dict[str, float]:
    """Seconds from the start of each stage process to its liveliness token (the three started together)."""
    import zenoh

    from vdse.pipeline import supervisor
    from vdse.pipeline.testing import Mesh
    mesh = Mesh(("bench",) + STAGES)
    seen: dict[str, float] = {}
    with zenoh.open(mesh.config("bench")) as session:
        def on_token(sample):
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if sample.kind == zenoh.SampleKind.PUT and name not in seen:
                seen[name] = time.perf_counter()
        sub = session.liveliness().declare_subscriber("vdse/ego/alive/*", on_token)
        time.sleep(0.3)
        t0 = {}
        procs = []
        for s in STAGES:
            t0[s] = time.perf_counter()
            procs.append(supervisor.start(s, mesh.args(s) + ["--vehicle-id", "ego"], logs, env=env))
        end = time.monotonic() + 120.0
        try:
            while len(seen) < len(STAGES) and time.monotonic() < end:
                for p in procs:
                    if not p.alive():
                        raise RuntimeError(f"{p.name} died:\n{p.tail()}")
                time.sleep(0.01)
        finally:
            sub.undeclare()
            supervisor.stop_all(procs)
    return {s: seen[s] - t0[s] for s in STAGES if s in seen}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="warm repetitions (median)")
    ap.add_argument("--json", metavar="FILE", default=None, help="default bench/results/startup.json")
    a = ap.parse_args(argv)
    print("== vdse bench: startup (compile cache empty, then warm; a stage until it serves)")
    print(machine_line())
    work = Path(tempfile.mkdtemp(prefix="vdse_startup_"))
    env = dict(os.environ, NUMBA_CACHE_DIR=str(work / "numba_cache"), PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.pop("NUMBA_DISABLE_JIT", None)
    py = sys.executable
    log = work / "log.csv"
    from vdse.pipeline.testing import short_log
    short_log(log, "serpentine", duration=1.0)
    replay = [py, "-m", "vdse", "replay", "--input", str(log), "--out", str(work / "replay")]
    imp = statistics.median(timed([py, "-c", "import vdse.cli"], env) for _ in range(a.runs))
    cold = timed(replay, env)
    warm = statistics.median(timed(replay, env) for _ in range(a.runs))
    ready_runs = [stage_ready(env, work) for _ in range(a.runs)]
    ready = {s: statistics.median(r[s] for r in ready_runs if s in r) for s in STAGES}
    print(f"import vdse.cli:                 {imp:6.2f} s")
    print(f"vdse replay, 1-s log, cold cache: {cold:6.2f} s (compiles every kernel)")
    print(f"vdse replay, 1-s log, warm cache: {warm:6.2f} s (median of {a.runs})")
    worst = max(ready.values())
    for s in STAGES:
        print(f"stage {s:<15} ready after {ready[s]:5.2f} s (warm cache, median of {a.runs})")
    print(f"slowest stage ready: {worst:.2f} s [target <= {TARGET_READY_S:g} s: "
          f"{'ok' if worst <= TARGET_READY_S else 'MISSED'}]")
    out = write_result("startup", {"import_s": imp, "replay_cold_s": cold, "replay_warm_s": warm,
                                   "stage_ready_s": ready, "stage_ready_max_s": worst,
                                   "target_ready_s": TARGET_READY_S, "runs": a.runs},
                       "python bench/startup.py " + " ".join(argv or sys.argv[1:]), a.json)
    print(f"figures: {out}")
    import shutil
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
