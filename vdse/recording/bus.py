"""Record what a running deployment publishes into an MCAP file (`vdse record`, `vdse run --mcap`).

Subscribes, on a session the caller opened, to ``vdse/<id>/<topic>`` for the chosen topics, to
``vdse/<id>/diagnostics`` (and below it) and to the liveliness tokens ``vdse/<id>/alive/*`` (with their
history: the stages alive when the recorder starts are recorded first). ``<id>`` may be ``*``.

Zenoh's callbacks only stamp the receive time and append to a queue (no decoding, no thread wake-up per
message); a writer thread drains the queue every ``drain_s``, checks each message against the wire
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
    """A diagnostics payload (msgpack, else JSON, else anything) as JSON bytes of an object."""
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
        The writer thread's period [s].
    metadata : dict, optional
        Written as the file's ``vdse`` metadata record.
    """

    def __init__(self, session, path: str | Path, vehicle_id: str = "*", kinds: Iterable[str] = RECORDABLE,
                 flush_s: float = 0.5, drain_s: float = 0.05, metadata: dict | None = None):
        import zenoh
        self.kinds = tuple(kinds)
        self.vehicle_id = vehicle_id
        self.drain_s = float(drain_s)
        self.log = McapLog(path, flush_s=flush_s, metadata=metadata)
        self.received: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self._q: deque = deque()
        self._stop = threading.Event()
        self._alive: dict[str, set] = {}
        self._subs = []
        q = self._q
        now = time.time_ns

        def data_cb(kind):
            def cb(sample):
                q.append((kind, str(sample.key_expr), sample.payload.to_bytes(), now()))
            return cb

        put = zenoh.SampleKind.PUT

        def alive_cb(sample):
            q.append(("alive", str(sample.key_expr), sample.kind == put, now()))

        for kind in self.kinds:
            if kind in wire.TOPICS:
                self._subs.append(session.declare_subscriber(wire.key(vehicle_id, kind), data_cb(kind)))
            elif kind == "diagnostics":
                for k in (f"vdse/{vehicle_id}/diagnostics", f"vdse/{vehicle_id}/diagnostics/**"):
                    self._subs.append(session.declare_subscriber(k, data_cb("diagnostics")))
        if "alive" in self.kinds:
            self._subs.append(session.liveliness().declare_subscriber(f"vdse/{vehicle_id}/alive/*", alive_cb,
                                                                      history=True))
        self._thread = threading.Thread(target=self._loop, name="vdse-record", daemon=True)
        self._thread.start()

    # -- writer thread ---------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.wait(self.drain_s):
            self._drain()
            self.log.maybe_flush()
        self._drain()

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
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - a closed session: nothing more will come anyway
                pass
        self._subs = []
        self._stop.set()
        self._thread.join()
        self.log.close()
        return self.counts()

