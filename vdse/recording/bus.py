"""Record what a running deployment publishes into an MCAP file (`vdse record`, `vdse run --mcap`).

Subscribes, on a session the caller opened, to ``vdse/<id>/<topic>`` for the chosen topics, to
``vdse/<id>/diagnostics`` (and below it) and to the liveliness tokens ``vdse/<id>/alive/*`` (with their
history: the stages alive when the recorder starts are recorded first). ``<id>`` may be ``*``.

The data subscriptions queue their samples inside Zenoh (no Python code per message in Zenoh's threads:
a Python callback per message cost ~4x the CPU, bench/record_cost.py); a writer thread takes them every
``drain_s`` (10 ms: the resolution of the receive times), checks each message against the wire
schema (:func:`services.common.schema.decode`; a message that does not fit is counted in ``rejected``
and not written, so every message of the file fits its channel's schema), writes it as JSON and
closes the chunk every ``flush_s``. Counters: ``received`` (by kind) = ``written`` + ``rejected`` +
``dropped`` once :meth:`BusRecorder.close` returns.
"""
from __future__ import annotations

import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Iterable

import msgspec

from services.common import schema as wire

from . import schemas
from .mcapfile import McapLog, ns

#: Kinds `vdse record --keys` accepts (default: all of them).
RECORDABLE = wire.TOPICS + ("diagnostics", "alive")

_ANY = msgspec.msgpack.Decoder()


def parse_keys(values: Iterable[str] | None) -> tuple[str, ...]:
    """``--keys`` values (repeatable and/or comma separated) as kinds; all of :data:`RECORDABLE` if none.

    Parameters
    ----------
    values : iterable of str or None

    Returns
    -------
    tuple of str

    Raises
    ------
    ValueError
        An unknown kind (the message lists the known ones).
    """
    out: list[str] = []
    for v in values or ():
        for k in str(v).split(","):
            k = k.strip()
            if not k:
                continue
            if k not in RECORDABLE:
                raise ValueError(f"unknown key {k!r}; expected some of {', '.join(RECORDABLE)}")
            if k not in out:
                out.append(k)
    return tuple(out) or RECORDABLE


def diagnostics_json(payload: bytes) -> bytes:
    """A diagnostics payload as the JSON of an object.

    Parameters
    ----------
    payload : bytes
        msgpack (the bus's encoding), else JSON, else anything.

    Returns
    -------
    bytes
        JSON of the map; another value as ``{"value": ...}``; undecodable bytes as ``{"raw_hex": ...}``.
    """
    try:
        obj = _ANY.decode(payload)
    except Exception:  # noqa: BLE001 - not msgpack: maybe JSON, else raw
        try:
            obj = msgspec.json.decode(payload)
        except Exception:  # noqa: BLE001
            obj = {"raw_hex": payload.hex()}
    if not isinstance(obj, dict):
        obj = {"value": obj}
    return schemas.encode_message(schemas.jsonable(obj))


