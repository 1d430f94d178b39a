"""`vdse simulate`: simulate a scenario and write a log (MEASURED then TRUTH columns)."""
from __future__ import annotations

import sys
import time

from services.common import cliargs
from services.common.logformat import MEASURED, TRUTH, write_csv


def add_arguments(parser):
    parser.add_argument("--scenario", required=True, type=cliargs.scenario, metavar="NAME|FILE",
                        help="shipped scenario name (see `vdse scenarios`) or scenario TOML file")
    parser.add_argument("--out", required=True, type=cliargs.output_file, metavar="LOG.csv", help="output log CSV")
    parser.add_argument("--rate", type=cliargs.rate, default=100.0, metavar="HZ", help="log rate [Hz]")
    parser.add_argument("--seed", type=cliargs.seed, default=0, metavar="N", help="sensor-noise seed")
    parser.add_argument("--clean-sensors", action="store_true", help="no noise/offset/quantisation: measured = truth")
    parser.add_argument("--car", default=None, metavar="NAME|FILE",
                        help="simulated car: a shipped car (paper_car, suv; `vdse simulate --list-cars`) or a car "
                             "file (default: paper_car); the estimator's vehicle file for it is printed")
    parser.add_argument("--vehicle", type=cliargs.input_file(True, "vehicle TOML file"), metavar="FILE",
                        help="legacy: the paper car with the vehicle data (and plant-tire coefficients) of this "
                             "vehicle TOML; not with --car")


def run(args) -> int:
    from services.common.params import load_vehicle
    from .core import load_car, simulate, load_scenario
    # every check before the simulation: the scenario, the car, the vehicle file, then the output path
    sc = load_scenario(args.scenario)
    car = load_car(args.car)
    if args.vehicle is not None:
        load_vehicle(args.vehicle)
    cliargs.probe_file(args.out, "--out")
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
