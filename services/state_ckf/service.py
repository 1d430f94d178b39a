"""`vdse-state-ckf`: ASRCKF/SRCKF vehicle state, sensors + tire_force (+ latest mu) -> vdse/<id>/state."""
from __future__ import annotations

import argparse
import threading

import zenoh

from services.common.params import WHEELS
from services.common.runner import StageSpec
from services.common.stagecli import load_factory, run_stage, stage_main

STAGE = "state_ckf"


def add_own(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--filter", choices=["asrckf", "srckf"], default="asrckf",
                        help="state filter: adaptive (paper) or fixed-noise square-root CKF (default: asrckf)")


def build_spec(args: argparse.Namespace) -> StageSpec:
    from services.common.params import load_stage_config, load_vehicle
    veh = load_vehicle(args.vehicle)
    kind = getattr(args, "filter", "asrckf")
    if args.core:
        factory = load_factory(args.core)
        make = lambda vid: factory(veh, args)  # noqa: E731
        impl = f"{STAGE}:{args.core}"
    else:
        from .core import StateFilterConfig, make_state_filter
        cfg = load_stage_config(StateFilterConfig, "state_filter", args.vehicle)
        make = lambda vid: make_state_filter(kind, veh, cfg)  # noqa: E731
        impl = f"{STAGE}:{kind}"
    return StageSpec(STAGE, impl, ("sensors", "tire_force"), "state", make, feedback="mu",
                     feedback_fields=tuple(f"{q}_{w}" for q in ("mu", "mu_lo", "mu_hi") for w in WHEELS))


def main(conf: zenoh.Config, args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve this stage with the flags ``args`` on a session of ``conf`` until ``stop`` is set."""
    return run_stage(conf, build_spec(args), args, stop)


def cli(argv: list[str] | None = None) -> int:
    return stage_main("vdse-state-ckf", __doc__.splitlines()[0], build_spec, add_own, argv=argv)
