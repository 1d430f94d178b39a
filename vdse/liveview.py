"""A live Foxglove WebSocket server fed from the bus (`vdse view`), with the foxglove-sdk package.

Channels (the MCAP files' layout, :mod:`vdse.recording`): ``/vdse/<id>/<topic>`` for sensors, truth,
tire_force, state and mu (JSON, schema ``vdse.<topic>`` from the wire schema), ``/vdse/<id>/alive``
(a stage's liveliness token appeared or went), ``/vdse/<id>/health`` (every ``health_s``: per stage
alive, processed, published, lost, late, rejected, from the liveliness tokens and the stats queryables
that `vdse status` reads) and the diagnostics keys. A channel is advertised when its first message
arrives. Each message is checked against the wire schema in the Zenoh callback (a message that does not
fit is counted and not forwarded), re-encoded as JSON and handed to the SDK, which sends it to the
subscribed clients; its log time is the receive time.

The layout file ``deploy/foxglove/vdse-layout.json`` (made by ``deploy/foxglove/make_layout.py``) shows
vehicle ``ego``: the states with truth, each wheel's mu with its interval when the messages carry
``mu_lo_*``/``mu_hi_*``, and stage health.
"""
from __future__ import annotations

import threading
import time
from collections import Counter

import msgspec

from services.common import schema as wire

from .recording import schemas
from .recording.bus import diagnostics_json

EXTRA = "pip install -e '.[view]'"
#: Counters of the stats replies shown on the health channel.
HEALTH_COUNTERS = ("processed", "published", "lost", "late")
_STATS = msgspec.msgpack.Decoder()


class ViewMissing(ImportError):
    """The optional foxglove-sdk package is not installed."""


def require_foxglove():
    """Import the `foxglove` package (foxglove-sdk).

    Returns
    -------
    module

    Raises
    ------
    ViewMissing
        It is not installed (the message names the extra).
    """
    try:
        import foxglove
        foxglove.start_server  # noqa: B018 - the WebSocket server is what we need
    except (ModuleNotFoundError, AttributeError) as e:
        raise ViewMissing(f"vdse view needs the foxglove-sdk package ({EXTRA}): {e}") from None
    return foxglove


def _counts(props: dict) -> dict:
    return {"type": "object", "properties": props, "additionalProperties": {"type": "number"}}


def health_schema() -> dict:
    """JSON schema of the ``/vdse/<id>/health`` channel.

    Returns
    -------
    dict
        Per stage (the four of the pipeline declared, others allowed): alive and the counters.
    """
    per_stage = {s: {"type": "number"} for s in wire.STAGES}
    props = {"t": {"type": "number", "unit": "s", "description": "wall-clock time of the poll [s]"},
             "vehicle": {"type": "string", "description": "vehicle id"},
             "stages_alive": {"type": "integer", "minimum": 0, "description": "stages whose token is up"},
             "alive": {**_counts(per_stage), "description": "1 when the stage's liveliness token is up, else 0"}}
    for c in HEALTH_COUNTERS + ("rejected",):
        props[c] = {**_counts(per_stage), "description": f"the stage's '{c}' counter (stats query)"}
    return {"$schema": schemas.DIALECT, "title": "vdse.health", "type": "object",
            "description": "stage health of one vehicle, polled from liveliness and the stats queryables",
            "properties": props, "required": ["t", "vehicle", "stages_alive", "alive"],
            "additionalProperties": True}


