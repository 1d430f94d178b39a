"""What the analysis scripts that replay the evaluation's logs share: their flags (scenarios, cars, rates,
seeds, jobs, out), the list of jobs, the process pool that runs them, and a replay's metrics as `vdse
evaluate` computes them."""
from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable

from services.common import cliargs
from vdse import evaluation as ev
from vdse import metrics as vm


def add_replay_arguments(ap: argparse.ArgumentParser, scenarios: str = "evaluation") -> None:
    """The flags ``--scenarios --cars --rates --seeds --out --jobs`` (as `vdse evaluate`'s where they share
    a name).

    Parameters
    ----------
    ap : argparse.ArgumentParser
    scenarios : str
        The default of ``--scenarios`` (a set name or a comma-separated list).
    """
    ap.add_argument("--scenarios", default=scenarios)
    ap.add_argument("--cars", default="all")
    ap.add_argument("--rates", default="100,1000", help="comma-separated log rates [Hz]")
    ap.add_argument("--seeds", type=cliargs.integer(1, 1000), default=len(ev.SEEDS), metavar="N",
                    help="sensor-noise seeds 0..N-1 (as vdse evaluate)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--jobs", type=cliargs.integer(1, 64), default=1, metavar="N", help="parallel replays")


def replay_jobs(a: argparse.Namespace) -> tuple[list[tuple], list[int]]:
    """The jobs (scenario, car, vehicle file, rate, seed) of the flags ``a``, and the seeds.

    Parameters
    ----------
    a : argparse.Namespace
        From a parser with :func:`add_replay_arguments`.

    Returns
    -------
    (list of tuple, list of int)
    """
    seeds = list(range(a.seeds))
    rates = [float(r) for r in a.rates.split(",")]
    jobs = [(name, car, vfile, rate, seed) for name in ev.select_scenarios(a.scenarios)
            for car, vfile in ev.select_cars(a.cars).items() for rate in rates for seed in seeds]
    return jobs, seeds


def replay_metrics(log, vehicle_file, method: str = "ASRCKF+SP", state_filter_overrides: dict | None = None) -> dict:
    """``method`` replayed on ``log`` and its metrics, as `vdse evaluate` computes them
    (:func:`vdse.metrics.compute_metrics`: ``"state"``, ``"mu"``).

    Parameters
    ----------
    log : mapping of str to arrays
        A simulated log with its truth columns.
    vehicle_file : path or None
        The car's vehicle file.
    method : str
        A method of ``vdse.evaluation.METHODS``.
    state_filter_overrides : dict or None
        ``[state_filter]`` constants replaced for this replay.

    Returns
    -------
    dict
    """
    est = ev.run_method(log, method, vehicle_file=vehicle_file, state_filter_overrides=state_filter_overrides)
    return vm.compute_metrics(est, log)


def run_jobs(one_run: Callable[[tuple], dict], jobs: list[tuple], n_jobs: int,
             on_row: Callable[[dict], None]) -> tuple[list[dict], dict[tuple, list[dict]]]:
    """Run ``one_run`` on every job in ``n_jobs`` processes (rows in the order of the jobs), calling
    ``on_row`` on each as it comes.

    Parameters
    ----------
    one_run : callable
        job -> row (a dict with ``scenario``, ``car``, ``rate_hz``); a module-level function (pickled).
    jobs : list of tuple
    n_jobs : int
    on_row : callable
        Prints the row, say.

    Returns
    -------
    (list of dict, dict)
        The rows, and the rows grouped by (scenario, car, rate).
    """
    rows: list[dict] = []
    with ProcessPoolExecutor(n_jobs) as pool:       # the order of the jobs, whatever finishes first
        for r in pool.map(one_run, jobs):
            rows.append(r)
            on_row(r)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["car"], r["rate_hz"]), []).append(r)
    return rows, groups
