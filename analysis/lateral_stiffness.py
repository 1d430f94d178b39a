"""Why the friction feedback makes sideslip worse on ice under TCS (the ``feedback`` target of issue 15):
the lateral stiffness at combined slip, the plant's against the filter's with and without the road's mu.

    python analysis/lateral_stiffness.py [--cars paper_car,suv] [--mu 0.1] [--load 3500]

Per car (its shipped vehicle file's tire) and slip ratio kappa, at a small slip angle (0.005 rad) on a
road of peak friction ``--mu``, the script prints F_y / alpha [N/rad] of

* the plant's tire (the simulator's car, services/sensor_sim/cars/, through services/sensor_sim/tire.py:
  Magic Formula with MF-Tyre's combined-slip weighting G_y,kappa);
* the filter's (Eq. 9, services/common/tire.py ``lateral_force``) with the road's mu (the feedback: the
  friction stage's mu, on ice ~0.1) and with mu_0 = 1 (feedback off).

Under TCS on ice every wheel holds ~12 % slip, at kappa / mu ~ 1.2, where the plant's G_y,kappa is ~0:
the tire has no lateral force left. The filter with the road's mu is near that; with mu_0 it believes a
tire far from its limit, an order of magnitude stiffer, which on a straight pull-away holds v_Y at the
straight line's 0, right by luck. Figures to ``analysis/results/lateral_stiffness.json``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import tire as mf  # noqa: E402
from services.common.params import load_vehicle  # noqa: E402
from services.sensor_sim.cars import load_car  # noqa: E402
from services.sensor_sim.tire import PlantTire  # noqa: E402
from vdse import evaluation as ev  # noqa: E402
from vdse.benchinfo import machine_line, write_analysis  # noqa: E402

SLIP_ANGLE = 0.005                  # [rad], small: the stiffness about straight running
KAPPAS = (0.0, 0.03, 0.06, 0.12)    # slip ratios [-]; TCS on ice holds ~0.12


def stiffness(car: str, vehicle_file, kappa: float, mu_road: float, load: float) -> dict[str, float]:
    """F_y / alpha [N/rad] at (kappa, SLIP_ANGLE) on mu_road: the plant's, the filter's with mu_road and with
    the reference road mu_0 = 1.

    Parameters
    ----------
    car : str
        The simulator's car (its plant tire).
    vehicle_file : path or None
        The car's vehicle file (the filter's tire).
    kappa : float
        Slip ratio [-].
    mu_road : float
        The road's peak friction [-].
    load : float
        F_z [N].

    Returns
    -------
    dict
    """
    tire = load_vehicle(vehicle_file).tire
    rec = mf.tire_record(tire)[0]
    B, C, D, E = mf.lateral_shape(rec["b"], load)
    plant = load_car(car)
    _, fy_plant = PlantTire(plant.tire, plant.plant_tire).forces_scalar(kappa, SLIP_ANGLE, load, mu_road)
    ta = float(np.tan(SLIP_ANGLE))
    return {"plant": fy_plant / SLIP_ANGLE,
            "filter_road_mu": mf.lateral_force(rec["theta"], B, C, D, E, kappa, ta, mu_road) / SLIP_ANGLE,
            "filter_mu0": mf.lateral_force(rec["theta"], B, C, D, E, kappa, ta, 1.0) / SLIP_ANGLE}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cars", default="all")
    ap.add_argument("--mu", type=float, default=0.1, help="the road's peak friction")
    ap.add_argument("--load", type=float, default=3500.0, help="F_z [N]")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    print(machine_line())
    print(f"F_y / alpha [N/rad] at alpha = {SLIP_ANGLE} rad, F_z = {a.load:g} N, road mu {a.mu:g}")
    print(f"{'car':10s} {'kappa':>6s} {'plant':>10s} {'filter, mu':>12s} {'filter, mu_0':>13s}")
    rows = []
    for car, vfile in ev.select_cars(a.cars).items():
        for kappa in KAPPAS:
            s = stiffness(car, vfile, kappa, a.mu, a.load)
            rows.append({"car": car, "kappa": kappa, **s})
            print(f"{car:10s} {kappa:6.2f} {s['plant']:10.0f} {s['filter_road_mu']:12.0f} {s['filter_mu0']:13.0f}")
    write_analysis(__file__, {"slip_angle_rad": SLIP_ANGLE, "mu": a.mu, "load_n": a.load, "rows": rows}, argv, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
