"""The command line shared by the three estimator stages (zenoh flags + stage flags + --core)."""
from __future__ import annotations

import argparse
import importlib
import sys
import threading
from typing import Callable

import zenoh

from .runner import StageRunner, StageSpec, add_stage_arguments, install_stop_handlers
from .zconfig import add_config_arguments, get_config_from_args, use_edge_runtime


def load_factory(spec: str) -> Callable:
    """``module:callable`` -> the callable (``--core``: plug in another implementation of a stage)."""
    mod, _, name = spec.partition(":")
    if not mod or not name:
        raise SystemExit(f"--core {spec!r}: expected MODULE:CALLABLE")
    return getattr(importlib.import_module(mod), name)


def stage_main(prog: str, description: str, build_spec: Callable[[argparse.Namespace], StageSpec],
               add_own: Callable[[argparse.ArgumentParser], None] | None = None,
               argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_config_arguments(parser)
    add_stage_arguments(parser)
    if add_own:
        add_own(parser)
    parser.add_argument("--backend", choices=("numpy", "numba"), default=None,
                        help=argparse.SUPPRESS)       # gone: the cores are always compiled; accepted with a note
    parser.add_argument("--core", metavar="MODULE:CALLABLE", default=None,
                        help="use another core implementation: CALLABLE(vehicle_cfg, args) -> core")
    args = parser.parse_args(argv)
    if args.backend is not None:
        print(f"{prog}: note: --backend is ignored: the stage always runs the compiled kernels "
              f"(NUMBA_DISABLE_JIT=1 runs them uncompiled)", file=sys.stderr)
    from services.common.params import ConfigError
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        spec = build_spec(args)
        conf = get_config_from_args(args, prog)
    except ConfigError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    use_edge_runtime()
    zenoh.init_log_from_env_or("error")
    return StageRunner(spec, args.vehicle_id, args.realtime, poll_s=args.poll_ms / 1e3).run(conf, stop)
