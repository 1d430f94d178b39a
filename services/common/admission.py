"""What a stage lets in, checked where a message arrives (Zenoh's callback thread, or the drain in poll mode),
so that bad input never waits in the inbox in front of the valid samples.

A payload longer than ``schema.MAX_PAYLOAD`` of its topic is rejected without being decoded; the rest gets
one C decode attempt (``schema.decode_valid``): what is certainly valid goes to the inbox, what is not to
a bounded queue of suspects (``SUSPECT_QUEUE``), checked with the full decoder by the main thread when the
inbox is empty (a valid one joins the inbox; the rest is rejected with its exact reason). When that queue
is full, its oldest payload is dropped unchecked (``rejected: {unchecked: n}``). A message of a new vehicle
while the process serves ``max_vehicles`` is refused before decoding (``refused_vehicles``).

Each rejection is counted by reason and reported (:meth:`Admission.report`): a log line and a msgpack map on
``vdse/<id>/diagnostics/<stage>``, at most once per ``REPORT_KEY_S`` per key and reason and ``REPORT_RATE``
times a second per process, the reports skipped counted in the next one.
"""
from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict, deque
from typing import Callable, Mapping

from services.common import schema
from .stagestats import StageStats, pack_stats

decode_valid = schema.decode_valid

REPORT_RATE = 10            # rejection / conflict reports (log line + diagnostics message) per second and process
REPORT_KEY_S = 1.0          # ... and at most one per key and reason this often
REPORT_KEYS = 1024          # keys whose last report time is remembered (oldest forgotten first)
SUSPECT_QUEUE = 4096        # payloads waiting for the full check (not certainly valid); oldest dropped when full


def describe(e: schema.SchemaError) -> str:
    """What a rejection says to whoever sent the message: ``missing field 'schema'``, ``out of range: ...``."""
    if e.reason == "missing_field" and e.field:
        return f"missing field '{e.field}'"
    return f"{e.reason.replace('_', ' ')}" + (f": {e.detail}" if e.detail else "")


def _too_large(topic: str, n: int) -> schema.SchemaError:
    return schema.SchemaError("too_large", f"payload of {n} bytes, at most {schema.max_payload(topic)} "
                              "accepted")


