"""`vdse view`: a live Foxglove WebSocket server fed from the bus (:mod:`vdse.liveview`).

Open Foxglove (or Lichtblick), "Open connection" -> Foxglove WebSocket -> ``ws://HOST:PORT``, and import
the layout ``deploy/foxglove/vdse-layout.json`` (states with truth, per-wheel mu with its interval, stage
health of vehicle ``ego``). Ctrl-C or SIGTERM stops it.
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

LAYOUT = Path(__file__).resolve().parents[2] / "deploy" / "foxglove" / "vdse-layout.json"


def add_arguments(p) -> None:
    from services.common.zconfig import add_config_arguments
    add_config_arguments(p)
    p.add_argument("--vehicle-id", default="*", help="vehicle id or '*' (default: every vehicle)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address of the WebSocket server (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8765, help="port of the WebSocket server (default 8765; 0: any)")
    p.add_argument("--health-s", type=float, default=1.0, metavar="S",
                   help="poll the stages' liveliness and counters every S seconds (default 1; 0: off)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")


def run(args) -> int:
    from vdse.liveview import LiveView, ViewMissing, require_foxglove
    try:
        require_foxglove()
    except ViewMissing as e:
        print(f"vdse view: error: {e}", file=sys.stderr)
        return 2
    if not 0 <= args.port <= 65535 or args.health_s < 0:
        print("vdse view: error: --port must be 0..65535 and --health-s >= 0", file=sys.stderr)
        return 2
    import zenoh

    from services.common.zconfig import get_config_from_args, use_edge_runtime
    if not (args.connect or args.listen or args.config or args.multicast_scouting):
        print("vdse view: note: no --connect/--listen/--config given and multicast scouting is off; "
              "give --connect tcp/HOST:PORT of a stage or router", file=sys.stderr)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"vdse view: warning: serving on {args.host}: anyone who reaches it sees the bus (no authentication)",
              file=sys.stderr)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    use_edge_runtime()
    zenoh.init_log_from_env_or("error")
    with zenoh.open(get_config_from_args(args)) as session:
        try:
            view = LiveView(session, args.vehicle_id, args.host, args.port, args.health_s)
        except Exception as e:  # noqa: BLE001 - e.g. the port is taken: say so, no traceback
            print(f"vdse view: error: cannot start the WebSocket server on {args.host}:{args.port}: {e}",
                  file=sys.stderr)
            return 1
        layout = f"; layout: {LAYOUT}" if LAYOUT.exists() else ""
        print(f"vdse view: serving vdse/{args.vehicle_id} on ws://{args.host}:{view.port}{layout}",
              file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            while not stop.wait(0.1):
                if args.duration is not None and time.monotonic() - t0 >= args.duration:
                    break
        finally:
            counts = view.close()
    print(json.dumps(counts))
    return 0
