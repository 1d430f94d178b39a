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
    return run_stage(conf, spec, args, stop)


def run_stage(conf: zenoh.Config, spec: StageSpec, args: argparse.Namespace,
              stop: threading.Event | None = None) -> int:
    """Serve ``spec`` with the stage flags of ``args`` until ``stop`` is set (every stage's ``main``).

    Parameters
    ----------
    conf : zenoh.Config
        The session's configuration (the zenoh flags).
    spec : StageSpec
        The stage (its core factory, topics).
    args : argparse.Namespace
        ``vehicle_id``, ``realtime``, ``poll_ms``, ``max_vehicles``, ``vehicle_idle_s`` (as the stage flags
        give them; missing ones take the runner's defaults).
    stop : threading.Event, optional
        Set to stop (SIGINT/SIGTERM set it under :func:`stage_main`).

    Returns
    -------
    int
        The exit code.
    """
    return StageRunner(spec, args.vehicle_id, getattr(args, "realtime", False),
                       poll_s=getattr(args, "poll_ms", 0.0) / 1e3, max_vehicles=getattr(args, "max_vehicles", None),
                       vehicle_idle_s=getattr(args, "vehicle_idle_s", None)).run(conf, stop)
