"""Why the friction interval's coverage target (>= 90 % per wheel, worst of the seeds; issue 16) is missed on
a few wheel-runs of a long ABS stop on ice: the torque report's per-run gain error, drawn as the sensor
model states it.

    python analysis/interval_calibration.py [--scenarios abs_split_mu_brake,abs_curve_low_mu_patch]
                                            [--cars paper_car,suv] [--rates 100,300,1000] [--seeds 10] [--jobs N]

The simulated torque report (services/sensor_sim/sensors.py) reads ``g x truth + noise`` with a gain g drawn
once per run and wheel (1-sigma ``torque_gain_error`` = 1.5 %); the friction stage counts that error as
``force_std`` = 1.5 %, one that does not average (services/mu_sp/core.py, "Errors that do not average"). At
and beyond the tire's peak (ABS on ice) mu follows the force one to one, so a run whose gain is off by
2.4 sigma reads mu off by ~3.7 % from the gain alone, and with the tire model's share (the combined slip
under ABS, ~-3 %) the whole stop lies outside the 90 % interval. That is what a 90 % interval is: with a
per-run error, coverage is all or nothing per run, and the worst of 40 wheel-runs is a 1-in-40 draw, beyond
the interval's 1-in-10.

Per scenario, car, rate and seed the script replays the shipped estimator (ASRCKF+SP, each car's vehicle
file) on the log twice:

* ``as logged``: the log as `vdse evaluate` replays it (its interval coverage per wheel, as `vdse evaluate`
  counts it);
* ``gain 0``: the same run simulated with ``torque_gain_error = 0`` (every other draw of the seed the same:
  the sensor model draws the gains either way), so only the gains differ.

It prints each wheel-run below 90 % with its gain (from the two logs' torque columns: the least-squares
ratio over the samples above 50 N m) in sigma units and its coverage without the gain error, and a count:
wheel-runs below 90 % as logged and with the gains 0. Figures to ``analysis/results/interval_calibration.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.params import WHEELS  # noqa: E402
from services.sensor_sim import core as sim  # noqa: E402
from services.sensor_sim.sensors import SensorParams  # noqa: E402
from analysis.replays import add_replay_arguments, replay_jobs, replay_metrics, run_jobs  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402

COVERAGE_TARGET = 0.90              # vdse evaluate's mu_coverage bar
METHOD = "ASRCKF+SP"
DEFAULT_SCENARIOS = "abs_split_mu_brake,abs_curve_low_mu_patch"
TORQUE_MIN = 50.0                   # [N m]: samples whose torque tells the gain


def coverage(log, vehicle_file) -> dict[str, float | None]:
    """ASRCKF+SP's interval coverage per wheel on ``log`` (:func:`analysis.replays.replay_metrics`)."""
    m = replay_metrics(log, vehicle_file, METHOD)["mu"]
    return {w: m[w].get("interval_coverage") for w in WHEELS}


def gain_error(logged, gain_free) -> dict[str, float]:
    """Each wheel's torque gain error of the run, g - 1: the least-squares ratio of the logged torque to the
    same run's without gain errors, over the samples above :data:`TORQUE_MIN`.

    Parameters
    ----------
    logged, gain_free : mapping of str to arrays
        The same run as logged and simulated with ``torque_gain_error = 0``.

    Returns
    -------
    dict of str to float
    """
    out = {}
    for w in WHEELS:
        a, b = np.asarray(logged[f"torque_{w}"]), np.asarray(gain_free[f"torque_{w}"])
        use = np.abs(b) > TORQUE_MIN
        out[w] = float(np.dot(a[use], b[use]) / np.dot(b[use], b[use]) - 1.0) if use.any() else float("nan")
    return out


def one_run(job) -> dict:
    """One run (scenario, car, vehicle file, rate, seed) as logged and with its gains 0: its row of the JSON."""
    name, car, vfile, rate, seed = job
    log = ev.simulate_cached(name, seed=seed, rate_hz=rate, car=car)
    no_gain = dataclasses.replace(SensorParams(), torque_gain_error=0.0)
    free = sim.run_plant(name, rate_hz=rate, seed=seed, sensors=no_gain, car=car).log
    return {"scenario": name, "car": car, "rate_hz": rate, "seed": seed, "gain_error": gain_error(log, free),
            "coverage": coverage(log, vfile), "coverage_gain_0": coverage(free, vfile)}


def _below(c) -> bool:
    return c is not None and c < COVERAGE_TARGET


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_replay_arguments(ap, DEFAULT_SCENARIOS)
    ap.set_defaults(rates="100,300,1000")
    a = ap.parse_args(argv)
    jobs, seeds = replay_jobs(a)
    sigma = SensorParams().torque_gain_error
    print(machine_line())
    print(f"target: interval coverage >= {COVERAGE_TARGET:.0%} per wheel, worst of {len(seeds)} seeds; {METHOD}; "
          f"torque gain 1-sigma {sigma:.1%}")

    def show(r):
        for w in WHEELS:
            c, c0 = r["coverage"][w], r["coverage_gain_0"][w]
            if _below(c) or _below(c0):
                g = r["gain_error"][w]
                print(f"{r['scenario']:24s} {r['car']:10s} {r['rate_hz']:5.0f} Hz seed {r['seed']:2d} {w}: gain "
                      f"{g:+.2%} ({g / sigma:+.1f} sigma), coverage {c:.3f} as logged, {c0:.3f} with the gains 0",
                      flush=True)

    rows, groups = run_jobs(one_run, jobs, a.jobs, show)
    n = sum(c is not None for r in rows for c in r["coverage"].values())
    miss = sum(_below(c) for r in rows for c in r["coverage"].values())
    miss0 = sum(_below(c) for r in rows for c in r["coverage_gain_0"].values())
    zmax = max(abs(g) for r in rows for g in r["gain_error"].values() if np.isfinite(g)) / sigma
    print(f"wheel-runs below {COVERAGE_TARGET:.0%}: {miss} of {n} as logged, {miss0} of {n} with the gains 0 "
          f"(largest gain drawn {zmax:.1f} sigma)")
    figures = {"target": COVERAGE_TARGET, "method": METHOD, "torque_gain_sigma": sigma, "wheel_runs": n,
               "below_target": miss, "below_target_gain_0": miss0, "largest_gain_sigma": zmax, "runs": rows}
    write_analysis(__file__, figures, argv, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