class Admission:
    """The checks of a stage's inputs, the suspects queue, and the rejection counts and reports.

    Parameters
    ----------
    stage, impl : str
        The stage's name and implementation (in the reports).
    vehicle_id : str
        The stage's vehicle id (``*``: a fleet stage); its own rejections are always counted per vehicle.
    max_vehicles : int
        Vehicles served at most; ``vehicle_idle_s`` is only named in the refusal's text.
    vehicle_idle_s : float
    vehicles : mapping
        The vehicles served now, by id (read only: membership and size).
    stats : StageStats
        Where ``rejected``, ``process`` and ``last_error`` are counted.
    put : callable
        ``put(key, payload)``: publish a diagnostics map (failures are ignored).
    log : callable
        ``log(text)``.
    """

    def __init__(self, stage: str, impl: str, vehicle_id: str, max_vehicles: int, vehicle_idle_s: float,
                 vehicles: Mapping, stats: StageStats, put: Callable[[str, bytes], None],
                 log: Callable[[str], None]):
        self.stage, self.impl, self.vehicle_id = stage, impl, vehicle_id
        self.max_vehicles, self.vehicle_idle_s = max_vehicles, vehicle_idle_s
        self.vehicles, self.stats, self.put, self.log = vehicles, stats, put, log
        self.lock = threading.Lock()                  # the counters below and in stats (callback threads)
        self._reported: OrderedDict = OrderedDict()   # (key, reason) -> (last report time, count since)
        self._report_times: deque = deque()           # times of the reports of the last second
        self._suspects: deque = deque()               # (topic, key, payload) not certainly valid: checked later

    @property
    def suspects(self) -> int:
        """Payloads waiting for the full check."""
        return len(self._suspects)

    def receive(self, topic: str, cap: int, sample):
        """One received sample (callback thread): too large -> rejected; certainly valid (one C decode) ->
        returned as an inbox item; anything else -> the bounded queue of suspects (None returned).

        Parameters
        ----------
        topic : str
        cap : int
            ``schema.MAX_PAYLOAD`` of the topic.
        sample
            Has ``key_expr`` and ``payload`` (``len``, ``to_bytes()``).

        Returns
        -------
        tuple or None
            ``(topic, key, payload, monotonic time, message)``.
        """
        payload = sample.payload
        ke = str(sample.key_expr)
        if len(payload) > cap:
            self.reject(topic, ke, _too_large(topic, len(payload)))
            return None
        data = payload.to_bytes()
        msg = decode_valid(topic, data)
        if msg is None:
            self._suspect(topic, ke, data)
            return None
        return (topic, ke, data, time.monotonic(), msg)

    def admit(self, topic: str, ke: str, payload: bytes):
        """The full check of one payload: the inbox item, or None when refused or rejected (counted, reported).

        Parameters
        ----------
        topic, ke : str
            Its topic and key.
        payload : bytes

        Returns
        -------
        tuple or None
            ``(topic, key, payload, monotonic time, message)``.
        """
        vid = schema.vehicle_of(ke)
        if not vid:
            return None
        if vid not in self.vehicles and len(self.vehicles) >= self.max_vehicles:
            self.refuse_vehicle(ke)
            return None
        try:
            schema.check_size(topic, payload)
            msg = schema.decode(topic, payload)
        except schema.SchemaError as e:
            self.reject(topic, ke, e)
            return None
        return (topic, ke, payload, time.monotonic(), msg)

    def _counter(self, vid: str) -> Counter | None:
        """The rejection counter of ``vid`` (made if the vehicle is known, the stage's own or there is room),
        or None: counted per process. Call with the lock held."""
        c = self.stats.rejected.get(vid)
        if c is None and (vid in self.vehicles or vid == self.vehicle_id
                          or len(self.stats.rejected) < self.max_vehicles):
            c = self.stats.rejected[vid] = Counter()
        return c

    def _suspect(self, topic: str, ke: str, payload: bytes) -> None:
        """Queue a payload that is not certainly valid for the full check (:meth:`check_suspects`); when the
        queue is full, drop its oldest unchecked (counted ``unchecked``)."""
        q = self._suspects
        if len(q) >= SUSPECT_QUEUE:
            try:
                _, oke, _ = q.popleft()
            except IndexError:
                pass
            else:
                vid = oke.split("/", 2)[1] if oke.startswith("vdse/") else ""
                with self.lock:
                    c = self._counter(vid)
                    if c is not None:
                        c["unchecked"] += 1
                    else:
                        self.stats.process["rejected_unknown"] += 1
        q.append((topic, ke, payload))

    def check_suspects(self, budget: float, accept: Callable[[tuple], None]) -> None:
        """The full check of queued suspects, for about ``budget`` s (main thread only): a valid one is passed
        to ``accept`` (the inbox), the others are rejected (counted by reason, reported).

        Parameters
        ----------
        budget : float
            Seconds.
        accept : callable
            ``accept(item)``.
        """
        q = self._suspects
        t0 = time.monotonic()
        while q and time.monotonic() - t0 < budget:
            try:
                topic, ke, payload = q.popleft()
            except IndexError:
                return
            item = self.admit(topic, ke, payload)
            if item is not None:
                with self.lock:
                    self.stats.process["suspects_valid"] += 1     # valid, but not what decode_valid takes
                accept(item)

    def refuse_vehicle(self, ke: str) -> None:
        """Count and report a message of a vehicle beyond ``max_vehicles``."""
        with self.lock:
            self.stats.process["refused_vehicles"] += 1
        self.report(ke, "vehicle_cap", f"{ke}: refused, this process serves {self.max_vehicles} vehicles "
                    f"at most (--max-vehicles; idle ones are evicted after {self.vehicle_idle_s:g} s)",
                    {"reason": "vehicle_cap"})

    def reject(self, topic: str, ke: str, e: schema.SchemaError) -> None:
        """Count a rejected message (per vehicle when the vehicle is known or the stage's own, else per
        process) and report it (rate-limited)."""
        vid = ke.split("/", 2)[1] if ke.startswith("vdse/") else ""
        reason = e.reason
        with self.lock:
            c = self._counter(vid)
            if c is not None:
                c[reason] += 1
            else:
                self.stats.process["rejected_unknown"] += 1
            r = self._reported.get((ke, reason))
            if r is not None and time.monotonic() - r[0] < REPORT_KEY_S:
                r[1] += 1           # the cheap path of a flood: counted, reported with the next report
                return
        self.stats.last_error = f"{topic}: {e}"   # (not under the stage's lock: a core step holds it)
        self.report(ke, reason, f"{ke}: {describe(e)} (see docs/pipeline.md)",
                    {"reason": reason, "field": e.field, "detail": e.detail})

    def report(self, ke: str, reason: str, text: str, fields: dict) -> None:
        """Log ``text`` and publish it on ``vdse/<id>/diagnostics/<stage>``: at most once per REPORT_KEY_S per
        (key, reason) and REPORT_RATE times a second per process; the reports skipped are counted in the
        next one (``count``).

        Parameters
        ----------
        ke, reason : str
            The key and reason the report is about (its rate limit).
        text : str
            The log line.
        fields : dict
            More fields of the diagnostics map (None values left out).
        """
        now = time.monotonic()
        with self.lock:
            k = (ke, reason)
            r = self._reported.get(k)
            if r is None:
                r = [-1e18, 0]
            r[1] += 1
            since = r[1]
            times = self._report_times
            while times and now - times[0] >= 1.0:
                times.popleft()
            due = not (now - r[0] < REPORT_KEY_S or len(times) >= REPORT_RATE)
            if due:
                times.append(now)
                r[0], r[1] = now, 0
            self._reported[k] = r
            self._reported.move_to_end(k)
            while len(self._reported) > REPORT_KEYS:
                self._reported.popitem(last=False)
            if not due:
                return
            self.stats.process["reports"] += 1
        self.log(text if since == 1 else f"{text} [{since} like it since the last report]")
        vid = schema.vehicle_of(ke) or "_"
        try:
            body = {"stage": self.stage, "impl": self.impl, "key": ke, "text": text, "count": since,
                    **{f: v for f, v in fields.items() if v is not None}}
            self.put(f"vdse/{vid}/diagnostics/{self.stage}", pack_stats(body))
        except Exception:  # noqa: BLE001 - a report must never fail the stage (no transport in unit tests)
            pass

    def forget(self, vid: str) -> None:
        """Drop the rejection counters of vehicle ``vid`` (evicted)."""
        with self.lock:
            self.stats.rejected.pop(vid, None)
