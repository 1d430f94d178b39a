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
    parser.add_argument("--vehicle", default=None, help="vehicle TOML overriding the paper car")


def run(args) -> int:
    from .core import simulate, load_scenario
    sc = load_scenario(args.scenario)
    t0 = time.perf_counter()
    log = simulate(sc, rate_hz=args.rate, seed=args.seed, clean_sensors=args.clean_sensors, vehicle=args.vehicle)
    write_csv(args.out, log, (*MEASURED, *TRUTH))
    n = len(log["t"])
    print(f"{sc.name}: {n} samples, {log['t'][-1]:.2f} s at {args.rate:g} Hz -> {args.out} "
          f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0
