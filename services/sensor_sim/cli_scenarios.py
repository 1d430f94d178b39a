"""`vdse scenarios`: list the shipped scenarios (name, set, duration, description)."""
from __future__ import annotations


def add_arguments(parser):
    parser.add_argument("--set", choices=("calibration", "evaluation"), default=None, help="only this set")


def run(args) -> int:
    from .core import list_scenarios
    rows = [s for s in list_scenarios() if args.set is None or s.set == args.set]
    w = max((len(s.name) for s in rows), default=4)
    print(f"{'name':<{w}}  {'set':<11}  {'duration':>8}  description")
    for s in rows:
        print(f"{s.name:<{w}}  {s.set:<11}  {s.duration:>7.1f}s  {s.description}")
    return 0
