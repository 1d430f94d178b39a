"""`vdse status`: the live stages of each vehicle (liveliness tokens) and each stage's counters.

With many vehicles (more than ``--limit``, default 50) it first asks every stage process for a summary
(``vdse/*/stats/*?summary``: one reply per process with its vehicle ids and summed counters), prints it,
and then the counters of one page of vehicles (``--offset``, ``--limit``; sorted ids), asked for by id range
(``?from=A;to=B``), so the answer stays small and quick with 10,000 vehicles. Two processes answering for
the same vehicle and stage (two copies of a stage) are shown as ``copies``.
"""
from __future__ import annotations

import json
import sys

import msgpack

DEFAULT_LIMIT = 50


def add_arguments(p) -> None:
    from services.common.zconfig import add_config_arguments
    add_config_arguments(p)
    p.add_argument("--run", metavar="DIR", action="append", default=[],
                   help="a `vdse run` output folder: connect to the endpoints in its endpoints.json (repeatable)")
    p.add_argument("--vehicle-id", default="*", help="vehicle id or '*' (default: all)")
    p.add_argument("--timeout", type=float, default=2.0, help="query timeout [s]")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--limit", type=int, default=DEFAULT_LIMIT,
                   help=f"with more vehicles than this, print a summary and one page of this many "
                        f"(default {DEFAULT_LIMIT})")
    p.add_argument("--offset", type=int, default=0, help="first vehicle of the page (sorted ids; default 0)")


def run_endpoints(folder) -> list[str]:
    """The Zenoh endpoints of a `vdse run` output folder (its endpoints.json)."""
    from pathlib import Path
    p = Path(folder) / "endpoints.json"
    try:
        rows = json.loads(p.read_text())
        return [e for r in rows for e in r.get("endpoints", [])]
    except FileNotFoundError:
        raise SystemExit(f"vdse status: error: --run {folder}: no endpoints.json there (is it a `vdse run` "
                         f"output folder?)") from None
    except (OSError, ValueError, AttributeError, TypeError) as e:
        raise SystemExit(f"vdse status: error: {p}: unreadable ({e})") from None


def _get(session, selector: str, timeout: float):
    import zenoh
    # no consolidation: two copies of a stage answer on the same key, both replies are wanted
    return session.get(selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE)


def _merge(out: dict, vid: str, stage: str, stats: dict) -> None:
    cur = out.setdefault(vid, {}).setdefault(stage, {})
    pid = stats.get("pid")
    if cur.get("pid") is not None and pid is not None and pid != cur["pid"]:
        copies = cur.setdefault("copies", [cur["pid"]])
        if pid not in copies:
            copies.append(pid)
            cur.setdefault("other_copies", []).append(stats)
        return
    cur.update(stats)


def collect(session, vehicle_id: str = "*", timeout: float = 2.0, selector_params: str = "",
            liveliness: bool = True) -> dict:
    """{vehicle: {stage: stats-dict or {} when the stage is alive but did not answer}}; a stage answered by
    two processes has ``copies: [pid, pid]``."""
    out: dict[str, dict] = {}
    if liveliness:
        for r in session.liveliness().get(f"vdse/{vehicle_id}/alive/*", timeout=timeout):
            if r.ok is not None:
                parts = str(r.ok.key_expr).split("/")
                if "*" not in parts[1]:
                    out.setdefault(parts[1], {}).setdefault(parts[3], {})
    sel = f"vdse/{vehicle_id}/stats/*" + (f"?{selector_params}" if selector_params else "")
    for r in _get(session, sel, timeout):
        if r.ok is None:
            continue
        parts = str(r.ok.key_expr).split("/")
        if "*" in parts[1]:
            continue             # a summary (from an answer to another query)
        try:
            stats = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
        except Exception:  # noqa: BLE001
            stats = {"error": "undecodable stats"}
        _merge(out, parts[1], parts[3], stats if isinstance(stats, dict) else {"error": "stats not a map"})
    return out


def summaries(session, vehicle_id: str = "*", timeout: float = 2.0) -> list[dict]:
    """One map per stage process that answers ``?summary`` (``stage``, ``pid``, ``ids``, summed counters);
    a process that does not know the parameter (an older stage, the simulator) answers with its usual stats,
    turned into a summary of its one vehicle."""
    got = []
    for r in _get(session, f"vdse/{vehicle_id}/stats/*?summary", timeout):
        if r.ok is None:
            continue
        parts = str(r.ok.key_expr).split("/")
        try:
            d = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
        except Exception:  # noqa: BLE001
            continue
        if not isinstance(d, dict):
            continue
        if "ids" not in d:
            d = {**d, "ids": [parts[1]] if "*" not in parts[1] else []}
        if "*" not in vehicle_id:
            d["ids"] = [v for v in d["ids"] if v == vehicle_id]
        d.setdefault("stage", parts[3] if len(parts) > 3 else "?")
        got.append(d)
    return got


