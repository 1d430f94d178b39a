"""Why the yaw-rate target ("RMSE below the gyro's noise", issue 15) is missed: the gyro's per-run offset.

    python analysis/yaw_rate_floor.py [--scenarios evaluation] [--cars paper_car,suv] [--rates 100,1000]
                                      [--seeds 10]

The simulated yaw-rate sensor (services/sensor_sim/sensors.py) reads ``truth + offset + white noise``,
quantised; the offset is drawn once per run (1-sigma 0.2 deg/s, the white noise 0.3 deg/s RMS per sample),
as a real gyro's turn-on bias is. Nothing the estimator measures while the car moves separates a constant
gyro offset from the yaw rate itself: the other yaw references carry their own per-run errors of the same
size (a_y / v_x: the accelerometer's offset, 0.05 m/s^2 / 20 m/s = 0.14 deg/s; the steering-model yaw rate:
the steering-angle offset, 0.5 deg at the wheel rim ~ 0.25 deg/s at 20 m/s; the left-right wheel-speed
difference: a 0.5 % rolling-radius difference ~ 3.8 deg/s at 20 m/s over a 1.5 m track). Only standstill
tells it (the yaw rate is then zero), and the evaluation scenarios start at speed.

Per scenario, car, rate and seed the script replays the shipped estimator (ASRCKF+SP, each car's vehicle
file) on the log twice:

* ``as logged``: the log as `vdse evaluate` replays it;
* ``offset known``: the same log with the gyro's true offset of that run subtracted from the yaw-rate column
  (what a gyro calibrated at standstill, or by the end-of-line test, would give);

and prints the offset, both yaw-rate RMSEs and the target. The RMSE as logged is about
sqrt(offset^2 + filtered noise^2): the filter passes a constant offset through (its mean error equals the
offset), so with a 0.2 deg/s 1-sigma offset a run exceeds 0.3 deg/s with a probability of 13 %, and the worst
of 10 seeds does in 76 % of evaluations, whatever the filter. The figures are written to
``analysis/results/yaw_rate_floor.json`` with the machine (vdse/benchinfo.py).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import cliargs  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse import metrics as vm  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402

GYRO_NOISE = math.radians(0.3)      # the target: the simulated gyro's white noise, RMS [rad/s]
METHOD = "ASRCKF+SP"


def gyro_offset(log) -> float:
    """The run's gyro offset [rad/s]: the mean of measured minus true yaw rate (the white noise and the
    quantisation average out to well below 0.01 deg/s over a log).

    Parameters
    ----------
    log : mapping of str to arrays
        A simulated log with ``yaw_rate`` and ``true_yaw_rate``.

    Returns
    -------
    float
    """
    return float(np.mean(np.asarray(log["yaw_rate"]) - np.asarray(log["true_yaw_rate"])))


def yaw_rate_rmse(log, vehicle_file) -> float:
    """The estimator's yaw-rate RMSE [rad/s] on ``log``, as `vdse evaluate` computes it."""
    est = ev.run_method(log, METHOD, vehicle_file=vehicle_file)
    return vm.compute_metrics(est, log)["state"]["yaw_rate_rmse"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="evaluation")
    ap.add_argument("--cars", default="all")
    ap.add_argument("--rates", default="100,1000", help="comma-separated log rates [Hz]")
    ap.add_argument("--seeds", type=cliargs.integer(1, 1000), default=len(ev.SEEDS), metavar="N",
                    help="sensor-noise seeds 0..N-1 (as vdse evaluate)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    scenarios = ev.select_scenarios(a.scenarios)
    cars = ev.select_cars(a.cars)
    rates = [float(r) for r in a.rates.split(",")]
    seeds = list(range(a.seeds))
    print(machine_line())
    print(f"target: yaw-rate RMSE <= {math.degrees(GYRO_NOISE):.2f} deg/s (the gyro's white noise); {METHOD}")
    print(f"{'scenario':24s} {'car':10s} {'rate':>6s} {'seed':>4s} {'offset':>8s} {'as logged':>10s} "
          f"{'offset known':>12s}   [deg/s]")
    rows = []
    for name in scenarios:
        for car, vfile in cars.items():
            for rate in rates:
                for seed in seeds:
                    log = ev.simulate_cached(name, seed=seed, rate_hz=rate, car=car)
                    off = gyro_offset(log)
                    logged = yaw_rate_rmse(log, vfile)
                    known = yaw_rate_rmse({**log, "yaw_rate": np.asarray(log["yaw_rate"]) - off}, vfile)
                    rows.append({"scenario": name, "car": car, "rate_hz": rate, "seed": seed,
                                 "offset_deg_s": math.degrees(off), "rmse_deg_s": math.degrees(logged),
                                 "rmse_offset_known_deg_s": math.degrees(known)})
                    print(f"{name:24s} {car:10s} {rate:6.0f} {seed:4d} {math.degrees(off):+8.3f} "
                          f"{math.degrees(logged):10.3f} {math.degrees(known):12.3f}", flush=True)
    target = math.degrees(GYRO_NOISE)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["car"], r["rate_hz"]), []).append(r)
    summary = []
    for (name, car, rate), rs in groups.items():
        worst = max(r["rmse_deg_s"] for r in rs)
        worst_known = max(r["rmse_offset_known_deg_s"] for r in rs)
        summary.append({"scenario": name, "car": car, "rate_hz": rate, "seeds": len(rs),
                        "worst_rmse_deg_s": worst, "worst_rmse_offset_known_deg_s": worst_known,
                        "worst_abs_offset_deg_s": max(abs(r["offset_deg_s"]) for r in rs)})
    n = len(summary)
    met = sum(s["worst_rmse_deg_s"] <= target for s in summary)
    met_known = sum(s["worst_rmse_offset_known_deg_s"] <= target for s in summary)
    print(f"worst of {len(seeds)} seeds below {target:.2f} deg/s: as logged {met} of {n} groups, "
          f"offset known {met_known} of {n}")
    figures = {"target_deg_s": target, "method": METHOD, "groups_met": met, "groups_met_offset_known": met_known,
               "groups": n, "summary": summary, "runs": rows}
    write_analysis(__file__, figures, argv, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
