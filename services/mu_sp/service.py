"""`vdse-mu-sp`: per-wheel peak friction (similarity principle or slip slope), vdse/<id>/state -> vdse/<id>/mu."""
from __future__ import annotations

import argparse
import threading

import zenoh

from services.common.runner import StageSpec
from services.common.stagecli import load_factory, run_stage, stage_main

STAGE = "mu_sp"


def add_own(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--method", choices=["sp", "ss"], default="sp",
                        help="friction estimator: similarity principle (paper) or slip-slope baseline (default: sp)")


def build_spec(args: argparse.Namespace) -> StageSpec:
    from services.common.params import load_stage_config, load_vehicle
    veh = load_vehicle(args.vehicle)
    method = getattr(args, "method", "sp")
    if args.core:
        factory = load_factory(args.core)
        make = lambda vid: factory(veh, args)  # noqa: E731
        impl = f"{STAGE}:{method}:{args.core}"
    else:
        from .core import FrictionConfig, make_friction_estimator
        cfg = load_stage_config(FrictionConfig, "friction", args.vehicle)
        make = lambda vid: make_friction_estimator(method, veh, cfg)  # noqa: E731
        impl = f"{STAGE}:{method}"
    return StageSpec(STAGE, impl, ("state",), "mu", make)


def main(conf: zenoh.Config, args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve this stage with the flags ``args`` on a session of ``conf`` until ``stop`` is set."""
    return run_stage(conf, build_spec(args), args, stop)


def cli(argv: list[str] | None = None) -> int:
    return stage_main("vdse-mu-sp", __doc__.splitlines()[0], build_spec, add_own, argv=argv)
