"""`vdse export`: a CSV log or a replay/run folder as an MCAP file (the layout of `vdse record`).

A log (``LOG.csv``) gives ``sensors`` and, when it has the truth columns, ``truth``. A folder (the output
of `vdse replay` or `vdse run`) gives its ``log.csv`` (or ``--sensors LOG.csv`` for a replay folder, which has no
log of its own) and adds ``tire_force``, ``state`` and ``mu`` from its ``estimates.csv``: an estimate row is
joined to the log row of the same ``t``. estimates.csv has no covariance, so the ``state`` channel's
schema requires only ``seq`` and ``t`` there; the standard deviations ``vx_std``, ``vy_std``,
``yaw_rate_std`` and the friction interval ``mu_lo_*``/``mu_hi_*`` are exported when the file has them.
``seq`` is the log's row index; log time and publish time are the sample time ``t``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from services.common import schema as wire
from services.common.logformat import ESTIMATES, MEASURED, TRUTH, LogError, has_truth, read_log

RUN_ID = "export"
IMPL = "vdse:export"


def add_arguments(p) -> None:
    p.add_argument("--input", required=True, metavar="LOG.csv|DIR",
                   help="a log in the vdse log format, or a replay/run folder (log.csv + estimates.csv)")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="the MCAP file to write (overwritten)")
    p.add_argument("--sensors", metavar="LOG.csv", default=None,
                   help="with a folder: the sensor log its estimates come from (default: DIR/log.csv; a replay "
                        "folder has none)")
    p.add_argument("--vehicle-id", default="ego", help="vehicle id of the keys (default: ego)")


def _fields(topic: str) -> list[str]:
    from vdse.recording.schemas import OPTIONAL
    return [f.name for f in wire.FIELDS[topic] if f.kind == "float"] + [n for n, _, _ in OPTIONAL.get(topic, ())]


def export(log: dict, out: str | Path, vehicle_id: str = "ego", estimates: dict | None = None) -> dict:
    """Write ``log`` (and ``estimates``) as an MCAP file of vdse messages.

    Parameters
    ----------
    log : dict of str -> ndarray
        MEASURED (+ TRUTH) columns (:func:`services.common.logformat.read_log`).
    out : str or Path
        The MCAP file to write.
    vehicle_id : str
        Vehicle id of the keys.
    estimates : dict of str -> ndarray, optional
        ESTIMATES columns (+ optional ``*_std``, ``mu_lo_*``, ``mu_hi_*``), each row's ``t`` one of the log's.

    Returns
    -------
    dict
        Messages written by topic.

    Raises
    ------
    LogError
        A value outside the wire schema's range, or an estimate whose ``t`` is not in the log.
    """
    from vdse.recording.mcapfile import McapLog
    n = len(log["t"])
    truth = has_truth(log) and all(c in log for c in TRUTH)
    rows_of: dict[int, int] = {}
    if estimates is not None:
        index = {float(t): k for k, t in enumerate(log["t"])}
        for r, t in enumerate(estimates["t"]):
            k = index.get(float(t))
            if k is None:
                raise LogError(f"estimates row {r + 2}: t = {float(t)!r} is not a sample time of the log")
            rows_of[k] = r
    names = {t: [c for c in _fields(t) if estimates is not None and c in estimates] for t in ("tire_force", "state", "mu")}
    env = {"run": RUN_ID, "impl": IMPL}
    meta = {"command": "vdse export", "samples": str(n), "estimates": str(len(rows_of))}
    with McapLog(out, relaxed=("state",) if estimates is not None else (), metadata=meta, flush_s=1e9) as mlog:
        for k in range(n):
            items = [("sensors", {c: float(log[c][k]) for c in MEASURED})]
            if truth:
                items.append(("truth", {c: float(log[c][k]) for c in ("t",) + TRUTH}))
            r = rows_of.get(k)
            if r is not None:
                for topic in ("tire_force", "state", "mu"):
                    items.append((topic, {c: float(estimates[c][r]) for c in names[topic]}))
            for topic, fields in items:
                msg = {**fields, "seq": k, "schema": wire.SCHEMA_VERSION, "stage": wire.PRODUCER[topic], **env}
                if topic != "state":
                    try:
                        wire.validate(topic, msg)
                    except wire.SchemaError as e:
                        raise LogError(f"sample {k} (t = {fields['t']!r}): {topic} does not fit the schema: {e}") from None
                mlog.write_message(wire.key(vehicle_id, topic), topic, msg)
        return dict(mlog.written)


def run(args) -> int:
    from vdse.recording.mcapfile import McapMissing, require_mcap
    try:
        require_mcap()
    except McapMissing as e:
        print(f"vdse export: error: {e}", file=sys.stderr)
        return 2
    src = Path(args.input)
    estimates = None
    if src.is_dir():
        log_path = Path(args.sensors) if args.sensors else src / "log.csv"
        if not log_path.exists():
            raise LogError(f"{src}: no log.csv (a replay folder: give the log it replayed with --sensors LOG.csv)")
        log = read_log(log_path)
        est_path = src / "estimates.csv"
        if est_path.exists():
            estimates = read_log(est_path, ESTIMATES)
    else:
        if args.sensors:
            raise LogError("--sensors goes with a folder --input")
        log = read_log(src)
    written = export(log, args.out, args.vehicle_id, estimates)
    print(json.dumps({"file": str(args.out), "written": written}))
    return 0
