"""Why the v_X target (RMSE <= 0.05 m/s, issue 15) is missed where every wheel slips for seconds: the
accelerometer's per-run offset, as far as a short stop can teach it.

    python analysis/accel_bias_floor.py [--scenarios tcs_ice_pull_away,mu_step_braking,abs_split_mu_brake]
                                        [--cars paper_car,suv] [--rates 100,1000] [--seeds 10] [--jobs N]

While TCS or ABS works all four wheels, no wheel tells v_X; the state filter's kinematic reference
(services/state_ckf/core.py, "Kinematic reference") integrates the longitudinal accelerometer, less its bias
b. The simulated accelerometer (services/sensor_sim/sensors.py) reads ``truth + offset + white noise``,
quantised, the offset drawn once per run (1-sigma 0.05 m/s^2, the noise 0.08 m/s^2 RMS per sample). The
reference learns b at a stop (there a_X reads b alone) and while a wheel rolls freely; a stop of T_s
seconds teaches it to about sigma_a sqrt(tau_m / T_s) (0.01 m/s^2 for the 0.7 s at the start of
``tcs_ice_pull_away``), and that error, integrated over t seconds of slip, is b_err t of v_X (0.1 m/s after
10 s).

Per scenario, car, rate and seed the script replays the shipped estimator (ASRCKF+SP, each car's vehicle
file) on the log twice:

* ``as logged``: the log as `vdse evaluate` replays it;
* ``offset known``: the same log with the accelerometer's offset of that run subtracted from the a_X column
  (what an accelerometer calibrated at the end of line, or a bias kept from the stops of a previous drive,
  would give), replayed by a filter that knows the bias is 0 (``accel_offset_std = 0``,
  ``accel_bias_drift = 0``: nothing left to learn).

The offset of a run is the mean over the log of the measured a_X less the true one (d v_X/dt - r v_Y of the
truth columns, differentiated numerically: the white noise's mean, 0.08 / sqrt(n) m/s^2, and the
differentiation leave ~0.002 m/s^2 at 100 Hz). It prints both v_X RMSEs against the target and writes
``analysis/results/accel_bias_floor.json`` with the machine (vdse/benchinfo.py).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vdse import evaluation as ev  # noqa: E402
from analysis.replays import add_replay_arguments, replay_jobs, replay_metrics, run_jobs  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402

VX_TARGET = 0.05                    # [m/s], vdse evaluate's vx_rmse bar
METHOD = "ASRCKF+SP"
DEFAULT_SCENARIOS = "tcs_ice_pull_away,mu_step_braking,abs_split_mu_brake"


def accel_offset(log) -> float:
    """The run's longitudinal accelerometer offset [m/s^2]: the mean of the measured a_X less the true one,
    d v_X / dt - r v_Y of the truth columns.

    Parameters
    ----------
    log : mapping of str to arrays
        A simulated log with ``t``, ``ax``, ``true_vx``, ``true_vy`` and ``true_yaw_rate``.

    Returns
    -------
    float
    """
    t = np.asarray(log["t"])
    a_true = np.gradient(np.asarray(log["true_vx"]), t) - np.asarray(log["true_yaw_rate"]) * np.asarray(log["true_vy"])
    return float(np.mean(np.asarray(log["ax"]) - a_true))


def vx_rmse(log, vehicle_file, offset_known: bool = False) -> float:
    """ASRCKF+SP's v_X RMSE [m/s] on ``log`` (:func:`analysis.replays.replay_metrics`); with
    ``offset_known`` (the log's a_X corrected by the caller) the kinematic reference takes b = 0 for certain."""
    overrides = {"accel_offset_std": 0.0, "accel_bias_drift": 0.0} if offset_known else None
    return replay_metrics(log, vehicle_file, METHOD, overrides)["state"]["vx_rmse"]


def one_run(job) -> dict:
    """One log (scenario, car, vehicle file, rate, seed) replayed as logged and with its offset known: its
    row of the JSON."""
    name, car, vfile, rate, seed = job
    log = ev.simulate_cached(name, seed=seed, rate_hz=rate, car=car)
    off = accel_offset(log)
    known_log = {**log, "ax": np.asarray(log["ax"]) - off}
    return {"scenario": name, "car": car, "rate_hz": rate, "seed": seed, "offset_m_s2": off,
            "vx_rmse": vx_rmse(log, vfile), "vx_rmse_offset_known": vx_rmse(known_log, vfile, offset_known=True)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_replay_arguments(ap, DEFAULT_SCENARIOS)
    a = ap.parse_args(argv)
    jobs, seeds = replay_jobs(a)
    print(machine_line())
    print(f"target: v_X RMSE <= {VX_TARGET:g} m/s, worst of {len(seeds)} seeds; {METHOD}")
    print(f"{'scenario':24s} {'car':10s} {'rate':>6s} {'seed':>4s} {'offset':>8s} {'as logged':>10s} "
          f"{'offset known':>12s}   [m/s^2; m/s]")
    rows, groups = run_jobs(one_run, jobs, a.jobs, lambda r: print(
        f"{r['scenario']:24s} {r['car']:10s} {r['rate_hz']:6.0f} {r['seed']:4d} {r['offset_m_s2']:+8.4f} "
        f"{r['vx_rmse']:10.4f} {r['vx_rmse_offset_known']:12.4f}", flush=True))
    summary = []
    for (name, car, rate), rs in groups.items():
        summary.append({"scenario": name, "car": car, "rate_hz": rate, "seeds": len(rs),
                        "worst_vx_rmse": max(r["vx_rmse"] for r in rs),
                        "worst_vx_rmse_offset_known": max(r["vx_rmse_offset_known"] for r in rs),
                        "worst_abs_offset_m_s2": max(abs(r["offset_m_s2"]) for r in rs)})
        s = summary[-1]
        print(f"{name} / {car} / {rate:g} Hz: worst v_X RMSE {s['worst_vx_rmse']:.4f} m/s as logged, "
              f"{s['worst_vx_rmse_offset_known']:.4f} with the offset known")
    n = len(summary)
    met = sum(s["worst_vx_rmse"] <= VX_TARGET for s in summary)
    met_known = sum(s["worst_vx_rmse_offset_known"] <= VX_TARGET for s in summary)
    print(f"worst of {len(seeds)} seeds within {VX_TARGET:g} m/s: as logged {met} of {n} groups, "
          f"offset known {met_known} of {n}")
    figures = {"target_m_s": VX_TARGET, "method": METHOD, "groups_met": met, "groups_met_offset_known": met_known,
               "groups": n, "summary": summary, "runs": rows}
    write_analysis(__file__, figures, argv, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
