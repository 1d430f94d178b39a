"""Zenoh configuration from the command line, with the zenoh-python examples' flags.

``--mode``, ``--connect`` (``-e``), ``--listen`` (``-l``), ``--config`` (``-c``), plus ``--cfg KEY:JSON5``
(any config key, as the Rust examples) and ``--multicast-scouting`` (multicast scouting is OFF by default
here: the pipeline uses explicit endpoints; ``--no-multicast-scouting`` is accepted for compatibility).

Defaults that differ from Zenoh's (:func:`get_config_from_args`), for every process that takes these flags
(the stages, the simulator, the ``vdse`` commands, ``deploy/router.py``):

* **lease** ``transport/link/tx/lease`` = :data:`DEFAULT_LEASE_MS` (1 s) with ``keep_alive`` =
  :data:`DEFAULT_KEEP_ALIVE` (a keep-alive every 250 ms) instead of Zenoh's 10 s: a hung process is declared
  dead, and its liveliness tokens vanish, about 1 s after it stops, however it was started. A config file
  that sets a lease keeps its own; ``--cfg transport/link/tx/lease:MS`` overrides both.
* **blocking** ``transport/link/tx/queue/congestion_control/block/wait_before_close`` =
  :data:`DEFAULT_BLOCK_CLOSE_US` (1 s) instead of Zenoh's 5 s: a reliable, blocking publisher (the data
  publishers, ``runner.data_publisher``) whose queue to a hung peer is full blocks for at most that long,
  then Zenoh closes that link and the publisher goes on for the others (measured: a put blocked 5.0 s
  with Zenoh's default, 1.0 s with this one, whatever the lease). A config file's own value wins.
* **listen** on loopback only (``tcp/127.0.0.1:0``; a router ``tcp/127.0.0.1:7447``; a client listens on
  nothing, as in Zenoh) instead of Zenoh's every interface, unless ``--listen`` or the config file says
  where. A process that then listens beyond loopback without authenticating who connects
  (``transport/auth/usrpwd/dictionary_file``, or mutual TLS) prints a warning on stderr.
"""
from __future__ import annotations

import argparse
import json
import ipaddress
import os
import re
import socket
import sys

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


#: the lease [ms] and keep-alives per lease every process gets unless its config file or --cfg sets them
DEFAULT_LEASE_MS = 1000
DEFAULT_KEEP_ALIVE = 4
#: how long [us] a blocking put may wait on a full queue to one peer before Zenoh closes that link
DEFAULT_BLOCK_CLOSE_US = 1_000_000
_BLOCK_CLOSE = "transport/link/tx/queue/congestion_control/block/wait_before_close"
#: where a process listens unless --listen or its config file says (Zenoh's own default: every interface)
LOOPBACK_LISTEN = {"peer": ["tcp/127.0.0.1:0"], "router": ["tcp/127.0.0.1:7447"], "client": []}
_ZENOH_DEFAULT = zenoh.Config()


def _file_sets(path: str | None, conf: zenoh.Config, key: str) -> bool:
    """Whether the config file at ``path`` sets ``key`` (a/b/c): its value differs from Zenoh's default, or
    the last chunk appears as a key in the file's text outside comments (a file may set the default value)."""
    if not path:
        return False
    if conf.get_json(key) != _ZENOH_DEFAULT.get_json(key):
        return True
    try:
        text = open(path, encoding="utf-8").read()
    except OSError:
        return False
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    text = re.sub(r"(?m)^\s*//.*$|\s//.*$", "", text)
    last = re.escape(key.rsplit("/", 1)[-1])
    return re.search(rf"(^|[{{,\s])[\"']?{last}[\"']?\s*:", text, flags=re.M) is not None


