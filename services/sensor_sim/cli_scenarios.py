"""`vdse scenarios`: list the shipped scenarios (name, set, duration, description)."""
from __future__ import annotations


def add_arguments(parser):
    parser.add_argument("--set", choices=("calibration", "evaluation"), default=None,
                        help="only this set (default: every scenario)")


def run(args) -> int:
    from tabulate import tabulate

    from .core import list_scenarios
    rows = [(s.name, s.set, f"{s.duration:.1f} s", s.description)
            for s in list_scenarios() if args.set is None or s.set == args.set]
    print(tabulate(rows, headers=("name", "set", "duration", "description"), colalign=("left", "left", "right")))
    return 0
