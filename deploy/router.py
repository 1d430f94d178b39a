#!/usr/bin/env python3
"""A Zenoh router as a Python process (no zenohd binary is available here).

    python deploy/router.py [--config deploy/router.json5] [--listen ENDPOINT] [--cfg KEY:VALUE]

The default config listens on loopback only and authenticates nobody; across hosts use the one written
by ``deploy/secure/make_credentials.py`` (``--config /etc/vdse/secure/router.json5``). Listening beyond
loopback without authentication prints a warning (``services/common/zconfig.py``). Runs until SIGINT/SIGTERM, then closes the session. ``--status-interval S`` prints the live vdse stages
(liveliness tokens ``vdse/*/alive/*``) every S seconds.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

HERE = Path(__file__).resolve().parent


def main(conf: zenoh.Config, status_interval: float = 0.0, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    with zenoh.open(conf) as session:
        print(f"router {session.zid()} up", flush=True)
        last = 0.0
        while not stop.wait(0.1):
            if status_interval > 0 and time.monotonic() - last >= status_interval:
                last = time.monotonic()
                alive = sorted(str(r.ok.key_expr) for r in session.liveliness().get("vdse/*/alive/*", timeout=0.5)
                               if r.ok is not None)
                print("alive: " + (", ".join(alive) or "-"), flush=True)
    print("router stopped", flush=True)
    return 0


def cli(argv=None) -> int:
    sys.path.insert(0, str(HERE.parent))
    from services.common.zconfig import get_config_from_args
    p = argparse.ArgumentParser(prog="router.py", description=__doc__.splitlines()[0])
    p.add_argument("--config", "-c", default=str(HERE / "router.json5"), help="router json5 config")
    p.add_argument("--listen", "-l", action="append", metavar="ENDPOINT", help="listen endpoints (replace the config's)")
    p.add_argument("--connect", "-e", action="append", metavar="ENDPOINT", help="other routers to connect to")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="any config key (JSON5 value)")
    p.add_argument("--status-interval", type=float, default=0.0, help="print live stages every S s (0: never)")
    args = p.parse_args(argv)
    args.mode = "router"
    args.multicast_scouting = None
    conf = get_config_from_args(args)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    zenoh.init_log_from_env_or("error")
    return main(conf, args.status_interval, stop)


if __name__ == "__main__":
    sys.exit(cli())