def set_nodelay(port: int) -> int:
    """Set TCP_NODELAY on this process's established TCP connections whose local port is ``port``.

    foxglove-sdk 0.30's WebSocket server leaves Nagle's algorithm on for its clients (strace: no
    TCP_NODELAY setsockopt), so a small frame waits for the client's delayed ACK: a 30-40 ms tail at 1 kHz
    (bench/view_latency.py). The server's sockets are found in /proc/net/tcp{,6} (local port, state
    ESTABLISHED) and /proc/self/fd; the option is set through a duplicate of the descriptor (options belong
    to the socket). Linux only; elsewhere, or on any error, nothing is changed.

    Parameters
    ----------
    port : int
        The server's port.

    Returns
    -------
    int
        The number of sockets changed.
    """
    import os
    import socket
    inodes = set()
    try:
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            try:
                lines = open(table).read().splitlines()[1:]
            except OSError:
                continue
            for line in lines:
                f = line.split()
                if len(f) > 9 and f[3] == "01" and int(f[1].rsplit(":", 1)[1], 16) == port:
                    inodes.add(f[9])
        n = 0
        for fd in os.listdir("/proc/self/fd"):
            try:
                link = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                continue
            if link.startswith("socket:[") and link[8:-1] in inodes:
                s = socket.socket(fileno=os.dup(int(fd)))
                try:
                    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    n += 1
                finally:
                    s.close()           # closes the duplicate only
        return n
    except Exception:  # noqa: BLE001 - an optimisation: never break the view for it
        return 0


class _Listener:
    """Server callbacks: a client that subscribes gets TCP_NODELAY (see :func:`set_nodelay`)."""

    def __init__(self, view: "LiveView"):
        self.view = view

    def on_subscribe(self, client, channel) -> None:
        set_nodelay(self.view.port)


