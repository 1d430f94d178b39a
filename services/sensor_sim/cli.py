"""`vdse simulate`: simulate a scenario and write a log (MEASURED then TRUTH columns)."""
from __future__ import annotations

import sys
import time

from services.common.logformat import MEASURED, TRUTH, write_csv


def add_arguments(parser):
    parser.add_argument("--scenario", required=True, help="shipped scenario name or scenario TOML file")
    parser.add_argument("--out", required=True, help="output log CSV")
    parser.add_argument("--rate", type=float, default=100.0, help="log rate [Hz] (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    parser.add_argument("--clean-sensors", action="store_true", help="no noise/offset/quantisation: measured = truth")
    parser.add_argument("--car", default=None, metavar="NAME|FILE",
                        help="simulated car: a shipped car (paper_car, suv; `vdse simulate --list-cars`) or a car "
                             "file (default: paper_car); the estimator's vehicle file for it is printed")
    parser.add_argument("--vehicle", default=None,
                        help="legacy: the paper car with the vehicle data (and plant-tire coefficients) of this "
                             "vehicle TOML; not with --car")


def run(args) -> int:
    from .core import load_car, simulate, load_scenario
    sc = load_scenario(args.scenario)
    car = load_car(args.car)
    t0 = time.perf_counter()
    c0 = time.process_time()
    log = simulate(sc, rate_hz=args.rate, seed=args.seed, clean_sensors=args.clean_sensors, vehicle=args.vehicle,
                   car=car)
    cpu = time.process_time() - c0
    write_csv(args.out, log, (*MEASURED, *TRUTH))
    n = len(log["t"])
    dur = float(log["t"][-1])
    rtf = f", real-time factor {dur / cpu:.1f}x (CPU)" if cpu > 0 else ""
    print(f"{sc.name} ({car.name}): {n} samples, {dur:.2f} s at {args.rate:g} Hz -> {args.out} "
          f"({time.perf_counter() - t0:.1f} s{rtf})", file=sys.stderr)
    if args.car is not None:
        print(f"estimator vehicle file for {car.name}: {car.estimator_vehicle_file}", file=sys.stderr)
    return 0
