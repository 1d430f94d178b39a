"""`vdse replay`: the three estimator cores in one process on a log, with the pipeline's mu feedback."""
from __future__ import annotations

import json

from pathlib import Path

import numpy as np

from ..estimator import Estimator
from services.common import cliargs
from services.common.logformat import ESTIMATES, MEASURED, LogError, has_truth, read_log, write_csv
from ..metrics import compute_metrics
from .common import add_estimator_arguments, check_vehicle_file, metrics_summary, progress_bar, progress_enabled

#: the files `vdse replay` writes into --out
OUTPUTS = ("estimates.csv", "metrics.json")


def _log_or_mcap(value: str) -> str:
    """``--input``: an MCAP file (by its magic bytes), else a readable UTF-8 text file."""
    from ..recording.mcapfile import is_mcap
    if Path(value).is_file() and is_mcap(value):
        return value
    return cliargs.input_file(True, "CSV log or MCAP file")(value)


def add_arguments(p):
    p.add_argument("--input", required=True, type=_log_or_mcap,
                   metavar="LOG.csv|RUN.mcap",
                   help="log in the vdse log format, or an MCAP file of `vdse record`/`vdse export` (its sensors)")
    p.add_argument("--out", required=True, type=cliargs.output_dir, metavar="DIR",
                   help="output folder (estimates.csv, metrics.json)")
    add_estimator_arguments(p)
    p.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                   help="progress bar on stderr (auto: only when stderr is a terminal)")


class Progress:
    """A progress bar (tqdm) on stderr; nothing when disabled. ``update(k)``: sample k is done."""

    def __init__(self, total: int, enabled: bool):
        self.bar = progress_bar(total) if enabled else None

    def update(self, k: int):
        if self.bar is not None:
            self.bar.update(k + 1 - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def replay_log(log: dict, vehicle_file=None, state_filter="asrckf", mu_method="sp", progress=None,
               backend=None, checks: dict | None = None) -> dict:
    """Run the estimator over every row of ``log``; returns the estimate columns.

    Parameters
    ----------
    log : dict
        Columns of a log (at least MEASURED).
    vehicle_file : str or Path or None
        Vehicle TOML (None: the paper car).
    state_filter : {"asrckf", "srckf"}
        The state filter.
    mu_method : {"sp", "ss"}
        The friction estimator.
    progress : Progress or None
        Told of every sample.
    backend : None
        Ignored (the compiled kernels always run; kept for old callers).
    checks : dict, optional
        Filled with the state filter's self-checks of the vehicle file (services/state_ckf/selfcheck.py).

    Returns
    -------
    dict
        Column name -> array, for every column of ESTIMATES.
    """
    est = Estimator(state_filter=state_filter, mu_method=mu_method, vehicle_file=vehicle_file)
    n = len(log["t"])
    chunk = max(1, n // 100) if progress is not None else n
    parts = []
    for k0 in range(0, n, chunk):
        parts.append(est.replay({c: log[c][k0:k0 + chunk] for c in MEASURED}))
        if progress is not None:
            progress.update(min(k0 + chunk, n) - 1)
    if checks is not None:
        checks.update(est.self_checks())
    return {c: np.concatenate([p[c] for p in parts]) for c in ESTIMATES}


def read_input(path) -> dict:
    """A CSV log, or the sensors (+ truth) of one vehicle's MCAP file (:mod:`vdse.recording`)."""
    from ..recording.mcapfile import McapMissing, is_mcap
    if not is_mcap(path):
        return read_log(path)
    try:
        from ..recording.mcapfile import read_log_mcap
        return read_log_mcap(path)
    except McapMissing as e:
        raise LogError(str(e)) from None


def run(args) -> int:
    # every check before the replay: the log, the vehicle file, then the output folder
    log = read_input(args.input)
    check_vehicle_file(args.vehicle)
    out = cliargs.probe_dir(args.out)
    cliargs.probe_files(out, OUTPUTS)
    bar = Progress(len(log["t"]), progress_enabled(args.progress))
    checks: dict = {}
    try:
        cols = replay_log(log, args.vehicle, args.state_filter, args.mu_method, bar, checks=checks)
    finally:
        bar.close()
    write_csv(out / "estimates.csv", cols, ESTIMATES)
    for msg in checks.get("messages", []):
        print(f"vehicle file check: {msg}")
    if not checks.get("messages"):
        known = [k for k, v in checks.items() if k != "messages" and v["ratio"] is not None]
        print("vehicle file checks: nothing to report" + (f" ({', '.join(known)} checked)" if known else
                                                          " (not enough free rolling, acceleration or cornering)"))
    if has_truth(log):
        metrics = compute_metrics(cols, log)
        metrics["self_checks"] = checks
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        print(metrics_summary(metrics))
        print()
    print(f"wrote {out / 'estimates.csv'} ({len(log['t'])} samples)"
          + (f" and {out / 'metrics.json'}" if has_truth(log) else " (the log has no truth: no metrics)"))
    return 0
