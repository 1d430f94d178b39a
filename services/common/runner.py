"""The generic stage runner: owns the Zenoh session, feeds a pure core through :mod:`.sequencer`.

One process may serve many vehicles: the subscriptions use ``vdse/<vehicle-id>/<topic>`` where the id may
be ``*``; each vehicle found in a key gets its own core state (:class:`VehicleSequencer`), its own
publisher, liveliness token ``vdse/<id>/alive/<stage>`` and counters. The counters are served by a
queryable on ``vdse/<id>/stats/<stage>`` (msgpack map) for `vdse status`.

Resume after a crash: every stage keeps the last valid message of each topic it subscribes to and of its
own output (a last-value cache per vehicle) and answers queries on those data keys
(``vdse/<id>/<topic>``) with it. At start, a stage queries its own output key (and state_ckf its
feedback ``mu``); the newest reply produced by the same ``impl`` seeds its core
(``initial_state(from_outputs=...)``, see :mod:`.sequencer`). A restarted stage so continues from the
latest estimates on the bus instead of from zero; a different implementation (a swap) starts fresh.

Real time: an input that waited in the inbox longer than ``BEHIND_S`` is counted ``behind`` and logged;
one that waited longer than ``SKIP_S`` is only buffered, not stepped, and the next fresh input steps the
newest complete sample (the skipped ones are counted ``lost``). Shedding costs a decode, not a core step,
so latency stays bounded (2 s: long enough that a loaded machine's hiccup loses nothing, short enough that
a stage that cannot keep up does not work through minutes of stale inputs).

Zenoh callbacks append the payload to an inbox; the first callback thread that finds no other one at work
decodes, steps and publishes the inbox in arrival order, for at most ``CALLBACK_BUDGET_S``; over budget,
the rest and the inputs of the next ``INLINE_OFF_S`` go to the main thread (:meth:`StageRunner._pump`).
So a core never runs concurrently with itself, no thread is woken per message at a normal load, and no
callback is kept from its subscriber for long.
Before any input is processed, one core is stepped on a synthetic sample (:meth:`StageRunner._warm_up`).

Bad input never waits in the inbox in front of the valid samples. In the callback (or, in poll mode, at
the drain) a payload longer than ``schema.MAX_PAYLOAD`` of its topic is rejected without being decoded;
the rest gets one C decode attempt (``schema.decode_valid``): what is certainly valid goes to the inbox,
what is not goes to a separate bounded queue (``SUSPECT_QUEUE`` payloads), which the main thread checks
with the full decoder when the inbox is empty (a valid message, e.g. one with extra fields, then joins
the inbox; the rest is rejected with its exact reason). When that queue is full under a flood, its oldest
payload is dropped unchecked and counted ``rejected: {unchecked: n}``. Each rejection is counted (``rejected``
by reason), and reported at most once a second per key and ``REPORT_RATE`` times a second per process:
a log line ``vdse/<id>/<topic>: missing field 'schema' (see docs/pipeline.md)`` and a msgpack map on
``vdse/<id>/diagnostics/<stage>`` (``stage``, ``key``, ``reason``, ``field``, ``text``, ``count`` since the
last report, ``total``). The sequencer's conflicts (two sources, two copies of a stage, a resync) are
reported the same way.

Bounded state: at most ``max_vehicles`` vehicles per process (``--max-vehicles``; a fixed vehicle id is
one); a vehicle with no input for ``vehicle_idle_s`` (``--vehicle-idle-s``) is evicted (its core, buffers,
last-value cache, token and publisher); while the process is full, messages of a new vehicle id are
refused before decoding (counted ``refused_vehicles``). The stats queryable answers ``?summary`` with one
map per process, ``?from=A;to=B`` with the vehicles whose ids are in [A, B] and ``?offset=N;limit=M``
with a page of vehicles (sorted ids): `vdse status` uses them when there are many vehicles.
SIGINT/SIGTERM stop the loop; everything is undeclared and the session closed (``with zenoh.open``)
before returning.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Callable

import msgpack
import zenoh

from services.common import cliargs, schema
from .sequencer import VehicleSequencer

decode_valid = schema.decode_valid

BEHIND_S = 0.2          # real time: an input that waited longer than this is counted "behind"
SKIP_S = 2.0            # real time: an input that waited longer than this is shed (buffered, not stepped)
SEED_TIMEOUT = 0.5      # start: wait this long per attempt for the latest outputs on the bus
SEED_ATTEMPTS = 2
CALLBACK_BUDGET_S = 0.005   # a callback thread processes the inbox this long at most, then hands it over
INLINE_OFF_S = 1.0          # ... and for this long after, every input goes to the main thread
POLL_CAPACITY = 200_000     # poll mode: samples each subscriber's channel holds (~10 s of a 200-vehicle fleet)
POLL_FLUSH = 64             # poll mode: the outputs of a burst are put together, at most this many at a time
MAX_VEHICLES = 1000         # fleet mode: vehicles per stage process (--max-vehicles)
VEHICLE_IDLE_S = 60.0       # fleet mode: a vehicle without input this long is evicted (--vehicle-idle-s)
REPORT_RATE = 10            # rejection / conflict reports (log line + diagnostics message) per second and process
REPORT_KEY_S = 1.0          # ... and at most one per key and reason this often
REPORT_KEYS = 1024          # keys whose last report time is remembered (oldest forgotten first)
SWITCH_INTERVAL_S = float(os.environ.get("VDSE_SWITCH_INTERVAL_S", "0.001"))   # GIL switch interval (Python: 5 ms)
FLEET_TOKENS = 100          # fleet mode: per-vehicle liveliness tokens for this many vehicles at most (the
                            # wildcard token vdse/*/alive/<stage> answers for all: 10,000 tokens choke a link)
SUSPECT_QUEUE = 4096        # payloads waiting for the full check (not certainly valid); oldest dropped when full
SUSPECT_BUDGET_S = 0.005    # the main thread checks suspects this long at a time, then looks at the inbox again
SUSPECT_SHARE = 0.25        # ... and spends at most this share of the time on them (the valid samples come first)


@dataclass
class StageSpec:
    name: str                                   # stage name (liveliness / stats key)
    impl: str                                   # implementation, e.g. "mu_sp:ss"
    primaries: tuple[str, ...]                  # topics joined by seq
    output: str                                 # published topic
    make_core: Callable[[str], Any]             # vehicle id -> core (initial_state / step)
    feedback: str | None = None                 # latest-value input (state_ckf: mu)
    feedback_fields: tuple[str, ...] | None = None  # fields of the feedback given to the core
    extra: dict = field(default_factory=dict)   # shown in stats


def install_stop_handlers(stop: threading.Event) -> None:
    def handler(signum, frame):
        stop.set()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handler)


def data_publisher(session: zenoh.Session, key_expr: str):
    """A publisher for lockstep-safe data: msgpack encoding, reliable, blocking on congestion."""
    return session.declare_publisher(key_expr, encoding=zenoh.Encoding(schema.ENCODING),
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


class StageRunner:
    def __init__(self, spec: StageSpec, vehicle_id: str = "ego", realtime: bool = False,
                 log: Callable[[str], None] | None = None, poll_s: float = 0.0,
                 max_vehicles: int | None = None, vehicle_idle_s: float | None = None):
        if not (poll_s >= 0.0 and poll_s <= 1.0):
            raise ValueError(f"poll period {poll_s!r} s: expected 0 (callbacks) to 1 s")
        max_vehicles = MAX_VEHICLES if max_vehicles is None else max_vehicles
        if max_vehicles < 1:
            raise ValueError(f"max_vehicles {max_vehicles!r}: expected >= 1")
        self.max_vehicles = 1 if "*" not in vehicle_id else int(max_vehicles)
        self.vehicle_idle_s = float(VEHICLE_IDLE_S if vehicle_idle_s is None else vehicle_idle_s)
        self.src = schema.new_src()              # envelope "src" of outputs
        self.process: Counter[str] = Counter()   # per process: refused_vehicles, evicted, rejected_unknown
        self._active: dict[str, float] = {}      # vid -> monotonic time of its last valid input
        self._rej_lock = threading.Lock()        # the rejection counters and reports (callback threads)
        self._reported: OrderedDict = OrderedDict()   # (key, reason) -> (last report time, count since)
        self._report_times: deque = deque()      # times of the reports of the last second
        self._suspects: deque = deque()          # (topic, key, payload) not certainly valid: checked later
        self.spec = spec
        self.poll_s = float(poll_s)
        self.vehicle_id = vehicle_id
        self.realtime = realtime
        self.vehicles: dict[str, VehicleSequencer] = {}
        self.rejected: dict[str, Counter] = {}
        self.published: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.last_error = ""
        self.started = time.time()
        self.log = log or (lambda s: print(f"[{spec.name}] {s}", file=sys.stderr, flush=True))
        self._lock = threading.Lock()
        self.latest: dict[tuple[str, str], tuple] = {}   # (vid, topic) -> (seq, payload, run)
        self.seeds: dict[str, dict[str, dict]] = {}                  # vid -> topic -> message
        self._behind_logged = 0.0
        self._inbox: deque = deque()
        self._work = threading.Lock()
        self._ready = False
        self._session = None
        self._pubs: dict[str, Any] = {}
        self._tokens: dict[str, Any] = {}
        self._wake = threading.Event()   # set by a callback that hands the rest of the inbox to the main thread
        self._inline_off_until = 0.0     # monotonic time until which callbacks do not process (see _pump)
        # outputs queued to be put together (_flush): always in poll mode, during a backlog with callbacks;
        # None: put at once
        self._outbox: list | None = [] if poll_s else None

    # -- stats -------------------------------------------------------------------------------------
    def stats(self, vid: str) -> dict:
        with self._lock:
            seqr = self.vehicles.get(vid)
            d = {"vehicle": vid, "stage": self.spec.name, "impl": self.spec.impl, "pid": os.getpid(),
                 "mode": "realtime" if self.realtime else "lockstep", "uptime": time.time() - self.started,
                 "received": dict(seqr.received) if seqr else {},
                 "processed": seqr.counters.get("processed", 0) if seqr else 0,
                 "published": self.published.get(vid, 0),
                 "rejected": dict(self.rejected.get(vid, {})),
                 "counters": dict(seqr.counters) if seqr else {},
                 "errors": self.errors.get(vid, 0),
                 "last_error": self.last_error}
            if seqr:
                d.update(seqr.pending())
                d["resumed_from"] = dict(seqr.resumed_from)
            d["process"] = self._process_stats()
        return d

    def _process_stats(self) -> dict:
        return {"vehicles": len(self.vehicles), "max_vehicles": self.max_vehicles, "src": self.src,
                **dict(self.process)}

    def summary(self) -> dict:
        """One map for the whole process (``?summary``): its vehicles (sorted ids) and summed counters."""
        with self._lock:
            ids = sorted(self.vehicles) or ([self.vehicle_id] if "*" not in self.vehicle_id else [])
            counters: Counter = Counter()
            rejected: Counter = Counter()
            for seqr in self.vehicles.values():
                counters.update(seqr.counters)
            for c in self.rejected.values():
                rejected.update(c)
            return {"stage": self.spec.name, "impl": self.spec.impl, "pid": os.getpid(),
                    "mode": "realtime" if self.realtime else "lockstep", "uptime": time.time() - self.started,
                    "ids": ids, "published": sum(self.published.values()), "counters": dict(counters),
                    "rejected": dict(rejected), "errors": sum(self.errors.values()),
                    "process": self._process_stats()}

    # -- last-value cache (resume after a restart) -------------------------------------------------
    def _remember(self, vid: str, topic: str, seq: int, run, payload: bytes) -> None:
        """Keep ``payload`` as the latest of (vid, topic) unless an older seq of the same run. Call with
        ``self._lock`` held."""
        old = self.latest.get((vid, topic))
        if old is None or seq >= old[0] or run != old[2]:
            self.latest[(vid, topic)] = (seq, payload, run)

    def _on_latest_query(self, topic: str):
        def handler(query: zenoh.Query) -> None:
            try:
                ke = zenoh.KeyExpr(str(query.key_expr))
                with self._lock:
                    items = [(vid, v[1]) for (vid, t), v in self.latest.items() if t == topic]
                for vid, payload in items:
                    k = schema.key(vid, topic)
                    if ke.intersects(zenoh.KeyExpr(k)):
                        query.reply(k, payload, encoding=zenoh.Encoding(schema.ENCODING))
            except Exception as e:  # noqa: BLE001
                self.log(f"latest-value query on {topic} failed: {e}")
        return handler

    def _fetch_seeds(self, session: zenoh.Session) -> None:
        """The newest message of the own output (same impl) and of the feedback topic on the bus."""
        wanted = [self.spec.output] + ([self.spec.feedback] if self.spec.feedback else [])
        for attempt in range(SEED_ATTEMPTS):
            if attempt:
                time.sleep(0.25)    # the other sessions' queryables may not be routed to us yet
            got = 0
            for topic in wanted:
                try:
                    replies = list(session.get(schema.key(self.vehicle_id, topic), timeout=SEED_TIMEOUT))
                except Exception as e:  # noqa: BLE001
                    self.log(f"cannot query the latest {topic}: {e}")
                    continue
                for r in replies:
                    if r.ok is None:
                        continue
                    got += 1
                    try:
                        msg = schema.decode(topic, r.ok.payload.to_bytes())
                    except schema.SchemaError:
                        continue
                    if topic == self.spec.output and msg.get("impl") != self.spec.impl:
                        continue       # another implementation (a swap): start fresh
                    vid = schema.vehicle_of(str(r.ok.key_expr))
                    cur = self.seeds.setdefault(vid, {}).get(topic)
                    if cur is None or msg["seq"] > cur["seq"]:
                        self.seeds[vid][topic] = msg
            if got:
                break
        for vid, d in self.seeds.items():
            self.log(f"resuming vehicle {vid} from the bus: " + ", ".join(
                f"{t} seq {m['seq']}" for t, m in d.items()))

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            params = query.parameters
            enc = zenoh.Encoding(schema.ENCODING)
            if params.get("summary") is not None:
                query.reply(schema.stats_key(self.vehicle_id, self.spec.name), pack_stats(self.summary()),
                            encoding=enc)
                return
            ke = zenoh.KeyExpr(str(query.key_expr))
            with self._lock:
                vids = sorted(self.vehicles) or ([self.vehicle_id] if "*" not in self.vehicle_id else [])
            if "*" not in str(ke):
                vids = [v for v in vids if schema.stats_key(v, self.spec.name) == str(ke)]
            lo, hi = params.get("from"), params.get("to")
            if lo is not None or hi is not None:
                vids = [v for v in vids if (lo is None or v >= lo) and (hi is None or v <= hi)]
            offset, limit = params.get("offset"), params.get("limit")
            if offset is not None or limit is not None:
                o = max(0, int(offset or 0))
                vids = vids[o:o + max(0, int(limit))] if limit is not None else vids[o:]
            for vid in vids:
                k = schema.stats_key(vid, self.spec.name)
                if ke.intersects(zenoh.KeyExpr(k)):
                    query.reply(k, pack_stats(self.stats(vid)), encoding=enc)
        except Exception as e:  # noqa: BLE001 - a stats query must never kill the stage
            self.log(f"stats query failed: {e}")

    # -- main loop ---------------------------------------------------------------------------------
    def run(self, conf: zenoh.Config, stop: threading.Event | None = None) -> int:
        stop = stop or threading.Event()
        spec = self.spec
        topics = list(spec.primaries) + ([spec.feedback] if spec.feedback else [])
        inbox = self._inbox

        def make_cb(topic):
            cap = schema.MAX_PAYLOAD.get(topic, 8192)

            def cb(sample: zenoh.Sample):
                # reject here, before queuing: garbage never waits in the inbox in front of valid samples
                self._receive(topic, cap, sample, inbox)
                self._pump(CALLBACK_BUDGET_S)
            return cb

        # a callback waiting for the GIL while the main thread checks suspects (a flood) waits up to the switch
        # interval: 1 ms instead of Python's 5 ms keeps that wait small against the 20 ms round trip
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        with zenoh.open(conf) as session:
            self._session = session
            if self.poll_s:
                # real time: a ring that drops its oldest when full (they would be shed anyway, and the
                # sequencer counts them lost); lockstep: a FIFO that blocks Zenoh when full (back-pressure)
                channel = zenoh.handlers.RingChannel if self.realtime else zenoh.handlers.FifoChannel
                subs = [session.declare_subscriber(schema.key(self.vehicle_id, t), channel(POLL_CAPACITY))
                        for t in topics]
            else:
                subs = [session.declare_subscriber(schema.key(self.vehicle_id, t), make_cb(t)) for t in topics]
            qbl = session.declare_queryable(schema.stats_key(self.vehicle_id, spec.name), self._on_query)
            self._fetch_seeds(session)      # before our own last-value queryables and token exist
            # a wildcard stage is alive for every vehicle (token vdse/*/alive/<stage>) and also declares
            # vdse/<id>/alive/<stage> for each of the first FLEET_TOKENS vehicles it has seen
            self._tokens[self.vehicle_id] = session.liveliness().declare_token(
                schema.alive_key(self.vehicle_id, spec.name))
            self.log(f"{spec.impl} serving vdse/{self.vehicle_id}/{{{','.join(topics)}}} -> {spec.output} "
                     f"({'realtime' if self.realtime else 'lockstep'}"
                     f"{f', polled every {self.poll_s * 1e3:g} ms' if self.poll_s else ''})")
            lvq = [session.declare_queryable(schema.key(self.vehicle_id, t), self._on_latest_query(t))
                   for t in dict.fromkeys(topics + [spec.output])]
            self._warm_up()
            self._ready = True              # inputs that arrived during the start are processed from now on
            try:
                if self.poll_s:
                    self._poll_loop(stop, list(zip(topics, subs)))
                next_evict = time.monotonic() + 1.0
                suspects_due = 0.0
                while not stop.is_set():
                    wait = 0.1
                    if self._suspects:
                        wait = min(wait, max(0.0, suspects_due - time.monotonic()))
                    if self._wake.wait(wait):    # a callback handed the rest of the inbox over
                        self._wake.clear()
                    self._pump(None)             # (and a safety net every 0.1 s)
                    if self._suspects and time.monotonic() >= suspects_due:
                        t0 = time.monotonic()
                        self._check_suspects(SUSPECT_BUDGET_S)
                        suspects_due = t0 + (time.monotonic() - t0) / SUSPECT_SHARE
                        self._pump(None)
                    if time.monotonic() >= next_evict:
                        self._evict_idle(time.monotonic())
                        next_evict = time.monotonic() + 1.0
            finally:
                self._ready = False
                for obj in subs:
                    try:
                        obj.undeclare()
                    except Exception:  # noqa: BLE001
                        pass
                got = self._work.acquire(timeout=5.0)      # let a callback that is processing finish
                try:
                    for obj in list(self._tokens.values()) + [qbl] + lvq + list(self._pubs.values()):
                        try:
                            obj.undeclare()
                        except Exception:  # noqa: BLE001
                            pass
                finally:
                    if got:
                        self._work.release()
        self.log("stopped")
        return 0

    def _poll_loop(self, stop: threading.Event, subs) -> None:
        """Poll mode (``poll_s`` > 0): every ``poll_s`` the main thread drains each subscriber's FIFO and
        processes what came, in one burst. No Python code runs per message in Zenoh's threads and the
        outputs leave in bursts that Zenoh batches, which cuts the CPU per message by a quarter to a third
        (bench/message_floor.py --poll-ms) at the price of up to ``poll_s`` of latency per stage. The age
        of an input (``BEHIND_S``/``SKIP_S``) counts from the drain, not from its arrival."""
        inbox = self._inbox
        due = time.monotonic()
        next_evict = due + 1.0
        while True:
            due += self.poll_s
            if stop.wait(max(0.0, due - time.monotonic())):
                return
            due = max(due, time.monotonic() - self.poll_s)     # a burst longer than the period: no catch-up
            for topic, sub in subs:
                cap = schema.MAX_PAYLOAD.get(topic, 8192)
                while (sample := sub.try_recv()) is not None:
                    self._receive(topic, cap, sample, inbox)
            self._pump(None)
            if self._suspects:       # at most SUSPECT_SHARE of the period
                self._check_suspects(min(SUSPECT_BUDGET_S, self.poll_s * SUSPECT_SHARE))
                self._pump(None)
            self._flush()
            if time.monotonic() >= next_evict:
                self._evict_idle(time.monotonic())
                next_evict = time.monotonic() + 1.0

    def _flush(self) -> None:
        """Put the outputs that :meth:`_publish` queued (poll mode: a burst; callback mode: a backlog, see
        :meth:`_pump`), back to back, in order. Puts spread over a burst each find Zenoh's transmit queue
        empty and leave one by one (one write, and one wake-up of every receiver, per message); put together
        they share batches: ~10x less CPU per put and ~5x less per receipt (bench/put_batching.py)."""
        box = self._outbox
        if not box:
            return
        self._outbox = []       # (callback mode sets it back to None after its backlog)
        n = Counter()
        for vid, pub, data in box:
            try:
                pub.put(data)
                n[vid] += 1
            except Exception as e:  # noqa: BLE001 - a failed put is counted, the stage keeps running
                self._error(vid, f"cannot put output: {type(e).__name__}: {e}")
        with self._lock:
            for vid, k in n.items():
                self.published[vid] += k

    def _pump(self, budget: float | None) -> None:
        """Process the inbox, in the callback thread that calls this when no other thread is at work.

        zenoh-python runs each subscriber's callback in its own Python thread. A callback appends its
        sample to the inbox and calls this. If no other thread is processing, it processes the inbox (in
        arrival order) itself, for at most ``budget`` seconds; once over budget, what is left and all inputs
        of the next ``INLINE_OFF_S`` go to the stage's main thread (woken by an event), and the callbacks only
        append. If another thread is processing, it returns at once and that thread takes the sample too.

        So a core never runs concurrently with itself; at a normal load no thread is woken per message
        (handing every sample to one thread cost ~0.05 ms of CPU per message and ~0.1 ms of latency per
        hop: bench/README.md); and no callback thread is kept long from its subscriber: a stalled callback
        stalls Zenoh behind it, and beyond a few hundred ms samples are lost (bench/callback_stall.py).
        ``budget=None`` (the main thread) drains all. Checking the inbox again after releasing the lock
        closes the race with a sample appended just before."""
        inbox = self._inbox
        if budget is not None and time.monotonic() < self._inline_off_until:
            self._wake.set()                # the stage is slow just now: the main thread does the work
            return
        while self._ready and inbox and self._work.acquire(blocking=False):
            over = False
            # a backlog (callback mode): its outputs are put together at its end, as in poll mode (_flush)
            backlog = self._outbox is None and len(inbox) > 1
            if backlog:
                self._outbox = []
            try:
                t0 = time.monotonic()
                while inbox and self._ready:
                    self._process(*inbox.popleft())
                    if budget is not None and time.monotonic() - t0 > budget:
                        over = True
                        break
            except Exception as e:  # noqa: BLE001 - never raise into Zenoh; the stage keeps running
                with self._lock:
                    self.last_error = f"runner error: {type(e).__name__}: {e}"
                self.log(self.last_error)
            finally:
                if backlog:
                    self._flush()
                    self._outbox = None
                self._work.release()
            if over:
                # over budget (a long backlog, or one slow step): the rest, and every input for the next
                # INLINE_OFF_S, goes to the main thread; the callbacks only append, so Zenoh's channels are
                # emptied at once and a backlog builds up in the inbox, where its age is seen.
                self._inline_off_until = time.monotonic() + INLINE_OFF_S
                self._wake.set()
                return

    def _warm_up(self) -> None:
        """Build one core and step it once on a synthetic sample before any input is processed: the JIT
        backends load their compiled kernels on the first call (~0.5-1 s), which must not happen in a
        callback thread (see :meth:`_pump`). The result is discarded; a core that rejects the synthetic
        sample is fine (its kernels are loaded by then, or it has none)."""
        t0 = time.monotonic()
        try:
            core = self.spec.make_core(self.vehicle_id)
            core.step(core.initial_state(), schema.synthetic_inputs(self.spec.primaries, self.spec.feedback_fields))
        except Exception as e:  # noqa: BLE001
            self.log(f"warm-up step: {type(e).__name__}: {e} (ignored)")
        dt = time.monotonic() - t0
        if dt > 0.2:
            self.log(f"warm-up took {dt:.1f} s")

    # -- admission: size, vehicle cap, schema (callback thread, before queuing) ---------------------------
    def _admit(self, topic: str, ke: str, payload: bytes):
        """Decode and check one payload where it arrives; the inbox item, or None when rejected (counted,
        reported)."""
        vid = schema.vehicle_of(ke)
        if not vid:
            return None
        if vid not in self.vehicles and len(self.vehicles) >= self.max_vehicles:
            self._refuse_vehicle(topic, ke)
            return None
        try:
            schema.check_size(topic, payload)
            msg = schema.decode(topic, payload)
        except schema.SchemaError as e:
            self._reject(topic, ke, e)
            return None
        return (topic, ke, payload, time.monotonic(), msg)

    def _suspect(self, topic: str, ke: str, payload: bytes) -> None:
        """Queue a payload that is not certainly valid for the full check (:meth:`_check_suspects`); when
        the queue is full, drop its oldest unchecked (counted ``unchecked``)."""
        q = self._suspects
        if len(q) >= SUSPECT_QUEUE:
            try:
                _, oke, _ = q.popleft()
            except IndexError:
                pass
            else:
                vid = oke.split("/", 2)[1] if oke.startswith("vdse/") else ""
                with self._rej_lock:
                    c = self.rejected.get(vid)
                    if c is None and (vid in self.vehicles or vid == self.vehicle_id
                                      or len(self.rejected) < self.max_vehicles):
                        c = self.rejected[vid] = Counter()
                    if c is not None:
                        c["unchecked"] += 1
                    else:
                        self.process["rejected_unknown"] += 1
        q.append((topic, ke, payload))

    def _receive(self, topic: str, cap: int, sample, inbox) -> None:
        """One received sample: too large -> rejected; certainly valid (one C decode) -> the inbox;
        anything else -> the bounded queue of suspects, checked by the main thread."""
        payload = sample.payload
        ke = str(sample.key_expr)
        if len(payload) > cap:
            self._reject(topic, ke, _too_large(topic, len(payload)))
            return
        data = payload.to_bytes()
        msg = decode_valid(topic, data)
        if msg is None:
            self._suspect(topic, ke, data)
        else:
            inbox.append((topic, ke, data, time.monotonic(), msg))

    def _check_suspects(self, budget: float) -> None:
        """The full check of queued suspects, for about ``budget`` s (main thread only): a valid one joins the
        inbox, the others are rejected (counted by reason, reported)."""
        q = self._suspects
        t0 = time.monotonic()
        while q and time.monotonic() - t0 < budget:
            try:
                topic, ke, payload = q.popleft()
            except IndexError:
                return
            item = self._admit(topic, ke, payload)
            if item is not None:
                with self._rej_lock:
                    self.process["suspects_valid"] += 1     # valid, but not what decode_valid takes
                self._inbox.append(item)

    def _refuse_vehicle(self, topic: str, ke: str) -> None:
        with self._rej_lock:
            self.process["refused_vehicles"] += 1
        self._report(ke, "vehicle_cap", f"{ke}: refused, this process serves {self.max_vehicles} vehicles "
                     f"at most (--max-vehicles; idle ones are evicted after {self.vehicle_idle_s:g} s)",
                     {"reason": "vehicle_cap"})

    def _reject(self, topic: str, ke: str, e: schema.SchemaError) -> None:
        """Count a rejected message (per vehicle when the vehicle is known or the stage's own, else per
        process) and report it (rate-limited)."""
        vid = ke.split("/", 2)[1] if ke.startswith("vdse/") else ""
        reason = e.reason
        with self._rej_lock:
            c = self.rejected.get(vid)
            if c is None and (vid in self.vehicles or vid == self.vehicle_id or len(self.rejected) < self.max_vehicles):
                c = self.rejected[vid] = Counter()
            if c is not None:
                c[reason] += 1
            else:
                self.process["rejected_unknown"] += 1
            r = self._reported.get((ke, reason))
            if r is not None and time.monotonic() - r[0] < REPORT_KEY_S:
                r[1] += 1           # the cheap path of a flood: counted, reported with the next report
                return
        self.last_error = f"{topic}: {e}"      # (no self._lock: a core step holds it, a callback must not wait)
        self._report(ke, reason, f"{ke}: {describe(e)} (see docs/pipeline.md)",
                     {"reason": reason, "field": e.field, "detail": e.detail})

    def _report(self, ke: str, reason: str, text: str, fields: dict) -> None:
        """Log ``text`` and publish it on ``vdse/<id>/diagnostics/<stage>``: at most once per REPORT_KEY_S per
        (key, reason) and REPORT_RATE times a second per process; the reports skipped are counted in the
        next one (``count``)."""
        now = time.monotonic()
        with self._rej_lock:
            k = (ke, reason)
            r = self._reported.get(k)
            if r is None:
                r = [-1e18, 0]
            r[1] += 1
            since = r[1]
            times = self._report_times
            while times and now - times[0] >= 1.0:
                times.popleft()
            if now - r[0] < REPORT_KEY_S or len(times) >= REPORT_RATE:
                self._reported[k] = r
                self._reported.move_to_end(k)
                while len(self._reported) > REPORT_KEYS:
                    self._reported.popitem(last=False)
                return
            times.append(now)
            r[0], r[1] = now, 0
            self._reported[k] = r
            self._reported.move_to_end(k)
            while len(self._reported) > REPORT_KEYS:
                self._reported.popitem(last=False)
            self.process["reports"] += 1
        self.log(text if since == 1 else f"{text} [{since} like it since the last report]")
        vid = schema.vehicle_of(ke) or "_"
        try:
            body = {"stage": self.spec.name, "impl": self.spec.impl, "key": ke, "text": text, "count": since,
                    **{f: v for f, v in fields.items() if v is not None}}
            self._session.put(f"vdse/{vid}/diagnostics/{self.spec.name}", pack_stats(body),
                              encoding=zenoh.Encoding(schema.ENCODING))
        except Exception:  # noqa: BLE001 - a report must never fail the stage (no session in unit tests)
            pass

    def _evict_idle(self, now: float) -> None:
        """Forget the vehicles without input for ``vehicle_idle_s`` (fleet mode only)."""
        if "*" not in self.vehicle_id:
            return
        idle = [v for v, t in list(self._active.items()) if now - t >= self.vehicle_idle_s]
        if not idle:
            return
        if not self._work.acquire(timeout=1.0):
            return
        try:
            with self._lock:
                for vid in idle:
                    self.vehicles.pop(vid, None)
                    self._active.pop(vid, None)
                    self.seeds.pop(vid, None)
                    self.published.pop(vid, None)
                    self.errors.pop(vid, None)
                    for t in [t for (v, t) in self.latest if v == vid]:
                        del self.latest[(vid, t)]
                    self.process["evicted"] += 1
            with self._rej_lock:
                for vid in idle:
                    self.rejected.pop(vid, None)
            for vid in idle:
                for d in (self._tokens, self._pubs):
                    obj = d.pop(vid, None)
                    if obj is not None and vid != self.vehicle_id:
                        try:
                            obj.undeclare()
                        except Exception:  # noqa: BLE001
                            pass
        finally:
            self._work.release()
        self.log(f"evicted {len(idle)} vehicle(s) idle for {self.vehicle_idle_s:g} s: {', '.join(idle[:5])}"
                 f"{' ...' if len(idle) > 5 else ''}")

    def _process(self, topic, ke, payload, t_in, msg=None) -> None:
        hold = False
        if self.realtime:
            # real time: an input that waited longer than SKIP_S is only buffered, not stepped; the next fresh
            # input steps the newest complete sample and the skipped ones are counted lost by the sequencer.
            # Shedding costs a decode, not a core step, so a stage that fell behind catches up at once:
            # latency stays bounded, and a hiccup shorter than SKIP_S loses nothing.
            age = time.monotonic() - t_in
            if age > BEHIND_S:
                self._count_behind(ke, age)
                hold = age > SKIP_S
        self._handle(topic, ke, payload, hold, msg)

    def _count_behind(self, ke: str, age: float) -> None:
        """Count and log (at most once a second) an input that waited longer than BEHIND_S."""
        vid = schema.vehicle_of(ke)
        with self._lock:
            seqr = self.vehicles.get(vid)
            if seqr is not None:
                seqr.counters["behind"] += 1
        now = time.monotonic()
        if now - self._behind_logged >= 1.0:
            self._behind_logged = now
            self.log(f"falling behind: input waited {age * 1e3:.0f} ms, {len(self._inbox)} queued (vehicle {vid})")

    def _error(self, vid, text: str) -> None:
        """Count an error of vehicle ``vid`` and log it; the stage keeps running."""
        with self._lock:
            self.errors[vid] += 1
            self.last_error = text
        self.log(text)

    def _handle(self, topic, ke, payload, hold: bool = False, msg=None):
        """Validate (unless ``msg`` is given: decoded at admission) and feed one message; publish what it
        completes (unless ``hold``). Returns the vehicle id."""
        vid = schema.vehicle_of(ke)
        if not vid:
            return None
        if msg is None:
            item = self._admit(topic, ke, payload)
            if item is None:
                return None
            msg = item[4]
        now = time.monotonic()
        try:
            with self._lock:        # one lock for the cache, the sequencer and its core (stats read them)
                seqr = self.vehicles.get(vid)
                if seqr is None:
                    if len(self.vehicles) >= self.max_vehicles:
                        seqr = None
                    else:
                        seqr = self.vehicles[vid] = VehicleSequencer(
                            lambda: self.spec.make_core(vid), self.spec.primaries, self.spec.feedback,
                            self.realtime, self.spec.feedback_fields, seed=self.seeds.get(vid),
                            output=self.spec.output)
                if seqr is not None:
                    self._active[vid] = now
                    seqr.hold = hold
                    try:
                        results = seqr.feed(topic, msg, now)
                    finally:
                        seqr.hold = False
                    if seqr.took:       # only what the sequencer accepted can seed a restarted stage
                        self._remember(vid, topic, msg["seq"], msg.get("run"), payload)
                    events = list(seqr.events) if seqr.events else ()
                    seqr.events.clear()
        except Exception as e:  # noqa: BLE001 - a core failure is counted, the stage keeps running
            self._error(vid, f"core error on {topic} seq {msg.get('seq')}: {type(e).__name__}: {e}")
            return vid
        if seqr is None:
            self._refuse_vehicle(topic, ke)
            return None
        for kind, text in events:
            self._report(schema.key(vid, topic), kind, f"vdse/{vid}: {text}", {"reason": kind})
        if vid not in self._tokens and len(self._tokens) <= FLEET_TOKENS:
            self._tokens[vid] = self._session.liveliness().declare_token(schema.alive_key(vid, self.spec.name))
        self._publish(vid, seqr, results)
        return vid

    def _publish(self, vid, seqr, results):
        for seq, out, env, republished in results:
            pub = self._pubs.get(vid)
            if pub is None:
                pub = self._pubs[vid] = data_publisher(self._session, schema.key(vid, self.spec.output))
            try:
                data = schema.encode(self.spec.output, out, seq=seq, stage=self.spec.name,
                                     run=env.get("run"), impl=self.spec.impl, src=self.src)
            except (KeyError, TypeError, ValueError) as e:
                self._error(vid, f"cannot encode output seq {seq}: {e}")
                continue
            box = self._outbox
            if box is None:
                pub.put(data)
            else:
                box.append((vid, pub, data))     # poll mode: put with the rest of the burst (_flush)
            with self._lock:
                if not republished:
                    self._remember(vid, self.spec.output, seq, env.get("run"), data)
                if box is None:
                    self.published[vid] += 1
                if republished:
                    seqr.counters["republished"] += 1
        if self._outbox is not None and len(self._outbox) >= POLL_FLUSH:
            self._flush()


def describe(e: schema.SchemaError) -> str:
    """What a rejection says to whoever sent the message: ``missing field 'schema'``, ``out of range: ...``."""
    if e.reason == "missing_field" and e.field:
        return f"missing field '{e.field}'"
    return f"{e.reason.replace('_', ' ')}" + (f": {e.detail}" if e.detail else "")


def _too_large(topic: str, n: int) -> schema.SchemaError:
    return schema.SchemaError("too_large", f"payload of {n} bytes, at most {schema.MAX_PAYLOAD.get(topic, 8192)} "
                              "accepted")


def _encodable(obj):
    """``obj`` with every int msgpack cannot hold (beyond 64 bits) as a string."""
    if isinstance(obj, dict):
        return {k: _encodable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_encodable(v) for v in obj]
    if isinstance(obj, int) and not isinstance(obj, bool) and not -2**63 <= obj < 2**64:
        return str(obj)
    return obj


def pack_stats(d: dict) -> bytes:
    """msgpack of a stats map; never fails on an out-of-range integer (it is sent as a string)."""
    try:
        return msgpack.packb(d, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return msgpack.packb(_encodable(d), use_bin_type=True, default=str)


def add_stage_arguments(parser) -> None:
    """Flags common to every stage: vehicle id, vehicle file, realtime."""
    parser.add_argument("--vehicle-id", default="ego",
                        help="vehicle id in the keys vdse/<id>/...; '*' serves every vehicle (default: ego)")
    parser.add_argument("--vehicle", metavar="FILE", default=None,
                        help="vehicle TOML file (overrides the shipped paper car; may hold stage sections)")
    parser.add_argument("--realtime", action="store_true",
                        help="real-time mode: use the latest inputs, count lost/late samples "
                             "(default: lockstep, process every sample in seq order)")
    parser.add_argument("--poll-ms", type=cliargs.number(0.0, 1000.0, unit="ms"), default=0.0, metavar="MS",
                        help="poll mode: process the inputs in bursts every MS ms (0..1000) instead of "
                             "in Zenoh's callbacks; less CPU per message for a fleet, up to MS ms more "
                             "latency per stage (default 0: callbacks)")
    parser.add_argument("--max-vehicles", type=cliargs.integer(1), default=MAX_VEHICLES, metavar="N",
                        help=f"fleet mode (--vehicle-id '*'): serve at most N vehicles (default {MAX_VEHICLES}); "
                             "messages of further ids are refused and counted")
    parser.add_argument("--vehicle-idle-s", type=cliargs.number(0.0, lo_open=True, unit="s"), default=VEHICLE_IDLE_S, metavar="S",
                        help=f"fleet mode: forget a vehicle without input for S seconds (default {VEHICLE_IDLE_S:g})")