class LiveView:
    """Serve vdse topics from ``session`` to Foxglove clients over WebSocket until :meth:`close`.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the caller owns it).
    vehicle_id : str
        A vehicle id or ``*``.
    host : str
        Address the WebSocket server binds to (default loopback only).
    port : int
        Its port (0: any free port; :attr:`port` tells which).
    health_s : float
        Period of the health poll [s] (0: no health channel).
    name : str
        Server name shown by Foxglove.
    """

    def __init__(self, session, vehicle_id: str = "*", host: str = "127.0.0.1", port: int = 8765,
                 health_s: float = 1.0, name: str = "vdse"):
        import zenoh
        fg = require_foxglove()
        self._fg = fg
        self.session = session
        self.vehicle_id = vehicle_id
        self.health_s = float(health_s)
        self.context = fg.Context()
        self.server = fg.start_server(name=name, host=host, port=port, context=self.context,
                                      server_listener=_Listener(self))
        self.port = self.server.port
        self.forwarded: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()
        self._alive: dict[str, set] = {}
        self._stop = threading.Event()
        self._subs = []
        for topic in wire.TOPICS:
            self._subs.append(session.declare_subscriber(wire.key(vehicle_id, topic), self._on_data(topic)))
        for k in (f"vdse/{vehicle_id}/diagnostics", f"vdse/{vehicle_id}/diagnostics/**"):
            self._subs.append(session.declare_subscriber(k, self._on_diagnostics))
        self._put = zenoh.SampleKind.PUT
        self._subs.append(session.liveliness().declare_subscriber(f"vdse/{vehicle_id}/alive/*", self._on_alive,
                                                                  history=True))
        self._thread = None
        if self.health_s > 0:
            self._thread = threading.Thread(target=self._health_loop, name="vdse-view-health", daemon=True)
            self._thread.start()

    # -- channels ----------------------------------------------------------------------------------
    def channel(self, key: str, kind: str):
        """The SDK channel of a Zenoh key, created (and so advertised) on first use.

        Parameters
        ----------
        key : str
            Zenoh key; the channel's topic is it with a leading slash.
        kind : str
            A vdse topic, ``alive``, ``diagnostics`` or ``health`` (chooses the schema).

        Returns
        -------
        foxglove.Channel
        """
        ch = self._channels.get(key)
        if ch is None:
            with self._lock:
                ch = self._channels.get(key)
                if ch is None:
                    if kind == "alive":
                        s = schemas.ALIVE_SCHEMA
                    elif kind == "diagnostics":
                        s = schemas.DIAGNOSTICS_SCHEMA
                    elif kind == "health":
                        s = health_schema()
                    else:
                        s = schemas.topic_schema(kind)
                    sch = self._fg.Schema(name=s["title"], encoding="jsonschema", data=schemas.schema_bytes(s))
                    ch = self._channels[key] = self._fg.Channel(
                        "/" + key, schema=sch, message_encoding="json", context=self.context,
                        metadata={"key": key, "kind": kind})
        return ch

    def _on_data(self, topic: str):
        decode, encode, now = wire.decode, schemas.encode_message, time.time_ns

        def cb(sample) -> None:
            t_ns = now()
            try:
                msg = decode(topic, sample.payload.to_bytes())
            except wire.SchemaError as e:
                self.rejected[e.reason] += 1
                return
            self.channel(str(sample.key_expr), topic).log(encode(msg), log_time=t_ns)
            self.forwarded[topic] += 1
        return cb

    def _on_diagnostics(self, sample) -> None:
        self.channel(str(sample.key_expr), "diagnostics").log(diagnostics_json(sample.payload.to_bytes()),
                                                              log_time=time.time_ns())
        self.forwarded["diagnostics"] += 1

    def _on_alive(self, sample) -> None:
        key = str(sample.key_expr)
        parts = key.split("/")
        if len(parts) != 4:
            return
        vid, stage = parts[1], parts[3]
        up = sample.kind == self._put
        with self._lock:
            live = self._alive.setdefault(vid, set())
            (live.add if up else live.discard)(stage)
            n = len(live)
        msg = {"key": key, "vehicle": vid, "stage": stage, "alive": up, "alive_count": n}
        self.channel(f"vdse/{vid}/alive", "alive").log(schemas.encode_message(msg), log_time=time.time_ns())
        self.forwarded["alive"] += 1

    # -- health ------------------------------------------------------------------------------------
    def health(self, timeout: float = 0.5) -> dict[str, dict]:
        """One poll of the stages' health.

        Parameters
        ----------
        timeout : float
            [s] to wait for the stats replies.

        Returns
        -------
        dict
            vehicle -> health message (see :func:`health_schema`), from the liveliness tokens seen and the
            stats replies.
        """
        stats: dict[str, dict] = {}
        try:
            for r in self.session.get(f"vdse/{self.vehicle_id}/stats/*", timeout=timeout):
                if r.ok is None:
                    continue
                parts = str(r.ok.key_expr).split("/")
                try:
                    d = _STATS.decode(r.ok.payload.to_bytes())
                except Exception:  # noqa: BLE001 - a stage that answers garbage is shown without counters
                    continue
                if isinstance(d, dict) and len(parts) == 4:
                    stats.setdefault(parts[1], {})[parts[3]] = d
        except Exception:  # noqa: BLE001 - a closed session at shutdown
            return {}
        with self._lock:
            alive = {v: set(s) for v, s in self._alive.items()}
        out = {}
        for vid in set(alive) | set(stats):
            if "*" in vid:
                continue
            st = stats.get(vid, {})
            names = sorted(set(alive.get(vid, ())) | set(st))
            msg = {"t": time.time(), "vehicle": vid, "stages_alive": len(alive.get(vid, ())),
                   "alive": {s: 1.0 if s in alive.get(vid, ()) else 0.0 for s in names}}
            for c in HEALTH_COUNTERS:
                msg[c] = {s: float(_counter(st[s], c)) for s in names if s in st}
            msg["rejected"] = {s: float(sum(v for v in (st[s].get("rejected") or {}).values()
                                            if isinstance(v, (int, float)))) for s in names if s in st}
            out[vid] = msg
        return out

    def _health_loop(self) -> None:
        while not self._stop.wait(self.health_s):
            for vid, msg in self.health().items():
                self.channel(f"vdse/{vid}/health", "health").log(schemas.encode_message(msg), log_time=time.time_ns())
                self.forwarded["health"] += 1

    # -- control -----------------------------------------------------------------------------------
    def counts(self) -> dict:
        """``forwarded`` (by kind), ``rejected`` (by reason), ``channels``."""
        return {"forwarded": dict(self.forwarded), "rejected": dict(self.rejected), "channels": len(self._channels)}

    def close(self) -> dict:
        """Stop the subscriptions, the health poll and the server; returns :meth:`counts`."""
        self._stop.set()
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs = []
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.server.stop()
        return self.counts()


def _counter(stats: dict, name: str) -> float:
    v = stats.get(name)
    if v is None:
        v = (stats.get("counters") or {}).get(name, 0)
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else 0