class BusRecorder:
    """Record the vdse topics of ``vehicle_id`` from ``session`` into an MCAP file until :meth:`close`.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the caller owns it and closes it after :meth:`close`).
    path : str or Path
        The MCAP file to write.
    vehicle_id : str
        A vehicle id or ``*`` (every vehicle).
    kinds : iterable of str
        What to record, some of :data:`RECORDABLE`.
    flush_s : float
        Close the open chunk at least this often [s] (bounds what a killed recorder loses).
    drain_s : float
        The writer thread's period [s]: with ``mode="channel"`` also the resolution of the receive times.
    metadata : dict, optional
        Written as the file's ``vdse`` metadata record.
    mode : str
        ``"channel"`` (default): the data subscriptions queue in Zenoh (a ring of ``capacity`` samples per
        subscription) and the writer thread takes them every ``drain_s``; the receive time is when it takes
        them. ``"callback"``: Zenoh calls Python for each sample, which stamps the exact receive time;
        ~4x the CPU per message (bench/record_cost.py --mode callback).
    capacity : int
        ``mode="channel"``: samples each subscription holds; a writer stalled that long drops the oldest.
    """

    def __init__(self, session, path: str | Path, vehicle_id: str = "*", kinds: Iterable[str] = RECORDABLE,
                 flush_s: float = 0.5, drain_s: float = 0.01, metadata: dict | None = None,
                 mode: str = "channel", capacity: int = 200_000):
        import zenoh
        if mode not in ("channel", "callback"):
            raise ValueError(f"mode {mode!r}: expected 'channel' or 'callback'")
        self.kinds = tuple(kinds)
        self.vehicle_id = vehicle_id
        self.drain_s = float(drain_s)
        self.mode = mode
        self.log = McapLog(path, flush_s=flush_s, metadata=metadata)
        self.received: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self._q: deque = deque()
        self._stop = threading.Event()
        self._alive: dict[str, set] = {}
        self._subs = []
        self._polled: list[tuple[str, object]] = []      # (kind, subscriber with a channel)
        q = self._q
        now = time.time_ns

        def data_cb(kind):
            def cb(sample):
                q.append((kind, str(sample.key_expr), sample.payload.to_bytes(), now()))
            return cb

        put = zenoh.SampleKind.PUT

        def alive_cb(sample):
            q.append(("alive", str(sample.key_expr), sample.kind == put, now()))

        def subscribe(key: str, kind: str):
            if mode == "channel":
                sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
                self._polled.append((kind, sub))
            else:
                sub = session.declare_subscriber(key, data_cb(kind))
            self._subs.append(sub)

        try:
            for kind in self.kinds:
                if kind in wire.TOPICS:
                    subscribe(wire.key(vehicle_id, kind), kind)
                elif kind == "diagnostics":
                    for k in (f"vdse/{vehicle_id}/diagnostics", f"vdse/{vehicle_id}/diagnostics/**"):
                        subscribe(k, "diagnostics")
            if "alive" in self.kinds:           # rare: a callback, with its exact time
                self._subs.append(session.liveliness().declare_subscriber(f"vdse/{vehicle_id}/alive/*", alive_cb,
                                                                          history=True))
        except Exception:
            for sub in self._subs:
                sub.undeclare()
            self.log.close()                    # a complete (empty) file, not a truncated one
            raise
        self._thread = threading.Thread(target=self._loop, name="vdse-record", daemon=True)
        self._thread.start()

    # -- writer thread ---------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.wait(self.drain_s):
            self._take()
            self._drain()
            self.log.maybe_flush()
        self._take()
        self._drain()

    def _take(self) -> None:
        """Move what the channels hold into the queue, stamped with the time taken."""
        q = self._q
        for kind, sub in self._polled:
            recv = sub.try_recv
            t_ns = None
            while (sample := recv()) is not None:
                if t_ns is None:
                    t_ns = time.time_ns()
                q.append((kind, str(sample.key_expr), sample.payload.to_bytes(), t_ns))

    def _drain(self) -> None:
        q, log = self._q, self.log
        decode, encode = wire.decode, schemas.encode_message
        while q:
            kind, key, payload, t_ns = q.popleft()
            self.received[kind] += 1
            if kind == "alive":
                self._write_alive(key, payload, t_ns)
                continue
            if kind == "diagnostics":
                log.write(key, kind, diagnostics_json(payload), t_ns, t_ns)
                continue
            try:
                msg = decode(kind, payload)
            except wire.SchemaError as e:
                self.rejected[e.reason] += 1
                continue
            log.write(key, kind, encode(msg), t_ns, ns(msg["t"]), msg["seq"])

    def _write_alive(self, key: str, alive: bool, t_ns: int) -> None:
        parts = key.split("/")
        vid, stage = (parts[1], parts[3]) if len(parts) == 4 else (wire.vehicle_of(key), parts[-1])
        live = self._alive.setdefault(vid, set())
        (live.add if alive else live.discard)(stage)
        msg = {"key": key, "vehicle": vid, "stage": stage, "alive": bool(alive), "alive_count": len(live)}
        self.log.write(f"vdse/{vid}/alive", "alive", schemas.encode_message(msg), t_ns, t_ns)

    # -- control ---------------------------------------------------------------------------------
    def counts(self) -> dict:
        """Counters so far: ``received``, ``written``, ``rejected``, ``dropped`` (by kind or reason), ``queued``."""
        return {"received": dict(self.received), "written": dict(self.log.written),
                "rejected": dict(self.rejected), "dropped": dict(self.log.dropped), "queued": len(self._q)}

    def close(self) -> dict:
        """Stop the subscriptions, write what is queued, finish the file; returns :meth:`counts`."""
        self._stop.set()
        self._thread.join()             # its last round takes and writes what the channels held
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - a closed session: nothing more will come anyway
                pass
        self._subs = []
        self._polled = []
        self._drain()                   # what the liveliness callback added meanwhile
        self.log.close()
        return self.counts()
