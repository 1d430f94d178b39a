"""Helpers for tests and demos of the distributed pipeline (short logs, replay reference)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from vdse.logformat import ESTIMATES, MEASURED, TRUTH, write_csv


def short_log(path: str | Path, scenario: str = "serpentine", duration: float = 3.0, rate_hz: float = 100.0,
              seed: int = 0) -> Path:
    """Simulate the first ``duration`` s of a shipped scenario and write it as a log CSV."""
    from services.sensor_sim import core as sim
    scn = sim.load_scenario(scenario)
    if hasattr(scn, "duration"):
        scn = dataclasses.replace(scn, duration=float(duration))
    log = sim.simulate(scn, rate_hz=rate_hz, seed=seed)
    order = list(MEASURED) + [c for c in TRUTH if c in log]
    write_csv(path, log, order)
    return Path(path)


def replay_columns(log: dict, state_filter: str = "asrckf", mu_method: str = "sp") -> dict[str, np.ndarray]:
    from vdse.commands.replay import replay_log
    return replay_log(log, None, state_filter, mu_method)


def max_abs_diff(a: dict, b: dict, columns=ESTIMATES) -> dict[str, float]:
    return {c: float(np.max(np.abs(np.asarray(a[c]) - np.asarray(b[c])))) for c in columns}
