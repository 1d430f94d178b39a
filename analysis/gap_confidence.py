"""How much v_X claims to know after the gaps it does not recover from: the gap sweep's misses replayed, the
error against the truth beside the state message's ``vx_std``.

    python analysis/gap_confidence.py [--sweep analysis/results/gap_sweep.json] [--out FILE]

For every failing case of a gap sweep (``analysis/gap_sweep.py``'s JSON: scenario, car, rate, t0, gap), the
log with that gap is replayed as the sweep replays it (seed and rate from the sweep, each car's vehicle
file). From 2 s after the gap's end on, the sample with the largest |v_X - true v_X| is taken, and its
z = |error| / ``vx_std``; the same for the run without the gap (its largest error from 2 s on). A consistent filter keeps z below 3 on all but ~0.3 % of its samples. A case with z
far above that is an estimate that is wrong and says it is sure. Prints per scenario and car the cases, the
largest error, the median and largest z, and the share with z > 3; writes them to
``analysis/results/gap_confidence.json`` (or ``--out``) with the machine (vdse/benchinfo.py).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.gap_sweep import SETTLE, gapped_replay  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402
from vdse.estimator import Estimator  # noqa: E402

Z_BOUND = 3.0       # |error| / std beyond which a consistent filter's sample is rare (0.3 %)


def settled_errors(est, truth_vx, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    """|v_X - truth| and the ``vx_std`` stated with it at every sample from ``SETTLE`` s after ``t_end`` on.

    Parameters
    ----------
    est : mapping of str to arrays
        The replay's outputs (``t``, ``vx``, ``vx_std``).
    truth_vx : array
        The true v_X at the same samples.
    t_end : float
        The gap's end [s].

    Returns
    -------
    (array, array)
        The errors [m/s] and the standard deviations [m/s] (empty when the log ends before).
    """
    late = np.asarray(est["t"]) > t_end + SETTLE
    err = np.abs(np.asarray(est["vx"]) - np.asarray(truth_vx))[late]
    return err, np.asarray(est["vx_std"])[late]


def worst_z(est, truth_vx, t_end: float) -> tuple[float, float, float]:
    """The largest error of :func:`settled_errors`, the ``vx_std`` stated with it, and their ratio z.

    Returns
    -------
    (float, float, float)
        The error [m/s], the standard deviation [m/s] and z (nan when the log ends before).
    """
    err, std = settled_errors(est, truth_vx, t_end)
    if not err.size:
        return float("nan"), float("nan"), float("nan")
    i = int(np.argmax(err))
    return float(err[i]), float(std[i]), float(err[i] / std[i]) if std[i] > 0.0 else float("inf")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sweep", default=str(Path(__file__).resolve().parent / "results" / "gap_sweep.json"),
                   help="a gap sweep's JSON (default analysis/results/gap_sweep.json)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="write the JSON here (default analysis/results/gap_confidence.json)")
    args = p.parse_args(argv)
    sweep = json.loads(Path(args.sweep).read_text())
    fig = sweep.get("figures", sweep)
    print(machine_line())
    cars = ev.shipped_cars()
    logs: dict = {}
    cases = []
    for c in fig["failing"]:
        key = (c["scenario"], c["car"], c["rate"])
        if key not in logs:
            logs[key] = ev.simulate_cached(c["scenario"], fig["seed"], c["rate"], None, None, c["car"])
        log = logs[key]
        est, keep = gapped_replay(log, cars[c["car"]], c["t0"], c["gap"])
        err, std, z = worst_z(est, np.asarray(log["true_vx"])[keep], c["t0"] + c["gap"])
        cases.append({"scenario": c["scenario"], "car": c["car"], "rate": c["rate"], "t0": c["t0"],
                      "gap": c["gap"], "error": err, "vx_std": std, "z": z})
    groups = []
    for key in dict.fromkeys((c["scenario"], c["car"], c["rate"]) for c in cases):
        zs = np.array([c["z"] for c in cases if (c["scenario"], c["car"], c["rate"]) == key])
        errs = [c["error"] for c in cases if (c["scenario"], c["car"], c["rate"]) == key]
        log = logs[key]
        e0, _, z0 = worst_z(Estimator(vehicle_file=cars[key[1]]).replay(log), log["true_vx"], 0.0)
        g = {"scenario": key[0], "car": key[1], "rate": key[2], "cases": int(zs.size),
             "error_max": float(max(errs)), "z_median": float(np.median(zs)), "z_max": float(zs.max()),
             "share_z_above_bound": float(np.mean(zs > Z_BOUND)), "without_gap_error_max": e0,
             "without_gap_z": z0}
        groups.append(g)
        print(f"{key[0]:24s} {key[1]:10s} {key[2]:6g} Hz: {g['cases']:3d} misses, error up to "
              f"{g['error_max']:.3f} m/s, z median {g['z_median']:.1f}, max {g['z_max']:.1f}, "
              f"z > {Z_BOUND:g} in {100 * g['share_z_above_bound']:.0f} %; without the gap: error up to "
              f"{e0:.3f} m/s, z {z0:.1f} there", flush=True)
    above = sum(c["z"] > Z_BOUND for c in cases)
    print(f"{above} of {len(cases)} missed cases state a vx_std under a third of their error")
    write_analysis(__file__, {"sweep": Path(args.sweep).name, "settle_s": SETTLE, "z_bound": Z_BOUND,
                              "cases": len(cases), "z_above_bound": int(above), "groups": groups,
                              "failing": cases}, argv, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
