"""`vdse replay`: the three estimator cores in one process on a log, with the pipeline's mu feedback."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..estimator import Estimator
from services.common.logformat import ESTIMATES, MEASURED, LogError, has_truth, read_log, write_csv
from ..metrics import compute_metrics


def add_arguments(p):
    p.add_argument("--input", required=True, metavar="LOG.csv|RUN.mcap",
                   help="log in the vdse log format, or an MCAP file of `vdse record`/`vdse export` (its sensors)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (estimates.csv, metrics.json)")
    p.add_argument("--vehicle", metavar="FILE", help="vehicle TOML (default: the paper's car)")
    p.add_argument("--state-filter", choices=("asrckf", "srckf"), default="asrckf")
    p.add_argument("--mu-method", choices=("sp", "ss"), default="sp")
    p.add_argument("--backend", choices=("numpy", "numba"), default="numpy",
                   help="numpy: the reference implementation; numba: the same numerics compiled (pip install -e '.[fast]')")
    p.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                   help="progress bar on stderr (auto: only when attached to a terminal)")


class Progress:
    """A minimal progress bar on a terminal; silent otherwise."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.last = total, enabled, -1

    def update(self, k: int):
        if not self.enabled:
            return
        pct = int(100 * (k + 1) / self.total)
        if pct != self.last:
            self.last = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r[{bar:<25}] {pct:3d}% ({k + 1}/{self.total})")
            if k + 1 == self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def replay_log(log: dict, vehicle_file=None, state_filter="asrckf", mu_method="sp", progress=None,
               backend="numpy") -> dict:
    """Run the estimator over every row of ``log``; returns the estimate columns."""
    est = Estimator(state_filter=state_filter, mu_method=mu_method, vehicle_file=vehicle_file, backend=backend)
    n = len(log["t"])
    cols = {c: np.empty(n) for c in ESTIMATES}
    for k in range(n):
        row = est.step({c: float(log[c][k]) for c in MEASURED})
        for c in ESTIMATES:
            cols[c][k] = row[c]
        if progress is not None:
            progress.update(k)
    return cols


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
    log = read_input(args.input)
    enabled = args.progress == "always" or (args.progress == "auto" and sys.stderr.isatty())
    cols = replay_log(log, args.vehicle, args.state_filter, args.mu_method, Progress(len(log["t"]), enabled),
                      args.backend)
    out = Path(args.out)
    write_csv(out / "estimates.csv", cols, ESTIMATES)
    if has_truth(log):
        metrics = compute_metrics(cols, log)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        print(json.dumps(metrics["state"]))
    print(f"wrote {out / 'estimates.csv'} ({len(log['t'])} samples)")
    return 0
