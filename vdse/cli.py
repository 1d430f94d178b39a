"""vdse: vehicle-dynamics state estimation (RLS + ASRCKF + similarity-principle mu) over Zenoh.

One sub-command per module, each module offering ``add_arguments(parser)`` and
``run(args) -> int``. Modules are imported lazily so that `vdse replay` never imports Zenoh."""
from __future__ import annotations

import argparse
import importlib
import sys

#: sub-command -> (module, one-line help)
COMMANDS = {
    "replay": ("vdse.commands.replay", "run the three estimator cores in one process on a log"),
    "simulate": ("services.sensor_sim.cli", "simulate a scenario and write a log with truth"),
    "scenarios": ("services.sensor_sim.cli_scenarios", "list the shipped scenarios and their sets"),
    "run": ("vdse.pipeline.run", "run the distributed pipeline (one process per stage) on a scenario"),
    "status": ("vdse.pipeline.status", "list the live stages of each vehicle and their counters"),
    "evaluate": ("vdse.commands.evaluate", "run the evaluation scenarios and write a report"),
    "calibrate": ("vdse.commands.calibrate", "fit the adaptive Q/R constants on the calibration set"),
    "fit-tire": ("vdse.commands.fit_tire", "fit Magic Formula coefficients to pure-slip samples"),
    "record": ("vdse.commands.record", "record a running deployment's topics into an MCAP file"),
    "export": ("vdse.commands.export", "write a CSV log or a replay/run folder as an MCAP file"),
    "view": ("vdse.commands.view", "serve the bus live to Foxglove (WebSocket)"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    parser = argparse.ArgumentParser(prog="vdse", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    for name, (modname, helptext) in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name and (modname == e.name or modname.startswith(e.name + ".")):
                continue  # sub-command not built yet
            raise
        p = sub.add_parser(name, help=helptext, description=helptext)
        mod.add_arguments(p)
        modules[name] = mod
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    from services.common.params import ConfigError
    from services.common.logformat import LogError
    try:
        return int(modules[args.command].run(args) or 0)
    except (ConfigError, LogError) as e:
        print(f"vdse {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
