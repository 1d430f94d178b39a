"""Resume after a crash: the last valid message of each topic a stage subscribes to and of its own output,
per vehicle (:class:`LastValueCache`, answering queries on ``vdse/<id>/<topic>``), and the fetch of the
newest ones on the bus when a stage starts (:func:`fetch_seeds`)."""
from __future__ import annotations

import threading
import time
from typing import Callable

from services.common import schema
from .transport import Request, Transport, intersects

SEED_TIMEOUT = 0.5      # start: wait this long per attempt for the latest outputs on the bus
SEED_ATTEMPTS = 2


class LastValueCache:
    """The latest payload of each (vehicle, topic), kept unless an older seq of the same run.

    Parameters
    ----------
    lock : threading.Lock
        Held by the caller of :meth:`remember` and :meth:`forget` (the stage's lock, which its core steps
        hold too); taken by the query handlers.
    log : callable
        ``log(text)``: a query that failed.
    """

    def __init__(self, lock: threading.Lock, log: Callable[[str], None]):
        self.lock = lock
        self.log = log
        self.latest: dict[tuple[str, str], tuple] = {}   # (vid, topic) -> (seq, payload, run)

    def remember(self, vid: str, topic: str, seq: int, run, payload: bytes) -> None:
        """Keep ``payload`` as the latest of (vid, topic) unless an older seq of the same run. Call with the
        lock held."""
        k = (vid, topic)
        old = self.latest.get(k)
        if old is None or seq >= old[0] or run != old[2]:
            self.latest[k] = (seq, payload, run)

    def forget(self, vid: str) -> None:
        """Drop what is kept for vehicle ``vid`` (evicted). Call with the lock held."""
        for t in [t for (v, t) in self.latest if v == vid]:
            del self.latest[(vid, t)]

    def handler(self, topic: str) -> Callable[[Request], None]:
        """The queryable's handler for ``vdse/<id>/<topic>``: one reply per vehicle the query's key matches.

        Parameters
        ----------
        topic : str

        Returns
        -------
        callable
            ``handler(request)``.
        """
        def handler(query: Request) -> None:
            try:
                with self.lock:
                    items = [(vid, v[1]) for (vid, t), v in self.latest.items() if t == topic]
                for vid, payload in items:
                    k = schema.key(vid, topic)
                    if intersects(query.key, k):
                        query.reply(k, payload)
            except Exception as e:  # noqa: BLE001
                self.log(f"latest-value query on {topic} failed: {e}")
        return handler


def fetch_seeds(transport: Transport, vehicle_id: str, output: str, impl: str, feedback: str | None,
                log: Callable[[str], None]) -> dict[str, dict[str, dict]]:
    """The newest message of the stage's own output (of the same ``impl``) and of its feedback topic on the
    bus, by vehicle: what a restarted stage resumes from.

    Parameters
    ----------
    transport : Transport
    vehicle_id : str
        The stage's vehicle id (``*``: every vehicle's).
    output, impl : str
        The stage's output topic and implementation (an output of another one, a swap, is ignored).
    feedback : str or None
        The stage's feedback topic.
    log : callable

    Returns
    -------
    dict
        vehicle id -> topic -> decoded message.
    """
    seeds: dict[str, dict[str, dict]] = {}
    wanted = [output] + ([feedback] if feedback else [])
    for attempt in range(SEED_ATTEMPTS):
        if attempt:
            time.sleep(0.25)    # the other sessions' queryables may not be routed to us yet
        got = 0
        for topic in wanted:
            try:
                replies = transport.get(schema.key(vehicle_id, topic), SEED_TIMEOUT)
            except Exception as e:  # noqa: BLE001
                log(f"cannot query the latest {topic}: {e}")
                continue
            for key, payload in replies:
                got += 1
                try:
                    msg = schema.decode(topic, payload)
                except schema.SchemaError:
                    continue
                if topic == output and msg.get("impl") != impl:
                    continue       # another implementation (a swap): start fresh
                vid = schema.vehicle_of(key)
                cur = seeds.setdefault(vid, {}).get(topic)
                if cur is None or msg["seq"] > cur["seq"]:
                    seeds[vid][topic] = msg
        if got:
            break
    for vid, d in seeds.items():
        log(f"resuming vehicle {vid} from the bus: " + ", ".join(f"{t} seq {m['seq']}" for t, m in d.items()))
    return seeds
