"""`vdse evaluate`: run the evaluation scenarios with ASRCKF+SP and the baselines; write a report."""
from __future__ import annotations

import json
import sys

from .. import evaluation as ev
from services.common import cliargs
from services.common.params import ConfigError
from .common import check_vehicle_file


def add_arguments(p):
    p.add_argument("--out", required=True, type=cliargs.output_dir, metavar="DIR",
                   help="output folder (report.md, metrics.json, *.png)")
    p.add_argument("--scenarios", default="evaluation", metavar="SET|NAME,...",
                   help="a scenario set (evaluation, calibration, all) or comma-separated names")
    p.add_argument("--seed", type=cliargs.seed, default=0, metavar="N", help="sensor-noise seed of the simulation")
    p.add_argument("--rate", type=cliargs.rate, default=100.0, metavar="HZ", help="log rate [Hz]")
    p.add_argument("--vehicle", type=cliargs.input_file(True, "vehicle TOML file"), metavar="FILE",
                   help="vehicle TOML for the estimator, e.g. from vdse calibrate (default: the paper's car)")
    p.add_argument("--duration", type=cliargs.number(0.0, lo_open=True, unit="s"), metavar="S",
                   help="truncate every scenario to its first S seconds (default: full length)")
    p.add_argument("--quick", action="store_true", help="shorthand for --duration 5")
    p.add_argument("--methods", default=",".join(ev.METHODS), metavar="M,...", help="methods to run")
    p.add_argument("--no-figures", action="store_true", help="do not draw figures")
    p.add_argument("--cache-dir", type=cliargs.output_dir, metavar="DIR",
                   help=f"simulated-log cache (default: {ev.default_cache_dir()})")
    p.add_argument("--jobs", type=cliargs.jobs, default=1, metavar="N", help="parallel replays (processes)")


def output_names(names, figures: bool) -> list[str]:
    """The files `vdse evaluate` writes into --out (the figure names are those of
    :func:`vdse.evaluation.make_figures`)."""
    out = ["report.md", "metrics.json"]
    if figures:
        out += [f"{n}_{kind}.png" for n in names for kind in ("states", "wheels")]
    return out


def run(args) -> int:
    # every check before the first simulation: scenarios, methods, the vehicle file, then the output paths
    duration = args.duration if args.duration is not None else (5.0 if args.quick else None)
    names = ev.select_scenarios(args.scenarios)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in ev.METHODS]
    if unknown or not methods:
        raise ConfigError(f"--methods {args.methods!r}: unknown method(s) {', '.join(unknown) or '(none given)'} "
                          f"(known: {', '.join(ev.METHODS)})")
    check_vehicle_file(args.vehicle)
    figures_wanted = not args.no_figures and ev.matplotlib_available()
    out = cliargs.probe_dir(args.out)
    cliargs.probe_files(out, output_names(names, figures_wanted))
    cliargs.probe_dir(args.cache_dir if args.cache_dir is not None else ev.default_cache_dir(), "--cache-dir")
    results = ev.evaluate(names, methods, seed=args.seed, duration=duration, vehicle_file=args.vehicle,
                          cache_dir=args.cache_dir, rate_hz=args.rate, jobs=args.jobs,
                          log_fn=lambda s: print(s, file=sys.stderr))
    targets = ev.check_targets(results)
    out.mkdir(parents=True, exist_ok=True)
    figures, note = None, ""
    if args.no_figures:
        note = "Figures were skipped (--no-figures)."
    elif not ev.matplotlib_available():
        note = "Figures were skipped: matplotlib is not importable (pip install matplotlib)."
    else:
        figures = ev.make_figures(results, out)
    from services.state_ckf.core import StateFilterConfig
    header = (f"Scenarios: {', '.join(names)}; seed {args.seed}; rate {args.rate:g} Hz"
              + (f"; truncated to {duration:g} s" if duration is not None else "; full length")
              + (f"; vehicle file {args.vehicle}" if args.vehicle else
                 "; paper car defaults: the state filter's model with the relaxed tire (lateral_relaxation "
                 f"{StateFilterConfig().lateral_relaxation:g} m) and its adaptive constants from the shipped "
                 "calibration (`vdse calibrate --start vdse/data/calibration_start.toml --budget 300 --jobs 2`, "
                 "see services/state_ckf/core.py)") + ".")
    (out / "report.md").write_text(ev.render_report(results, targets, figures, note, header))
    (out / "metrics.json").write_text(json.dumps(
        {r.name: r.metrics for r in results}, indent=2) + "\n")
    for line in ev.summary_lines(results, targets):
        print(line)
    print(f"wrote {out / 'report.md'}" + (f" and {len(figures)} figures" if figures else f" ({note})"))
    return 0
