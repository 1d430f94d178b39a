"""`vdse-tire-force-rls`: per-wheel RLS longitudinal tire force, vdse/<id>/sensors -> vdse/<id>/tire_force."""
from __future__ import annotations

import argparse
import threading

import zenoh

from services.common.runner import StageSpec
from services.common.stagecli import load_factory, run_stage, stage_main

STAGE = "tire_force_rls"


def build_spec(args: argparse.Namespace) -> StageSpec:
    from services.common.params import load_stage_config, load_vehicle
    veh = load_vehicle(args.vehicle)
    if args.core:
        factory = load_factory(args.core)
        make = lambda vid: factory(veh, args)  # noqa: E731
        impl = f"{STAGE}:{args.core}"
    else:
        from .core import RLSConfig, make_tire_force_estimator
        cfg = load_stage_config(RLSConfig, "rls", args.vehicle)
        make = lambda vid: make_tire_force_estimator(veh, cfg)  # noqa: E731
        impl = f"{STAGE}:rls"
    return StageSpec(STAGE, impl, ("sensors",), "tire_force", make)


def main(conf: zenoh.Config, args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve this stage with the flags ``args`` on a session of ``conf`` until ``stop`` is set."""
    return run_stage(conf, build_spec(args), args, stop)


def cli(argv: list[str] | None = None) -> int:
    return stage_main("vdse-tire-force-rls", __doc__.splitlines()[0], build_spec, argv=argv)
