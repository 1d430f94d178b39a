"""`vdse status`: the live stages of each vehicle (liveliness tokens) and each stage's counters."""
from __future__ import annotations

import json
import sys

import msgpack


def add_arguments(p) -> None:
    from services.common.zconfig import add_config_arguments
    add_config_arguments(p)
    p.add_argument("--vehicle-id", default="*", help="vehicle id or '*' (default: all)")
    p.add_argument("--timeout", type=float, default=2.0, help="query timeout [s]")
    p.add_argument("--json", action="store_true", help="print JSON")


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
    lines = []
    for vid in sorted(status):
        lines.append(f"vehicle {vid}")
        lines.append(f"  {'stage':<16}{'impl':<24}{'mode':<10}{'received':<28}{'processed':>10}"
                     f"{'published':>10}  rejected / counters")
        for stage in sorted(status[vid]):
            s = status[vid][stage]
            recv = ",".join(f"{k}={v}" for k, v in (s.get("received") or {}).items())
            rej = ",".join(f"{k}={v}" for k, v in (s.get("rejected") or {}).items()) or "-"
            cnt = ",".join(f"{k}={v}" for k, v in (s.get("counters") or {}).items() if k != "processed")
            lines.append(f"  {stage:<16}{s.get('impl', '?'):<24}{s.get('mode', ''):<10}{recv:<28}"
                         f"{s.get('processed', ''):>10}{s.get('published', ''):>10}  {rej}  {cnt}")
    return "\n".join(lines) if lines else "no live stage found"


def run(args) -> int:
    import zenoh

    from services.common.zconfig import get_config_from_args, use_edge_runtime
    if not (args.connect or args.listen or args.config or args.multicast_scouting):
        print("vdse status: note: no --connect/--listen/--config given and multicast scouting is off; "
              "give --connect tcp/HOST:PORT of a stage or router", file=sys.stderr)
    use_edge_runtime()
    zenoh.init_log_from_env_or("error")
    with zenoh.open(get_config_from_args(args)) as session:
        st = collect(session, args.vehicle_id, args.timeout)
    print(json.dumps(st, indent=2, default=str) if args.json else format_table(st))
    return 0
