"""Every gap, everywhere: how the estimator recovers from a gap in its input (issue 18, target 1).

    python analysis/gap_sweep.py [--scenarios all] [--cars paper_car] [--rates 100] [--seed 0]
                                 [--gaps 0.1,0.8,2,10,60] [--every 1.0] [--out FILE]

A gap of G s starting at t0 (:func:`vdse.pipeline.faults.with_gap`: up to 2 s of samples dropped, t moved
on by the rest) is placed at every ``--every`` seconds of each scenario's log, for each G; the shipped
estimator (ASRCKF+SP, the car's vehicle file, :class:`vdse.estimator.Estimator`) replays the log with the
gap and without it. A case passes when no output is NaN and, from 2 s after the gap's end on, v_X stays
within 0.05 m/s of the run without the gap (the issue's target). Per case the script also records the
recovery time: from the gap's end until v_X stays within 0.05 m/s for good; and, against the truth, how much
larger the gapped run's v_X error is than the run's without the gap from 2 s after on (``excess``): where
v_X rests on an estimate that is itself uncertain (the kinematic reference at the end of an ABS stop, whose
accelerometer bias the gap's restart re-learns), two runs differ by that uncertainty without either being
worse, so a case that misses the first criterion may still pass this one (``passed_truth``).

Prints the failing cases and, per scenario, the cases, the failures and the 95th percentile and the largest
recovery time; writes them to ``analysis/results/gap_sweep.json`` (or ``--out``) with the machine
(vdse/benchinfo.py). The 1 kHz sweep of the docs: ``--cars all --rates 1000 --every 2 --out
analysis/results/gap_sweep_1khz.json``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import cliargs  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402
from vdse.estimator import Estimator  # noqa: E402
from vdse.pipeline.faults import with_gap  # noqa: E402

TOL = 0.05          # m/s, the target
SETTLE = 2.0        # s after the gap's end
DROPPED_MAX = 2.0   # s of samples dropped at most (a longer gap moves t on instead)


def recovery(t, vx, vx_ref, t_end):
    """The largest |v_X - v_X without the gap| from ``SETTLE`` s after the gap's end, and the time from the
    gap's end until the difference stays within ``TOL`` (0 if it never left it).

    Parameters
    ----------
    t, vx : arrays
        The run with the gap (its time and v_X).
    vx_ref : array
        v_X of the run without the gap at the same samples.
    t_end : float
        The gap's end in the gapped log's time [s].

    Returns
    -------
    (float, float)
        The error [m/s] and the recovery time [s].
    """
    after = t > t_end
    err = np.abs(vx - vx_ref)
    late = t > t_end + SETTLE
    worst = float(err[late].max()) if late.any() else float("nan")
    out = np.flatnonzero(after & (err > TOL))
    rec = float(t[out[-1]] - t_end) if out.size else 0.0
    return worst, rec


def excess_error(t, vx, vx_ref, truth, t_end):
    """How much larger |v_X - truth| is with the gap than without it, at worst, from ``SETTLE`` s after the
    gap's end [m/s] (negative: smaller everywhere).

    Parameters
    ----------
    t, vx : arrays
        The run with the gap (its time and v_X).
    vx_ref : array
        v_X of the run without the gap at the same samples.
    truth : array
        The true v_X at the same samples.
    t_end : float
        The gap's end in the gapped log's time [s].

    Returns
    -------
    float
    """
    late = t > t_end + SETTLE
    if not late.any():
        return float("nan")
    return float(np.max(np.abs(vx - truth)[late] - np.abs(vx_ref - truth)[late]))


def gapped_replay(log, vehicle_file, t0: float, gap: float):
    """The shipped estimator's replay of ``log`` with a gap of ``gap`` s at ``t0``
    (:func:`vdse.pipeline.faults.with_gap`, at most ``DROPPED_MAX`` s of samples dropped).

    Parameters
    ----------
    log : mapping of str to arrays
        A simulated log.
    vehicle_file : path or None
        The car's vehicle file.
    t0, gap : float
        The gap's start and length [s].

    Returns
    -------
    (dict, array)
        The replay's outputs and the indices of the log's samples that it kept.
    """
    gapped, keep = with_gap(log, float(t0), gap, DROPPED_MAX)
    return Estimator(vehicle_file=vehicle_file).replay(gapped), keep


def sweep(scenario: str, car: str, vehicle_file, rate: float, seed: int, gaps, every: float):
    """The cases of one log: a list of dicts (t0, gap, error, recovery, finite, passed)."""
    log = ev.simulate_cached(scenario, seed, rate, None, None, car)
    ref = Estimator(vehicle_file=vehicle_file).replay(log)
    t = np.asarray(log["t"])
    cases = []
    for t0 in np.arange(every, t[-1] - DROPPED_MAX - SETTLE - 0.5, every):
        for gap in gaps:
            est, keep = gapped_replay(log, vehicle_file, t0, gap)
            finite = all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in est.values())
            t_end = float(t0) + gap
            t_est, vx, vx_ref = np.asarray(est["t"]), np.asarray(est["vx"]), np.asarray(ref["vx"])[keep]
            err, rec = recovery(t_est, vx, vx_ref, t_end)
            excess = excess_error(t_est, vx, vx_ref, np.asarray(log["true_vx"])[keep], t_end)
            cases.append({"t0": float(t0), "gap": gap, "error": err, "recovery": rec, "excess": excess,
                          "finite": finite, "passed": bool(finite and err <= TOL),
                          "passed_truth": bool(finite and excess <= TOL)})
    return cases


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenarios", default="all")
    p.add_argument("--cars", default="paper_car")
    p.add_argument("--rates", default="100")
    p.add_argument("--seed", type=cliargs.integer(0, 10**6), default=0)
    p.add_argument("--gaps", default="0.1,0.8,2,10,60")
    p.add_argument("--every", type=float, default=1.0, help="a gap starts every this many seconds [s]")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="write the JSON here (default analysis/results/gap_sweep.json)")
    args = p.parse_args(argv)
    gaps = [float(g) for g in args.gaps.split(",")]
    rates = [float(r) for r in args.rates.split(",")]
    print(machine_line())
    groups, failing = [], []
    for scenario in ev.select_scenarios(args.scenarios):
        for car, vf in ev.select_cars(args.cars).items():
            for rate in rates:
                cases = sweep(scenario, car, vf, rate, args.seed, gaps, args.every)
                rec = np.array([c["recovery"] for c in cases])
                bad = [c for c in cases if not c["passed"]]
                g = {"scenario": scenario, "car": car, "rate": rate, "cases": len(cases), "failed": len(bad),
                     "failed_truth": sum(not c["passed_truth"] for c in cases),
                     "recovery_p95": float(np.percentile(rec, 95)) if rec.size else None,
                     "recovery_max": float(rec.max()) if rec.size else None}
                groups.append(g)
                failing += [{"scenario": scenario, "car": car, "rate": rate, **c} for c in bad]
                print(f"{scenario:24s} {car:10s} {rate:6g} Hz: {len(cases) - len(bad)}/{len(cases)} pass, "
                      f"recovery p95 {g['recovery_p95']:.2f} s, max {g['recovery_max']:.2f} s; against the truth "
                      f"{len(cases) - g['failed_truth']}/{len(cases)}", flush=True)
                for c in bad:
                    print(f"    gap {c['gap']:g} s at {c['t0']:g} s: v_X {c['error']:.3f} m/s off 2 s after, "
                          f"back after {c['recovery']:.2f} s{'' if c['finite'] else ', NaN'}; error against the "
                          f"truth {c['excess']:+.3f} m/s beside the run without the gap")
    total = sum(g["cases"] for g in groups)
    passed = total - sum(g["failed"] for g in groups)
    passed_truth = total - sum(g["failed_truth"] for g in groups)
    print(f"{passed} of {total} cases within {TOL} m/s of the run without the gap from {SETTLE:g} s after it")
    print(f"{passed_truth} of {total} cases whose v_X error against the truth is at most {TOL} m/s larger than "
          f"without the gap from {SETTLE:g} s after it")
    write_analysis(__file__, {"passed": passed, "passed_truth": passed_truth, "cases": total,
                              "tolerance_mps": TOL, "settle_s": SETTLE,
                              "gaps_s": gaps, "every_s": args.every, "seed": args.seed, "groups": groups,
                              "failing": failing}, argv, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
