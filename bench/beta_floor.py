"""Where the sideslip error comes from: sensor noise or the model. Beta RMSE with the default sensors and
with noise-free ones (measured = truth: no noise, offset, gain error or quantisation).

    python bench/beta_floor.py [--scenarios serpentine,clothoid_split_mu,split_accel_brake] [--seed 0]

Simulates each scenario (100 Hz) twice, replays both logs through ASRCKF+SP and SRCKF+SP (the methods of
vdse evaluate, default backend) and prints the beta RMSE [deg] (samples with true v_X >= 1 m/s) with the
mean and standard deviation of the error. What stays with clean sensors is the model's share: the plant's
dynamics that Eq. 16-18 do not have (docs/evaluation.md).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.sensor_sim.core import load_scenario, simulate  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse.metrics import compute_metrics  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="serpentine,clothoid_split_mu,split_accel_brake")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    print("== vdse bench: beta_floor (beta RMSE with default and with noise-free sensors)")
    print(f"{'scenario':<20} {'sensors':<8} {'method':<10} {'beta RMSE':>10} {'mean err':>9} {'std':>7}  [deg]")
    for name in a.scenarios.split(","):
        for clean in (False, True):
            log = simulate(load_scenario(name), seed=a.seed, clean_sensors=clean)
            moving = log["true_vx"] >= 1.0
            for meth in ("ASRCKF+SP", "SRCKF+SP"):
                est = ev.run_method(log, meth)
                rmse = compute_metrics(est, log)["state"]["beta_rmse_deg"]
                err = np.degrees(est["beta"] - log["true_beta"])[moving]
                print(f"{name:<20} {'clean' if clean else 'default':<8} {meth:<10} {rmse:10.4f} {err.mean():+9.4f} "
                      f"{err.std():7.4f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
