"""`vdse evaluate`: run the evaluation scenarios with ASRCKF+SP and the baselines; write a report."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from .. import evaluation as ev
from services.common.params import ConfigError


def add_arguments(p):
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (report.md, metrics.json, *.png)")
    p.add_argument("--scenarios", default="evaluation", metavar="SET|NAME,...",
                   help="a scenario set (evaluation, calibration, all) or comma-separated names (default: evaluation)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulation (default 0)")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="log rate (default 100 Hz)")
    p.add_argument("--vehicle", metavar="FILE", help="vehicle TOML for the estimator (e.g. from vdse calibrate)")
    p.add_argument("--duration", type=float, metavar="S", help="truncate every scenario to its first S seconds")
    p.add_argument("--quick", action="store_true", help="shorthand for --duration 5")
    p.add_argument("--methods", default=",".join(ev.METHODS), metavar="M,...",
                   help=f"methods to run (default: {','.join(ev.METHODS)})")
    p.add_argument("--no-figures", action="store_true", help="do not draw figures")
    p.add_argument("--cache-dir", metavar="DIR", help=f"simulated-log cache (default: {ev.default_cache_dir()})")
    p.add_argument("--jobs", type=int, default=1, help="parallel replays (processes; default 1)")


def run(args) -> int:
    duration = args.duration if args.duration is not None else (5.0 if args.quick else None)
    if duration is not None and not duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {duration}")
    names = ev.select_scenarios(args.scenarios)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = ev.evaluate(names, methods, seed=args.seed, duration=duration, vehicle_file=args.vehicle,
                          cache_dir=args.cache_dir, rate_hz=args.rate, jobs=max(1, args.jobs),
                          log_fn=lambda s: print(s, file=sys.stderr))
    targets = ev.check_targets(results)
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
