"""The same accuracy on a bus whose samples do not come at a fixed rate (issue 15: "converted at the sample
time that the log or the bus has, non-uniform too").

    python analysis/jittered_rate.py [--scenarios evaluation] [--cars all] [--seeds 10] [--jobs N]
                                     [--min-step-ms 1] [--max-step-ms 9]

`vdse evaluate` replays logs at fixed rates (100, 300, 1000 Hz). A CAN or Ethernet bus delivers the ESC's
frames with jitter, and a logger drops some. Per scenario, car and seed the script takes the 1 kHz log and
keeps the samples at intervals drawn uniformly from ``--min-step-ms`` .. ``--max-step-ms`` (whole
milliseconds, one seeded draw per run: ``numpy.random.Generator(PCG64(JITTER_SEED + seed))``; the default
1-9 ms averages 5 ms, 200 Hz, a rate the estimator was never evaluated at, with steps that vary by 9x from
one sample to the next), every column with them (the truth too). It replays the shipped estimator
(ASRCKF+SP, each car's vehicle file, no constant changed) on that log and on the uniform 100 Hz and 1 kHz
logs of the same seed, and prints per group the worst seed's v_X, beta and yaw-rate RMSE (as `vdse evaluate`
computes them, :func:`analysis.replays.replay_metrics`) and the ratio of the jittered log's to the worse of
the two uniform ones (1 kHz's "no more than 25 % worse" bar, ``RATIO_MAX``). The figures go to
``analysis/results/jittered_rate.json`` with the machine (vdse/benchinfo.py).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import cliargs  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from analysis.replays import add_replay_arguments, replay_jobs, replay_metrics, run_jobs  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402

METHOD = "ASRCKF+SP"
JITTER_SEED = 1000          # the jitter's generator: PCG64(JITTER_SEED + the run's sensor seed)
RATIO_MAX = 1.25            # issue 15: the 1 kHz figures no more than 25 % worse than the 100 Hz ones
KEYS = (("vx_rmse", "vx", "m/s"), ("beta_rmse_deg", "beta", "deg"), ("yaw_rate_rmse", "yaw_rate", "rad/s"))


def jittered_indices(n: int, min_step: int, max_step: int, seed: int) -> np.ndarray:
    """Indices into a 1 kHz log of n samples, 0 first, at steps drawn uniformly from min_step..max_step.

    Parameters
    ----------
    n : int
        Samples in the log.
    min_step, max_step : int
        The shortest and longest step, in samples of the log (ms at 1 kHz), 1 <= min_step <= max_step.
    seed : int
        The generator's seed (``PCG64(seed)``).

    Returns
    -------
    numpy.ndarray of int
    """
    rng = np.random.Generator(np.random.PCG64(seed))
    steps = rng.integers(min_step, max_step + 1, size=n // min_step + 1)
    idx = np.concatenate(([0], np.cumsum(steps)))
    return idx[idx < n]


def jittered_log(log, min_step: int, max_step: int, seed: int) -> dict:
    """``log`` (every column, the truth too) at the samples of :func:`jittered_indices`.

    Parameters
    ----------
    log : mapping of str to arrays
        A 1 kHz log.
    min_step, max_step, seed
        As :func:`jittered_indices`.

    Returns
    -------
    dict of str to numpy.ndarray
    """
    idx = jittered_indices(len(log["t"]), min_step, max_step, seed)
    return {k: np.asarray(v)[idx] for k, v in log.items()}


def one_run(job) -> dict:
    """One scenario, car and seed: the jittered log and the uniform 100 Hz and 1 kHz logs, replayed."""
    name, car, vfile, (min_step, max_step), seed = job
    row = {"scenario": name, "car": car, "rate_hz": 0.0, "seed": seed}
    fast = ev.simulate_cached(name, seed=seed, rate_hz=1000.0, car=car)
    jit = jittered_log(fast, min_step, max_step, JITTER_SEED + seed)
    dt = np.diff(jit["t"])
    row["mean_rate_hz"] = float(1.0 / dt.mean())
    row["step_ms"] = [float(1e3 * dt.min()), float(1e3 * dt.max())]
    for tag, lg in (("jittered", jit), ("uniform_1000", fast),
                    ("uniform_100", ev.simulate_cached(name, seed=seed, rate_hz=100.0, car=car))):
        st = replay_metrics(lg, vfile, METHOD)["state"]
        for key, short, _ in KEYS:
            row[f"{short}_{tag}"] = st[key]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_replay_arguments(ap)
    ap.add_argument("--min-step-ms", type=cliargs.integer(1, 100), default=1)
    ap.add_argument("--max-step-ms", type=cliargs.integer(1, 100), default=9)
    a = ap.parse_args(argv)
    if a.max_step_ms < a.min_step_ms:
        ap.error("--max-step-ms must be at least --min-step-ms")
    a.rates = "1000"
    jobs, seeds = replay_jobs(a)
    jobs = [(n, c, v, (a.min_step_ms, a.max_step_ms), s) for n, c, v, _, s in jobs]
    print(machine_line())
    print(f"{METHOD} on 1 kHz logs kept at steps of {a.min_step_ms}-{a.max_step_ms} ms (drawn per run), "
          "against the uniform 100 Hz and 1 kHz logs of the same seed")
    print(f"{'scenario':24s} {'car':10s} {'seed':>4s} {'rate':>6s}  v_X jittered / 1 kHz / 100 Hz [m/s]   "
          "beta [deg]")
    rows, groups = run_jobs(one_run, jobs, a.jobs, lambda r: print(
        f"{r['scenario']:24s} {r['car']:10s} {r['seed']:4d} {r['mean_rate_hz']:6.1f}  "
        f"{r['vx_jittered']:.4f} / {r['vx_uniform_1000']:.4f} / {r['vx_uniform_100']:.4f}   "
        f"{r['beta_jittered']:.3f} / {r['beta_uniform_1000']:.3f} / {r['beta_uniform_100']:.3f}", flush=True))
    summary = []
    for (name, car, _), rs in groups.items():
        s = {"scenario": name, "car": car, "seeds": len(rs)}
        for _, short, _ in KEYS:
            worst = {tag: max(r[f"{short}_{tag}"] for r in rs) for tag in ("jittered", "uniform_1000", "uniform_100")}
            s[short] = worst
            s[f"{short}_ratio"] = worst["jittered"] / max(worst["uniform_1000"], worst["uniform_100"])
        summary.append(s)
    print(f"\nworst of {len(seeds)} seeds; ratio = jittered / the worse of the uniform 100 Hz and 1 kHz")
    for s in summary:
        print(f"{s['scenario']:24s} {s['car']:10s} "
              + "  ".join(f"{short} {s[short]['jittered']:.4f} {unit} (x{s[short + '_ratio']:.2f})"
                          for _, short, unit in KEYS))
    n = len(summary)
    met = {short: sum(s[f"{short}_ratio"] <= RATIO_MAX for s in summary) for _, short, _ in KEYS}
    print("ratio <= %.2f: " % RATIO_MAX + ", ".join(f"{short} {met[short]} of {n} groups" for _, short, _ in KEYS))
    figures = {"method": METHOD, "step_ms": [a.min_step_ms, a.max_step_ms], "jitter_seed": JITTER_SEED,
               "ratio_max": RATIO_MAX, "groups": n, "ratio_met": met, "summary": summary, "runs": rows}
    write_analysis(__file__, figures, argv, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
