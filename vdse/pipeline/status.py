"""`vdse status`: the live stages of each vehicle (liveliness tokens) and each stage's counters."""
from __future__ import annotations

import json
import sys

import msgpack


def add_arguments(p) -> None:
    from services.common.zconfig import add_config_arguments
    add_config_arguments(p)
    p.add_argument("--run", metavar="DIR", action="append", default=[],
                   help="a `vdse run` output folder: connect to the endpoints in its endpoints.json (repeatable)")
    p.add_argument("--vehicle-id", default="*", help="vehicle id or '*' (default: all)")
    p.add_argument("--timeout", type=float, default=2.0, help="query timeout [s]")
    p.add_argument("--json", action="store_true", help="print JSON")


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


def collect(session, vehicle_id: str = "*", timeout: float = 2.0) -> dict:
    """{vehicle: {stage: stats-dict or {} when the stage is alive but did not answer}}."""
    out: dict[str, dict] = {}
    for r in session.liveliness().get(f"vdse/{vehicle_id}/alive/*", timeout=timeout):
        if r.ok is not None:
            parts = str(r.ok.key_expr).split("/")
            out.setdefault(parts[1], {})[parts[3]] = {}
    for r in session.get(f"vdse/{vehicle_id}/stats/*", timeout=timeout):
        if r.ok is None:
            continue
        parts = str(r.ok.key_expr).split("/")
        try:
            stats = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
        except Exception:  # noqa: BLE001
            stats = {"error": "undecodable stats"}
        out.setdefault(parts[1], {}).setdefault(parts[3], {}).update(stats)
    return out


def format_table(status: dict) -> str:
    """One aligned table per vehicle: each stage's implementation, mode and counters."""
    from tabulate import tabulate
    out = []
    for vid in sorted(status):
        rows = []
        for stage in sorted(status[vid]):
            s = status[vid][stage]
            recv = ",".join(f"{k}={v}" for k, v in (s.get("received") or {}).items())
            rej = ",".join(f"{k}={v}" for k, v in (s.get("rejected") or {}).items()) or "-"
            cnt = ",".join(f"{k}={v}" for k, v in (s.get("counters") or {}).items() if k != "processed") or "-"
            rows.append([stage, s.get("impl", "?" if s else "(no stats answer)"), s.get("mode", ""), recv,
                         s.get("processed", ""), s.get("published", ""), rej, cnt])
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
        st = collect(session, args.vehicle_id, args.timeout)
    if found_by and not args.json:
        print(f"found by: {found_by}", file=sys.stderr)
    print(json.dumps(st, indent=2, default=str) if args.json else format_table(st))
    return 0 if st else 1
