"""Why the yaw-rate target ("RMSE below the gyro's noise", issue 15) is missed, and the feedback target on
straight braking: the gyro's per-run offset.

    python analysis/yaw_rate_floor.py [--scenarios evaluation] [--cars paper_car,suv] [--rates 100,1000]
                                      [--seeds 10] [--jobs N]

The simulated yaw-rate sensor (services/sensor_sim/sensors.py) reads ``truth + offset + white noise``,
quantised; the offset is drawn once per run (1-sigma 0.2 deg/s, the white noise 0.3 deg/s RMS per sample),
as a real gyro's turn-on bias is. The state filter estimates the offset (a state of its own, services/
state_ckf/core.py, "Gyro offset"), but while the car moves only through references of the yaw rate that carry
their own per-run errors of the same size (a_y / v_x: the accelerometer's offset, 0.05 m/s^2 / 20 m/s =
0.14 deg/s; the steering-model yaw rate: the steering-angle offset, 0.5 deg at the wheel rim ~ 0.25 deg/s at
20 m/s; the left-right wheel-speed difference: a 0.5 % rolling-radius difference ~ 3.8 deg/s at 20 m/s over
a 1.5 m track), so it learns the offset to about their size. Only standstill tells it exactly (the yaw rate
is then zero), and most evaluation scenarios start at speed and end before or at the stop.

Per scenario, car, rate and seed the script replays the shipped estimator (ASRCKF+SP, each car's vehicle
file) on the log twice:

* ``as logged``: the log as `vdse evaluate` replays it;
* ``offset known``: the same log with the gyro's true offset of that run subtracted from the yaw-rate column
  (what a gyro calibrated at standstill, or by the end-of-line test, would give), replayed by a filter that
  takes the gyro for r (``yaw_rate_offset_std = 0``: nothing left to learn);

and prints the offset, both yaw-rate RMSEs and the target; the RMSE as logged is about
sqrt(offset left^2 + filtered noise^2). The offset also reaches the sideslip (v_Y' = a_Y - r v_X leans by
the yaw-rate error times v_X, and softer tires need a larger v_Y to explain it), more so the lower the
friction fed back: so each run is also replayed without the friction feedback (``ASRCKF no-fb``), and per
group the ratio of the seed-mean beta RMSE with and without feedback (the ``feedback`` target of
`vdse evaluate`, at most 1.05) is given as logged and with the offset known. The figures are written to
``analysis/results/yaw_rate_floor.json`` with the machine (vdse/benchinfo.py).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vdse import evaluation as ev  # noqa: E402
from analysis.replays import add_replay_arguments, replay_jobs, replay_metrics, run_jobs  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402

GYRO_NOISE = math.radians(0.3)      # the target: the simulated gyro's white noise, RMS [rad/s]
METHOD = "ASRCKF+SP"
NO_FEEDBACK = "ASRCKF no-fb"
FEEDBACK_MAX = 1.05                 # vdse evaluate's feedback target: own mu at most 5 % worse than none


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


def state_rmse(log, vehicle_file, method: str = METHOD, offset_known: bool = False) -> tuple[float, float]:
    """``method``'s yaw-rate RMSE [rad/s] and beta RMSE [deg] on ``log`` (:func:`analysis.replays.replay_metrics`);
    with ``offset_known`` (the log's yaw rate corrected by the caller) the filter takes the gyro for r, with no
    offset state (``yaw_rate_offset_std = 0``)."""
    overrides = {"yaw_rate_offset_std": 0.0} if offset_known else None
    st = replay_metrics(log, vehicle_file, method, overrides)["state"]
    return st["yaw_rate_rmse"], st["beta_rmse_deg"]


def one_run(job) -> dict:
    """One log (scenario, car, vehicle file, rate, seed) replayed as logged and with its offset known, each
    with and without the friction feedback: its row of the JSON."""
    name, car, vfile, rate, seed = job
    log = ev.simulate_cached(name, seed=seed, rate_hz=rate, car=car)
    off = gyro_offset(log)
    known_log = {**log, "yaw_rate": np.asarray(log["yaw_rate"]) - off}
    logged, beta = state_rmse(log, vfile)
    known, beta_known = state_rmse(known_log, vfile, offset_known=True)
    _, beta_off = state_rmse(log, vfile, NO_FEEDBACK)
    _, beta_off_known = state_rmse(known_log, vfile, NO_FEEDBACK, offset_known=True)
    return {"scenario": name, "car": car, "rate_hz": rate, "seed": seed,
            "offset_deg_s": math.degrees(off), "rmse_deg_s": math.degrees(logged),
            "rmse_offset_known_deg_s": math.degrees(known),
            "beta_deg": beta, "beta_no_feedback_deg": beta_off,
            "beta_offset_known_deg": beta_known, "beta_no_feedback_offset_known_deg": beta_off_known}


def _mean(rows, key):
    return float(np.mean([r[key] for r in rows]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_replay_arguments(ap)
    a = ap.parse_args(argv)
    jobs, seeds = replay_jobs(a)
    print(machine_line())
    print(f"target: yaw-rate RMSE <= {math.degrees(GYRO_NOISE):.2f} deg/s (the gyro's white noise); {METHOD}")
    print(f"{'scenario':24s} {'car':10s} {'rate':>6s} {'seed':>4s} {'offset':>8s} {'as logged':>10s} "
          f"{'offset known':>12s}   [deg/s]; beta RMSE with / without feedback, as logged and offset known [deg]")
    rows, groups = run_jobs(one_run, jobs, a.jobs, lambda r: print(
        f"{r['scenario']:24s} {r['car']:10s} {r['rate_hz']:6.0f} {r['seed']:4d} {r['offset_deg_s']:+8.3f} "
        f"{r['rmse_deg_s']:10.3f} {r['rmse_offset_known_deg_s']:12.3f}   "
        f"{r['beta_deg']:.4f} / {r['beta_no_feedback_deg']:.4f}, "
        f"{r['beta_offset_known_deg']:.4f} / {r['beta_no_feedback_offset_known_deg']:.4f}", flush=True))
    target = math.degrees(GYRO_NOISE)
    summary = []
    for (name, car, rate), rs in groups.items():
        worst = max(r["rmse_deg_s"] for r in rs)
        worst_known = max(r["rmse_offset_known_deg_s"] for r in rs)
        fb = _mean(rs, "beta_deg") / _mean(rs, "beta_no_feedback_deg")
        fb_known = _mean(rs, "beta_offset_known_deg") / _mean(rs, "beta_no_feedback_offset_known_deg")
        summary.append({"scenario": name, "car": car, "rate_hz": rate, "seeds": len(rs),
                        "worst_rmse_deg_s": worst, "worst_rmse_offset_known_deg_s": worst_known,
                        "worst_abs_offset_deg_s": max(abs(r["offset_deg_s"]) for r in rs),
                        "feedback_beta_ratio": fb, "feedback_beta_ratio_offset_known": fb_known})
        if fb > FEEDBACK_MAX or fb_known > FEEDBACK_MAX:
            print(f"feedback: {name} / {car} / {rate:g} Hz: beta with / without feedback {fb:.3f} as logged, "
                  f"{fb_known:.3f} with the offset known")
    n = len(summary)
    met = sum(s["worst_rmse_deg_s"] <= target for s in summary)
    met_known = sum(s["worst_rmse_offset_known_deg_s"] <= target for s in summary)
    fb_met = sum(s["feedback_beta_ratio"] <= FEEDBACK_MAX for s in summary)
    fb_met_known = sum(s["feedback_beta_ratio_offset_known"] <= FEEDBACK_MAX for s in summary)
    print(f"worst of {len(seeds)} seeds below {target:.2f} deg/s: as logged {met} of {n} groups, "
          f"offset known {met_known} of {n}")
    print(f"beta with feedback at most {FEEDBACK_MAX:g} x without (seed mean): as logged {fb_met} of {n} groups, "
          f"offset known {fb_met_known} of {n}")
    figures = {"target_deg_s": target, "method": METHOD, "groups_met": met, "groups_met_offset_known": met_known,
               "feedback_max": FEEDBACK_MAX, "feedback_groups_met": fb_met,
               "feedback_groups_met_offset_known": fb_met_known,
               "groups": n, "summary": summary, "runs": rows}
    write_analysis(__file__, figures, argv, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