def apply_defaults(conf: zenoh.Config, config_file: str | None = None, listen_given: bool = False) -> zenoh.Config:
    """The lease, the blocking bound and the loopback-only listen of this module's doc, where ``config_file`` (the file ``conf``
    was read from, if any) does not set them and ``--listen`` was not given. Call before ``--cfg`` is
    applied (so ``--cfg`` wins)."""
    if not _file_sets(config_file, conf, "transport/link/tx/lease"):
        conf.insert_json5("transport/link/tx/lease", str(DEFAULT_LEASE_MS))
    if not _file_sets(config_file, conf, "transport/link/tx/keep_alive"):
        conf.insert_json5("transport/link/tx/keep_alive", str(DEFAULT_KEEP_ALIVE))
    if not _file_sets(config_file, conf, _BLOCK_CLOSE):
        conf.insert_json5(_BLOCK_CLOSE, str(DEFAULT_BLOCK_CLOSE_US))
    if not listen_given and conf.get_json("listen/endpoints") == _ZENOH_DEFAULT.get_json("listen/endpoints"):
        mode = json.loads(conf.get_json("mode")) or "peer"
        conf.insert_json5("listen/endpoints", json.dumps(LOOPBACK_LISTEN.get(mode, [])))
    return conf


def _endpoint_host(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447#iface=lo`` -> ``127.0.0.1``; ``tcp/[::1]:0`` -> ``::1``; ``unixsock-stream/...`` -> ``""``."""
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unix") or not rest:
        return ""
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    if addr.startswith("["):
        return addr[1:addr.find("]")] if "]" in addr else addr[1:]
    return addr.rsplit(":", 1)[0]


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a listen endpoint can only be reached from this host (loopback address, localhost, a unix
    socket)."""
    host = _endpoint_host(endpoint)
    if host == "" and not endpoint.partition("/")[2]:
        return False
    if host == "" or host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False          # a host name: it may resolve to any interface


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The listen endpoints ``conf`` will use (Zenoh's mode-dependent default resolved)."""
    eps = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(eps, dict):
        mode = json.loads(conf.get_json("mode")) or "peer"
        eps = eps.get(mode, [])
    return list(eps or [])


def authenticates_incoming(conf: zenoh.Config) -> bool:
    """Whether a process with ``conf`` checks who connects to it: a user/password dictionary, or mutual TLS
    (with every listen endpoint a TLS/QUIC one)."""
    if json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")):
        return True
    mtls = json.loads(conf.get_json("transport/link/tls/enable_mtls"))
    eps = listen_endpoints(conf)
    return bool(mtls) and bool(eps) and all(e.startswith(("tls/", "quic/")) for e in eps)


def open_listeners(conf: zenoh.Config) -> list[str]:
    """The listen endpoints of ``conf`` that reach beyond loopback while nobody who connects is
    authenticated (empty: nothing to warn about)."""
    if authenticates_incoming(conf):
        return []
    return [e for e in listen_endpoints(conf) if not is_loopback_endpoint(e)]


def warn_if_open(conf: zenoh.Config, prog: str | None = None) -> list[str]:
    """Print a warning on stderr when ``conf`` listens beyond loopback without authentication; returns
    the endpoints it warned about."""
    eps = open_listeners(conf)
    if eps:
        if not prog:
            arg0 = os.path.abspath(sys.argv[0] or "vdse")
            prog = os.path.basename(os.path.dirname(arg0) if arg0.endswith("__main__.py") else arg0)
        print(f"{prog}: warning: listening on {', '.join(eps)} (beyond loopback) without authentication: "
              "anyone who can reach this address can read and publish on the bus; use the configs of "
              "deploy/secure (deploy/README.md) or listen on tcp/127.0.0.1", file=sys.stderr, flush=True)
    return eps


def get_config_from_args(args: argparse.Namespace, prog: str | None = None) -> zenoh.Config:
    """The Zenoh config of the flags, with this module's defaults (1 s lease, loopback-only listen); warns
    (stderr) when the result listens beyond loopback without authentication."""
    path = getattr(args, "config", None)
    conf = zenoh.Config.from_file(path) if path else zenoh.Config()
    if getattr(args, "mode", None):
        conf.insert_json5("mode", json.dumps(args.mode))
    if getattr(args, "connect", None):
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if getattr(args, "listen", None):
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    ms = getattr(args, "multicast_scouting", None)
    if ms is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(ms)))
    elif not path:
        conf.insert_json5("scouting/multicast/enabled", "false")
    apply_defaults(conf, path, listen_given=bool(getattr(args, "listen", None)))
    for kv in getattr(args, "cfg", None) or []:
        if ":" not in kv:
            raise SystemExit(f"--cfg {kv!r}: expected KEY:VALUE")
        k, v = kv.split(":", 1)
        conf.insert_json5(k, v)
    warn_if_open(conf, prog)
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
