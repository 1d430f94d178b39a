"""`vdse record`: attach to a running deployment and record its vdse topics into an MCAP file.

Every message of the chosen topics (default: sensors, truth, tire_force, state, mu, diagnostics and the
stages' liveliness changes) of ``--vehicle-id`` (default ``*``: every vehicle) is written as JSON with a
JSON schema generated from the wire schema, so Foxglove and Lichtblick open the file with no plugin
(:mod:`vdse.recording`). Ctrl-C (or SIGTERM, or ``--duration``) closes the file cleanly; a recorder that
is killed leaves its closed chunks (every ``--flush-s``), which ``vdse record --recover FILE --out
FIXED.mcap`` copies into a complete file.
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time


def add_arguments(p) -> None:
    from services.common.zconfig import add_config_arguments
    add_config_arguments(p)
    p.add_argument("--out", required=True, metavar="RUN.mcap", help="the MCAP file to write (overwritten)")
    p.add_argument("--vehicle-id", default="*", help="vehicle id or '*' (default: every vehicle)")
    p.add_argument("--keys", nargs="+", metavar="KEY", default=None,
                   help="what to record: some of sensors, truth, tire_force, state, mu, diagnostics, alive "
                        "(space or comma separated; default: all)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C or SIGTERM)")
    p.add_argument("--flush-s", type=float, default=0.5, metavar="S",
                   help="close the open chunk at least every S seconds: what a killed recorder can lose (default 0.5)")
    p.add_argument("--status-s", type=float, default=0.0, metavar="S",
                   help="print the counters every S seconds on stderr (default 0: only at the end)")
    p.add_argument("--callbacks", action="store_true",
                   help="stamp each message's receive time in a Zenoh callback (exact, more CPU per message) "
                        "instead of when the writer takes it from Zenoh's queue (every 10 ms)")
    p.add_argument("--recover", metavar="BROKEN.mcap", default=None,
                   help="do not record: copy the complete records of a truncated file (a killed recorder's) to --out")


def _fail(msg: str, code: int = 2) -> int:
    print(f"vdse record: error: {msg}", file=sys.stderr)
    return code


def run(args) -> int:
    from vdse.recording.bus import parse_keys
    from vdse.recording.mcapfile import McapMissing, recover, require_mcap
    try:
        require_mcap()
    except McapMissing as e:
        return _fail(str(e))
    if args.recover:
        try:
            info = recover(args.recover, args.out)
        except (OSError, ValueError) as e:
            return _fail(str(e))
        print(json.dumps(info))
        return 0
    try:
        kinds = parse_keys(args.keys)
    except ValueError as e:
        return _fail(str(e))
    if args.flush_s <= 0 or (args.duration is not None and args.duration < 0):
        return _fail("--flush-s must be > 0 and --duration >= 0")
    import zenoh

    from services.common.zconfig import get_config_from_args, use_edge_runtime
    from vdse.recording.bus import BusRecorder
    if not (args.connect or args.listen or args.config or args.multicast_scouting):
        print("vdse record: note: no --connect/--listen/--config given and multicast scouting is off; "
              "give --connect tcp/HOST:PORT of a stage or router", file=sys.stderr)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    use_edge_runtime()
    zenoh.init_log_from_env_or("error")
    meta = {"command": "vdse record", "vehicle_id": args.vehicle_id, "keys": ",".join(kinds)}
    try:
        conf = get_config_from_args(args)
    except (ValueError, zenoh.ZError) as e:
        return _fail(f"zenoh configuration: {e}")
    with zenoh.open(conf) as session:
        try:
            rec = BusRecorder(session, args.out, args.vehicle_id, kinds, flush_s=args.flush_s, metadata=meta,
                              mode="callback" if args.callbacks else "channel")
        except OSError as e:
            return _fail(f"cannot write {args.out}: {e}")
        except (zenoh.ZError, ValueError) as e:
            return _fail(f"cannot subscribe to vdse/{args.vehicle_id}/...: {e}")
        print(f"vdse record: recording vdse/{args.vehicle_id}/{{{','.join(kinds)}}} into {args.out} "
              f"(Ctrl-C to stop)", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        last = t0
        try:
            while not stop.wait(0.1):
                now = time.monotonic()
                if args.duration is not None and now - t0 >= args.duration:
                    break
                if args.status_s and now - last >= args.status_s:
                    last = now
                    print(f"vdse record: {json.dumps(rec.counts())}", file=sys.stderr, flush=True)
        finally:
            counts = rec.close()
    counts["file"] = str(args.out)
    print(json.dumps(counts))
    return 0
