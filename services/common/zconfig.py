"""Zenoh configuration from the command line, with the zenoh-python examples' flags.

``--mode``, ``--connect`` (``-e``), ``--listen`` (``-l``), ``--config`` (``-c``), plus ``--cfg KEY:JSON5``
(any config key, as the Rust examples) and ``--multicast-scouting`` (multicast scouting is OFF by default
here: the pipeline uses explicit endpoints; ``--no-multicast-scouting`` is accepted for compatibility).
"""
from __future__ import annotations

import argparse
import json
import os
import socket

import zenoh


#: Zenoh's async runtimes (tx, rx, net, acceptor) all handed over to one application worker thread: on a
#: small edge computer this saves the thread hand-offs of every message. Measured on the 2-core dev machine
#: (bench/README.md, pipeline_latency --numba, 1 kHz): the three services 1.149 -> 1.061 cores, latency
#: p50 1.55 -> 1.07 ms; a bare relay hop 0.132 -> 0.106 ms CPU per message.
EDGE_RUNTIME = ("(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app), "
                "app: (worker_threads: 1))")


def use_edge_runtime() -> str:
    """Select :data:`EDGE_RUNTIME` unless ``ZENOH_RUNTIME`` is set (then the user's choice stands;
    ``ZENOH_RUNTIME='()'`` gives zenoh's own defaults). Must run before the first Zenoh call of the
    process; child processes inherit it. Returns the runtime in use."""
    if not os.environ.get("ZENOH_RUNTIME"):      # an empty value would make zenoh panic: treat as unset
        os.environ["ZENOH_RUNTIME"] = EDGE_RUNTIME
    return os.environ["ZENOH_RUNTIME"]


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", "-m", dest="mode", choices=["peer", "client", "router"], type=str,
                   help="the zenoh session mode (default: peer, or the config file's)")
    g.add_argument("--connect", "-e", dest="connect", metavar="ENDPOINT", action="append", type=str,
                   help="endpoints to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    g.add_argument("--listen", "-l", dest="listen", metavar="ENDPOINT", action="append", type=str,
                   help="endpoints to listen on (repeatable)")
    g.add_argument("--config", "-c", dest="config", metavar="FILE", type=str,
                   help="a zenoh json5 configuration file")
    g.add_argument("--cfg", dest="cfg", metavar="KEY:VALUE", action="append", default=[],
                   help="set any config key to a JSON5 value, e.g. --cfg 'transport/link/tx/lease:1000'")
    ms = g.add_mutually_exclusive_group()
    ms.add_argument("--multicast-scouting", dest="multicast_scouting", action="store_true", default=None,
                    help="enable multicast scouting (off by default)")
    ms.add_argument("--no-multicast-scouting", dest="multicast_scouting", action="store_false",
                    help="disable multicast scouting (the default unless the config file enables it)")


def get_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    conf = zenoh.Config.from_file(args.config) if getattr(args, "config", None) else zenoh.Config()
    if getattr(args, "mode", None):
        conf.insert_json5("mode", json.dumps(args.mode))
    if getattr(args, "connect", None):
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if getattr(args, "listen", None):
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    ms = getattr(args, "multicast_scouting", None)
    if ms is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(ms)))
    elif not getattr(args, "config", None):
        conf.insert_json5("scouting/multicast/enabled", "false")
    for kv in getattr(args, "cfg", None) or []:
        if ":" not in kv:
            raise SystemExit(f"--cfg {kv!r}: expected KEY:VALUE")
        k, v = kv.split(":", 1)
        conf.insert_json5(k, v)
    return conf


#: Lease and keep-alive of the embedded loopback mesh, as in deploy/*.json5: a hung peer is noticed in < 1 s.
LOOPBACK_LEASE_MS = 600
LOOPBACK_KEEP_ALIVE = 4


def loopback_args(listen_port: int, connect_ports: list[int], mode: str = "peer") -> list[str]:
    """Command-line flags for a peer on 127.0.0.1 (used by `vdse run` and the tests)."""
    out = ["--mode", mode, "--listen", f"tcp/127.0.0.1:{listen_port}", "--no-multicast-scouting",
           "--cfg", f"transport/link/tx/lease:{LOOPBACK_LEASE_MS}",
           "--cfg", f"transport/link/tx/keep_alive:{LOOPBACK_KEEP_ALIVE}"]
    for p in connect_ports:
        out += ["--connect", f"tcp/127.0.0.1:{p}"]
    return out


def loopback_config(listen_port: int | None, connect_ports: list[int], mode: str = "peer") -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(LOOPBACK_LEASE_MS))
    conf.insert_json5("transport/link/tx/keep_alive", str(LOOPBACK_KEEP_ALIVE))
    if listen_port is not None:
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen_port}"]))
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in connect_ports]))
    return conf


def free_ports(n: int) -> list[int]:
    """``n`` distinct free TCP ports on 127.0.0.1 (bound together, then released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()
