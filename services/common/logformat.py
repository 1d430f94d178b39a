"""The one vocabulary of the project: CSV log columns, which are also the wire message field names.

SI units (s, rad, rad/s, N m, m/s^2, N). ISO axes: x forward, y left, z up; yaw rate positive
counter-clockwise seen from above; ``fl`` = front left, at +y. ``steer`` = front road-wheel angle,
positive to the left. ``torque_*`` = drive minus brake torque, positive drives the wheel forward.
``ax``, ``ay`` = body-frame CG accelerations as an IMU reads them without gravity
(ax = dvx/dt - r vy, ay = dvy/dt + r vx). Slip ratio positive when driving. beta = atan(vy/vx).
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from .params import WHEELS


def per_wheel(prefix: str) -> tuple[str, ...]:
    return tuple(f"{prefix}_{w}" for w in WHEELS)


#: Measured columns every log must have, in this order.
MEASURED = ("t", "steer", *per_wheel("omega"), *per_wheel("torque"), "ax", "ay", "yaw_rate")

#: Optional truth columns (a simulator writes all of them).
TRUTH = ("true_vx", "true_vy", "true_yaw_rate", "true_beta",
         *per_wheel("true_fx"), *per_wheel("true_fy"), *per_wheel("true_fz"),
         *per_wheel("true_slip"), *per_wheel("true_alpha"), *per_wheel("true_mu"))

#: Estimate columns written by `vdse replay` and `vdse run`.
ESTIMATES = ("t", "vx", "vy", "yaw_rate", "beta", "vx_std", "vy_std", "yaw_rate_std", "cov_vx_vy", "cov_vx_yaw_rate",
             "cov_vy_yaw_rate", "nis", "nis_dof", "yaw_rate_offset", "yaw_rate_offset_std",
             "ax_bias", "ax_bias_std", "low_speed", "recovering",
             *per_wheel("fx"), *per_wheel("fz"), *per_wheel("slip"), *per_wheel("alpha"),
             *per_wheel("mu"), *per_wheel("mu_lo"), *per_wheel("mu_hi"), *per_wheel("mu_valid"), *per_wheel("fy"),
             *per_wheel("fx_std"))


class LogError(ValueError):
    """A log file is missing a column, has a non-numeric cell, or is otherwise unusable."""


def read_log(path: str | Path, required: Iterable[str] = MEASURED) -> dict[str, np.ndarray]:
    """Read a CSV log into a dict of float arrays. Extra columns are kept (callers ignore them).

    Raises :class:`LogError` naming the column (and the row, 1-based data row number counting the
    header as row 1) for a missing required column or a non-numeric / non-finite measured cell.
    """
    p = Path(path)
    try:
        fh = open(p, newline="")
    except FileNotFoundError:
        raise LogError(f"{p}: file not found") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise LogError(f"{p}: empty file (no header)") from None
        required = tuple(required)
        missing = [c for c in required if c not in header]
        if missing:
            raise LogError(f"{p}: missing required column(s): {', '.join(missing)}")
        rows = list(reader)
    if not rows:
        raise LogError(f"{p}: no data rows")
    idx = {name: i for i, name in enumerate(header)}
    out: dict[str, np.ndarray] = {}
    for name, i in idx.items():
        col = np.empty(len(rows))
        for r, row in enumerate(rows):
            try:
                col[r] = float(row[i])
            except (ValueError, IndexError):
                cell = row[i] if i < len(row) else "<missing>"
                raise LogError(f"{p}: column '{name}', row {r + 2}: not a number: {cell!r}") from None
            if name in required and not math.isfinite(col[r]):
                raise LogError(f"{p}: column '{name}', row {r + 2}: not finite: {row[i]!r}")
        out[name] = col
    t = out["t"] if "t" in out else None
    if t is not None and len(t) > 1:
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if bad.size:
            raise LogError(f"{p}: column 't', row {bad[0] + 3}: time does not increase")
    return out


def has_truth(log: Mapping[str, np.ndarray]) -> bool:
    return all(c in log for c in ("true_vx", "true_vy", "true_yaw_rate", "true_beta"))


def format_value(v: float) -> str:
    """Shortest repr that round-trips a float exactly (so CSV files compare to 1e-9 and better)."""
    return repr(float(v))


def write_csv(path: str | Path, columns: Mapping[str, np.ndarray], order: Iterable[str]) -> None:
    order = list(order)
    n = len(next(iter(columns.values())))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    buf.write(",".join(order) + "\n")
    cols = [np.asarray(columns[c], dtype=float) for c in order]
    for k in range(n):
        buf.write(",".join(format_value(c[k]) for c in cols) + "\n")
    p.write_text(buf.getvalue())

