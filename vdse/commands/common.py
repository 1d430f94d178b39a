"""What the estimator commands (replay, run, evaluate, calibrate) share: the estimator's options, the
full check of a vehicle file, the progress switch and the metrics summary table."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.common import cliargs

STATE_FILTERS = ("asrckf", "srckf")
MU_METHODS = ("sp", "ss")


def add_estimator_arguments(p: argparse.ArgumentParser, vehicle_help: str | None = None) -> None:
    """``--vehicle``, ``--state-filter`` and ``--mu-method`` (with the old ``--filter`` / ``--method`` of
    `vdse run` as hidden aliases).

    Parameters
    ----------
    p : argparse.ArgumentParser
        The sub-command's parser.
    vehicle_help : str or None
        Help of ``--vehicle`` (None: the default text).
    """
    p.add_argument("--vehicle", type=cliargs.input_file(True, "vehicle TOML file"), metavar="FILE",
                   help=vehicle_help or "vehicle TOML (default: the paper's car)")
    p.add_argument("--state-filter", choices=STATE_FILTERS, default="asrckf",
                   help="state filter: adaptive (asrckf) or fixed-noise (srckf) square-root cubature KF")
    p.add_argument("--mu-method", choices=MU_METHODS, default="sp",
                   help="friction estimator: similarity principle (sp) or slip-slope baseline (ss)")
    p.add_argument("--filter", dest="state_filter", choices=STATE_FILTERS, default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)
    p.add_argument("--method", dest="mu_method", choices=MU_METHODS, default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)


def check_vehicle_file(path: str | Path | None):
    """Load a vehicle file the way every stage will: [vehicle], [tire] and each stage's section.

    Parameters
    ----------
    path : str or Path or None
        The vehicle TOML (None: the shipped paper car, nothing to check).

    Returns
    -------
    VehicleConfig
        The loaded vehicle.

    Raises
    ------
    ConfigError
        Naming the file and the key, for any error in any section.
    """
    from services.common.params import load_stage_config, load_vehicle
    cfg = load_vehicle(path)
    if path is not None:
        from services.mu_sp.core import FrictionConfig
        from services.state_ckf.core import StateFilterConfig
        from services.tire_force_rls.core import RLSConfig
        for cls, section in ((RLSConfig, "rls"), (StateFilterConfig, "state_filter"), (FrictionConfig, "friction")):
            load_stage_config(cls, section, path)
    return cfg


def progress_enabled(mode: str) -> bool:
    """``--progress``: always, never, or auto (only when stderr is a terminal)."""
    return mode == "always" or (mode == "auto" and sys.stderr.isatty())


def progress_bar(total: int, desc: str | None = None, unit: str = "sample"):
    """A tqdm progress bar on stderr that follows the terminal's width (80 x 24 when the terminal reports
    no size, as a fresh pseudo-terminal does, where tqdm would draw nothing).

    Parameters
    ----------
    total : int
        The number of steps.
    desc : str or None
        The bar's label.
    unit : str
        What a step is.

    Returns
    -------
    tqdm.tqdm
        The bar (``update(n)``, ``set_postfix(...)``, ``close()``).
    """
    import os
    from tqdm import tqdm
    try:
        size = os.get_terminal_size(sys.stderr.fileno())
        sized = size.columns > 0 and size.lines > 0
    except (OSError, ValueError):
        sized = False
    if sized:
        return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, ncols=80, nrows=24)


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.2f} %"


def metrics_summary(metrics: dict) -> str:
    """A short table of ``metrics.json`` (vdse.metrics): the state RMSEs, then mu and fx per wheel.

    Parameters
    ----------
    metrics : dict
        As returned by :func:`vdse.metrics.compute_metrics`.

    Returns
    -------
    str
        Two small plain-text tables.
    """
    from tabulate import tabulate
    s = metrics["state"]
    state = tabulate([["RMSE", s["vx_rmse"], s["vy_rmse"], s["yaw_rate_rmse"], s["beta_rmse_deg"]]],
                     headers=["state", "vx [m/s]", "vy [m/s]", "yaw rate [rad/s]", "beta [deg]"], floatfmt=".4g")
    wheels = []
    for w in sorted(set(metrics.get("mu", {})) | set(metrics.get("fx", {})), key="fl fr rl rr".split().index):
        m = metrics.get("mu", {}).get(w, {})
        fx = metrics.get("fx", {}).get(w, {}).get("rmse")
        wheels.append([w, _pct(m.get("interval_coverage")), _pct(m.get("width")), _pct(m.get("coverage")),
                       str(m.get("counted", "n/a")), _pct(m.get("p95_rel_err")), _pct(m.get("max_rel_err")),
                       "n/a" if fx is None else f"{fx:.1f}"])
    if not wheels:
        return state
    # the interval first (what a controller acts on), then the paper's statistics of the flagged samples
    return state + "\n\n" + tabulate(wheels, headers=["wheel", "true mu in interval", "interval width",
                                                      "mu flagged", "mu counted", "mu p95 err", "mu max err",
                                                      "fx RMSE [N]"],
                                     colalign=("left",) + ("right",) * 7, disable_numparse=True)
