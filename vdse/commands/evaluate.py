"""`vdse evaluate`: every evaluation scenario on every shipped car at 100 Hz, 300 Hz and 1 kHz over 10
sensor-noise seeds, with ASRCKF+SP and the baselines; writes a report."""
from __future__ import annotations

import json
import sys

from .. import evaluation as ev
from services.common import cliargs
from services.common.params import ConfigError
from .common import check_vehicle_file


def _list(kind, convert):
    def parse(text: str):
        try:
            vals = [convert(v) for v in text.split(",") if v.strip()]
        except Exception:  # noqa: BLE001 - argparse shows the message
            import argparse
            raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated {kind}") from None
        if not vals:
            import argparse
            raise argparse.ArgumentTypeError(f"{text!r}: no {kind} given")
        return vals
    return parse


def add_arguments(p):
    p.add_argument("--out", required=True, type=cliargs.output_dir, metavar="DIR",
                   help="output folder (report.md, metrics.json, targets.json, *.png)")
    p.add_argument("--scenarios", default="evaluation", metavar="SET|NAME,...",
                   help="a scenario set (evaluation, calibration, all) or comma-separated names")
    p.add_argument("--cars", default="all", metavar="all|NAME,...", help="the shipped cars to run")
    p.add_argument("--rates", type=_list("rates [Hz]", cliargs.rate), default=list(ev.RATES), metavar="HZ,...",
                   help="log rates [Hz]")
    p.add_argument("--seeds", type=cliargs.integer(1, 1000), default=len(ev.SEEDS), metavar="N",
                   help="sensor-noise seeds 0..N-1")
    p.add_argument("--vehicle", type=cliargs.input_file(True, "vehicle TOML file"), metavar="FILE",
                   help="vehicle TOML for the estimator on every car, e.g. from vdse calibrate (default: each car's)")
    p.add_argument("--duration", type=cliargs.number(0.0, lo_open=True, unit="s"), metavar="S",
                   help="truncate every scenario to its first S seconds (default: full length)")
    p.add_argument("--quick", action="store_true", help="one seed and one rate (100 Hz)")
    p.add_argument("--methods", default=",".join(ev.METHODS), metavar="M,...", help="methods to run")
    p.add_argument("--no-figures", action="store_true", help="do not draw figures")
    p.add_argument("--cache-dir", type=cliargs.output_dir, metavar="DIR",
                   help=f"simulated-log cache (default: {ev.default_cache_dir()})")
    p.add_argument("--jobs", type=cliargs.jobs, default=1, metavar="N", help="parallel simulations and replays (processes)")


def output_names(names, cars, figures: bool) -> list[str]:
    """The files `vdse evaluate` writes into --out (the figure names are those of
    :func:`vdse.evaluation.make_figures`)."""
    out = ["report.md", "metrics.json", "targets.json"]
    if figures:
        out += [f"{n}_{c}_{kind}.png" for n in names for c in cars for kind in ("states", "mu", "mu_summary")]
    return out


def run(args) -> int:
    from ..benchinfo import git_commit
    git_commit()        # targets.json names the code that ran, not what is checked out when it ends
    # every check before the first simulation: scenarios, cars, methods, the vehicle file, then the output paths
    names = ev.select_scenarios(args.scenarios)
    cars = ev.select_cars(args.cars)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in ev.METHODS]
    if unknown or not methods:
        raise ConfigError(f"--methods {args.methods!r}: unknown method(s) {', '.join(unknown) or '(none given)'} "
                          f"(known: {', '.join(ev.METHODS)})")
    check_vehicle_file(args.vehicle)
    for f in cars.values():
        check_vehicle_file(f)
    seeds = [0] if args.quick else list(range(args.seeds))
    rates = [100.0] if args.quick else list(dict.fromkeys(args.rates))
    figures_wanted = not args.no_figures and ev.matplotlib_available()
    out = cliargs.probe_dir(args.out)
    cliargs.probe_files(out, output_names(names, cars, figures_wanted))
    cliargs.probe_dir(args.cache_dir if args.cache_dir is not None else ev.default_cache_dir(), "--cache-dir")
    res = ev.evaluate(names, methods, seeds=seeds, rates=rates, cars=cars, duration=args.duration,
                      vehicle_file=args.vehicle, cache_dir=args.cache_dir, jobs=args.jobs,
                      log_fn=lambda s: print(s, file=sys.stderr))
    targets = ev.check_targets(res)
    out.mkdir(parents=True, exist_ok=True)
    figures, note = None, ""
    if args.no_figures:
        note = "Figures were skipped (--no-figures)."
    elif not ev.matplotlib_available():
        note = "Figures were skipped: matplotlib is not importable (pip install matplotlib)."
    else:
        figures = ev.make_figures(res, out)
    header = (f"Scenarios: {', '.join(names)}; cars: {', '.join(cars)}; rates {', '.join(f'{r:g}' for r in rates)} Hz; "
              f"seeds 0..{len(seeds) - 1}" + (f"; truncated to {args.duration:g} s" if args.duration else "; full length")
              + (f"; estimator vehicle file {args.vehicle}" if args.vehicle else "; each car's shipped vehicle file")
              + ".")
    (out / "report.md").write_text(ev.render_report(res, targets, figures, note, header))
    (out / "metrics.json").write_text(json.dumps(ev.metrics_json(res), indent=1) + "\n")
    from ..benchinfo import write_result
    write_result("evaluation", ev.targets_json(res, targets, header), "vdse evaluate " + " ".join(sys.argv[2:]),
                 out / "targets.json")
    for line in ev.summary_lines(res, targets):
        print(line)
    print(f"wrote {out / 'report.md'}" + (f" and {len(figures)} figures" if figures else f" ({note})"))
    return 0