def collect_page(session, vehicle_id: str = "*", timeout: float = 2.0, offset: int = 0,
                 limit: int = DEFAULT_LIMIT) -> tuple[dict, dict]:
    """(summary, page): the summary of every stage process and the counters of vehicles
    ``offset .. offset + limit - 1`` of the sorted ids."""
    sums = summaries(session, vehicle_id, timeout)
    ids = sorted({v for s in sums for v in s.get("ids", ())})
    page_ids = ids[max(0, offset):max(0, offset) + max(0, limit)]
    summary = {"vehicles": len(ids), "offset": offset, "limit": limit, "shown": len(page_ids),
               "processes": [{k: s.get(k) for k in ("stage", "impl", "pid", "mode", "published", "errors",
                                                    "counters", "rejected", "process")}
                             | {"vehicles": len(s.get("ids", ()))} for s in sums]}
    if not page_ids:
        return summary, {}
    if len(ids) <= limit and offset == 0:
        page = collect(session, vehicle_id, timeout)
    else:
        page = collect(session, vehicle_id, timeout, f"from={page_ids[0]};to={page_ids[-1]};limit={limit}",
                       liveliness=False)
        page = {v: page[v] for v in page_ids if v in page}
    return summary, page


def format_summary(summary: dict) -> str:
    lines = [f"{summary['vehicles']} vehicles; showing {summary['shown']} from #{summary['offset']} "
             f"(--offset, --limit)"]
    for p in sorted(summary["processes"], key=lambda p: (str(p.get("stage")), str(p.get("pid")))):
        rej = sum((p.get("rejected") or {}).values())
        proc = p.get("process") or {}
        lines.append(f"  {p.get('stage', '?'):<16}pid {p.get('pid', '?'):<8}{p.get('vehicles', 0):>6} vehicles"
                     f"  published {p.get('published', '')}  rejected {rej}"
                     + "".join(f"  {k} {proc[k]}" for k in ("refused_vehicles", "evicted", "rejected_unknown")
                               if proc.get(k)))
    return "\n".join(lines)


def _row(name: str, s: dict) -> list:
    recv = ",".join(f"{k}={v}" for k, v in (s.get("received") or {}).items())
    rej = ",".join(f"{k}={v}" for k, v in (s.get("rejected") or {}).items()) or "-"
    cnt = ",".join(f"{k}={v}" for k, v in (s.get("counters") or {}).items() if k != "processed") or "-"
    copies = f"COPIES: pids {','.join(map(str, s['copies']))}" if s.get("copies") else ""
    return [name, s.get("impl", "?" if s else "(no stats answer)"), s.get("mode", ""), recv, s.get("processed", ""),
            s.get("published", ""), rej, cnt + (f"  {copies}" if copies else "")]


def format_table(status: dict) -> str:
    """One aligned table per vehicle: each stage's implementation, mode and counters (and each copy of it)."""
    from tabulate import tabulate
    out = []
    for vid in sorted(status):
        rows = []
        for stage in sorted(status[vid]):
            s = status[vid][stage]
            rows.append(_row(stage, s))
            rows += [_row(f"(copy pid {o.get('pid')})", o) for o in s.get("other_copies") or ()]
        out.append(f"vehicle {vid}\n" + tabulate(rows, headers=["stage", "impl", "mode", "received", "processed",
                                                                "published", "rejected", "counters"],
                                                 disable_numparse=True))
    return "\n\n".join(out) if out else "no live stage found"


def run(args) -> int:
    import zenoh

    from services.common.zconfig import get_config_from_args, use_edge_runtime

    from . import supervisor
    extra: list[str] = [e for d in args.run for e in run_endpoints(d)]
    found_by = ""
    if not (args.connect or args.listen or args.config or args.multicast_scouting or extra):
        live = supervisor.live_runs()       # every live `vdse run` of this host registered its endpoints
        extra = [e for entry in live for r in entry.get("endpoints", []) for e in r.get("endpoints", [])]
        found_by = f"{len(live)} live `vdse run` on this host ({supervisor.runs_dir()})"
        if not extra:
            print("vdse status: no live `vdse run` on this host and no --connect/--listen/--config/--run given; "
                  "for stages started by hand give --connect tcp/HOST:PORT of each (peers answer for "
                  "themselves) or of their router", file=sys.stderr)
            return 1
    if extra:
        args.connect = list(args.connect or []) + extra
    use_edge_runtime()
    zenoh.init_log_from_env_or("error")
    with zenoh.open(get_config_from_args(args)) as session:
        summary, st = collect_page(session, args.vehicle_id, args.timeout, args.offset, args.limit)
        if not summary["processes"]:          # nothing answered the summary: what is alive, at least
            st = collect(session, args.vehicle_id, args.timeout)
    paged = summary["vehicles"] > len(st) or args.offset > 0
    if found_by and not args.json:
        print(f"found by: {found_by}", file=sys.stderr)
    if args.json:
        print(json.dumps(st, indent=2, default=str))
        if paged:
            print(format_summary(summary), file=sys.stderr)
    else:
        if paged:
            print(format_summary(summary))
        print(format_table(st))
    return 0 if st else 1
