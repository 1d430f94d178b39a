"""The generic stage runner: feeds a pure core through :mod:`.sequencer`, on a bus given to it.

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
the rest and the inputs of the next ``INLINE_OFF_S`` go to the main thread (:meth:`.dispatch.Dispatch.pump`).
So a core never runs concurrently with itself, no thread is woken per message at a normal load, and no
callback is kept from its subscriber for long.
Before any input is processed, one core is stepped on a synthetic sample (warm-up, in a thread that
:meth:`StageRunner.run` starts before the session opens and :meth:`StageRunner.start` joins).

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
one), each buffering at most :func:`.dispatch.sequencer_buffer` messages per input topic (2000 for one
vehicle; in a fleet stage its share of ``dispatch.FLEET_BUFFER_BYTES``, 512 MiB, at the topics' largest
messages); a vehicle with no input for ``vehicle_idle_s`` (``--vehicle-idle-s``) is evicted (its core, buffers,
last-value cache, token and publisher); while the process is full, messages of a new vehicle id are
refused before decoding (counted ``refused_vehicles``). The stats queryable answers ``?summary`` with one
map per process, ``?from=A;to=B`` with the vehicles whose ids are in [A, B] and ``?offset=N;limit=M``
with a page of vehicles (sorted ids): `vdse status` uses them when there are many vehicles.
SIGINT/SIGTERM stop the loop; everything is undeclared and the session closed (``with zenoh.open``)
before returning.

The parts: the bus is a :class:`.transport.Transport` (:class:`~.transport.ZenohTransport` on a session,
:class:`~.transport.FakeTransport` in tests), given to the constructor or opened by :meth:`StageRunner.run`;
:mod:`.dispatch` takes the inputs to the processing function (:class:`~.dispatch.CallbackDispatch` or
:class:`~.dispatch.PollDispatch`, the :class:`~.dispatch.Outbox` batching the puts); :mod:`.admission` checks
them where they arrive and counts and reports rejections; :mod:`.lastvalue` keeps the last values and
fetches the seeds; :mod:`.stagestats` holds the counters and builds the stats maps. This module keeps the
per-vehicle state (sequencers, publishers, tokens), the processing function and the life cycle.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

import zenoh

from services.common import cliargs, schema
from .admission import REPORT_KEY_S, REPORT_KEYS, REPORT_RATE, SUSPECT_QUEUE, Admission, decode_valid, describe
from .dispatch import (CALLBACK_BUDGET_S, INLINE_OFF_S, POLL_CAPACITY, POLL_FLUSH, SUSPECT_BUDGET_S, SUSPECT_SHARE,
                       CallbackDispatch, Outbox, PollDispatch, sequencer_buffer)
from .lastvalue import SEED_ATTEMPTS, SEED_TIMEOUT, LastValueCache, fetch_seeds
from .sequencer import VehicleSequencer
from .stagestats import StageStats, pack_stats, select
from .transport import Request, Transport, ZenohTransport, data_publisher, intersects

__all__ = ["StageSpec", "StageRunner", "install_stop_handlers", "add_stage_arguments", "data_publisher",
           "pack_stats", "describe", "decode_valid",
           "BEHIND_S", "SKIP_S", "SEED_TIMEOUT", "SEED_ATTEMPTS", "CALLBACK_BUDGET_S", "INLINE_OFF_S",
           "POLL_CAPACITY", "POLL_FLUSH", "MAX_VEHICLES", "VEHICLE_IDLE_S", "REPORT_RATE", "REPORT_KEY_S",
           "REPORT_KEYS", "SWITCH_INTERVAL_S", "FLEET_TOKENS", "SUSPECT_QUEUE", "SUSPECT_BUDGET_S", "SUSPECT_SHARE"]

BEHIND_S = 0.2          # real time: an input that waited longer than this is counted "behind"
SKIP_S = 2.0            # real time: an input that waited longer than this is shed (buffered, not stepped)
MAX_VEHICLES = 1000         # fleet mode: vehicles per stage process (--max-vehicles)
VEHICLE_IDLE_S = 60.0       # fleet mode: a vehicle without input this long is evicted (--vehicle-idle-s)
SWITCH_INTERVAL_S = float(os.environ.get("VDSE_SWITCH_INTERVAL_S", "0.001"))   # GIL switch interval (Python: 5 ms)
FLEET_TOKENS = 100          # fleet mode: per-vehicle liveliness tokens for this many vehicles at most (the
                            # wildcard token vdse/*/alive/<stage> answers for all: 10,000 tokens choke a link)


@dataclass
class StageSpec:
    """What a stage is: its name, implementation, topics and core factory (each service builds one).

    Parameters
    ----------
    name, impl : str
        The stage (liveliness and stats keys) and its implementation (``mu_sp:ss``).
    primaries : tuple of str
        The topics joined by seq.
    output : str
        The published topic.
    make_core : callable
        ``make_core(vehicle_id)`` -> a :class:`.stage.StageCore`.
    feedback : str, optional
        A latest-value input (state_ckf: ``mu``), and the ``feedback_fields`` of it the core gets.
    feedback_fields : tuple of str, optional
    extra : dict
        Shown in the stats.
    """
    name: str                                   # stage name (liveliness / stats key)
    impl: str                                   # implementation, e.g. "mu_sp:ss"
    primaries: tuple[str, ...]                  # topics joined by seq
    output: str                                 # published topic
    make_core: Callable[[str], Any]             # vehicle id -> core (initial_state / step)
    feedback: str | None = None                 # latest-value input (state_ckf: mu)
    feedback_fields: tuple[str, ...] | None = None  # fields of the feedback given to the core
    extra: dict = field(default_factory=dict)   # shown in stats


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop``."""
    def handler(signum, frame):
        stop.set()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handler)


class StageRunner:
    """One stage process: its vehicles' sequencers and cores, fed from the bus, their outputs put back.

    Parameters
    ----------
    spec : StageSpec
        The stage: its topics and core factory.
    vehicle_id : str
        The vehicle served; ``*``: every vehicle (a fleet stage, at most ``max_vehicles``).
    realtime : bool
        Real-time mode (the latest inputs; late and lost ones counted) instead of lockstep.
    log : callable, optional
        ``log(text)``; default: a ``[<stage>] text`` line on stderr.
    poll_s : float
        0: process the inputs in Zenoh's callbacks; 0 < poll_s <= 1: poll mode, a burst every ``poll_s``.
    max_vehicles : int, optional
        Fleet mode: vehicles served at most (default ``MAX_VEHICLES``; a fixed vehicle id is one).
    vehicle_idle_s : float, optional
        Fleet mode: a vehicle without input this long is evicted (default ``VEHICLE_IDLE_S``).
    transport : Transport, optional
        The bus (:class:`~.transport.ZenohTransport`, :class:`~.transport.FakeTransport`); :meth:`run`
        opens one on a new session.

    Attributes
    ----------
    vehicles : dict of str to VehicleSequencer
        The vehicles served now.
    counts : StageStats
        The counters (published, errors, rejected, per process).
    seeds : dict
        What each vehicle resumed from (:func:`~.lastvalue.fetch_seeds`).
    """

    def __init__(self, spec: StageSpec, vehicle_id: str = "ego", realtime: bool = False,
                 log: Callable[[str], None] | None = None, poll_s: float = 0.0,
                 max_vehicles: int | None = None, vehicle_idle_s: float | None = None,
                 transport: Transport | None = None):
        if not (poll_s >= 0.0 and poll_s <= 1.0):
            raise ValueError(f"poll period {poll_s!r} s: expected 0 (callbacks) to 1 s")
        max_vehicles = MAX_VEHICLES if max_vehicles is None else max_vehicles
        if max_vehicles < 1:
            raise ValueError(f"max_vehicles {max_vehicles!r}: expected >= 1")
        self.spec = spec
        self.vehicle_id = vehicle_id
        self.realtime = realtime
        self.poll_s = float(poll_s)
        self.max_vehicles = 1 if "*" not in vehicle_id else int(max_vehicles)
        self.vehicle_idle_s = float(VEHICLE_IDLE_S if vehicle_idle_s is None else vehicle_idle_s)
        topics = (*spec.primaries, *((spec.feedback,) if spec.feedback else ()))
        self.max_buffer = sequencer_buffer(topics, self.max_vehicles)   # per vehicle and topic
        self.transport = transport
        self.log = log or (lambda s: print(f"[{spec.name}] {s}", file=sys.stderr, flush=True))
        self.src = schema.new_src()              # envelope "src" of outputs
        self.vehicles: dict[str, VehicleSequencer] = {}
        self.seeds: dict[str, dict[str, dict]] = {}  # vid -> topic -> message
        self.counts = StageStats(spec.name, spec.impl, realtime, self.max_vehicles, self.src)
        self._lock = threading.Lock()   # the sequencers and their cores, the cache, the counts (stats read them)
        self.cache = LastValueCache(self._lock, self.log)
        self.admission = Admission(spec.name, spec.impl, vehicle_id, self.max_vehicles, self.vehicle_idle_s,
                                   self.vehicles, self.counts, self._put, self.log)
        # outputs queued to be put together: always in poll mode, during a backlog with callbacks
        self._outbox = Outbox(self._count_published, self._error, batch=bool(poll_s))
        parts = (self._process, self.admission, self._outbox, self._runner_error)
        self.dispatch = (PollDispatch(*parts, self.poll_s, ring=realtime) if poll_s else CallbackDispatch(*parts))
        self._active: dict[str, float] = {}      # vid -> monotonic time of its last valid input
        self._pubs: dict[str, Any] = {}          # vid -> data publisher of its output
        self._warm: threading.Thread | None = None   # the warm-up, from :meth:`run` or :meth:`start`
        self._tokens: dict[str, Any] = {}        # vid -> liveliness token
        self._subs: list = []
        self._queryables: list = []
        self._behind_logged = 0.0

    # -- stats -------------------------------------------------------------------------------------
    def _ids(self) -> list[str]:
        return sorted(self.vehicles) or ([self.vehicle_id] if "*" not in self.vehicle_id else [])

    def stats(self, vid: str) -> dict:
        """The stats map of vehicle ``vid`` (what ``vdse/<vid>/stats/<stage>`` answers)."""
        with self._lock:
            return self.counts.vehicle(vid, self.vehicles.get(vid), len(self.vehicles))

    def summary(self) -> dict:
        """One map for the whole process (``?summary``): its vehicles (sorted ids) and summed counters."""
        with self._lock:
            return self.counts.summary(self._ids(), list(self.vehicles.values()))

    def _on_stats_query(self, query: Request) -> None:
        try:
            stage = self.spec.name
            if query.params.get("summary") is not None:
                query.reply(schema.stats_key(self.vehicle_id, stage), pack_stats(self.summary()))
                return
            with self._lock:
                vids = self._ids()
            if "*" not in query.key:
                vids = [v for v in vids if schema.stats_key(v, stage) == query.key]
            for vid in select(vids, query.params):
                k = schema.stats_key(vid, stage)
                if intersects(query.key, k):
                    query.reply(k, pack_stats(self.stats(vid)))
        except Exception as e:  # noqa: BLE001 - a stats query must never kill the stage
            self.log(f"stats query failed: {e}")

    # -- life cycle --------------------------------------------------------------------------------
    def run(self, conf: zenoh.Config, stop: threading.Event | None = None) -> int:
        """Open a Zenoh session on ``conf`` and :meth:`serve` on it until ``stop`` is set; 0 once closed.

        The warm-up (loading the kernels, CPU) begins before the session opens: a peer's ``zenoh.open`` waits
        for its peers (zenoh's ``scouting/delay``, 0.5 s by default) with the GIL released, and the warm-up
        runs in that wait instead of after it."""
        self._begin_warm_up()
        with zenoh.open(conf) as session:
            self.transport = ZenohTransport(session, realtime=self.realtime)
            self.serve(stop)
        self.log("stopped")
        return 0

    def serve(self, stop: threading.Event | None = None) -> int:
        """:meth:`start`, dispatch the inputs until ``stop`` is set, :meth:`close`.

        Parameters
        ----------
        stop : threading.Event, optional
            Set to stop (SIGINT/SIGTERM under :func:`.stagecli.stage_main`).

        Returns
        -------
        int
            0.
        """
        if self.transport is None:
            raise ValueError("StageRunner.serve: no transport (give one to the constructor, or use run)")
        stop = stop or threading.Event()
        # a callback waiting for the GIL while the main thread checks suspects (a flood) waits up to the switch
        # interval: 1 ms instead of Python's 5 ms keeps that wait small against the 20 ms round trip
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.start()
        try:
            self.dispatch.serve(stop, self.evict_idle)
        finally:
            self.close()
        return 0

    def _topics(self) -> list[str]:
        return list(self.spec.primaries) + ([self.spec.feedback] if self.spec.feedback else [])

    def start(self) -> None:
        """Subscribe (inputs are queued from now on), declare the stats queryable, fetch the seeds while a
        core warms up (another thread), declare the last-value queryables, process the inputs; then declare
        the liveliness token (alive means serving)."""
        t, spec, vid = self.transport, self.spec, self.vehicle_id
        topics = self._topics()
        self._subs = [self.dispatch.subscribe(t, topic, schema.key(vid, topic)) for topic in topics]
        self._queryables = [t.queryable(schema.stats_key(vid, spec.name), self._on_stats_query)]
        # the warm-up (CPU: loading the kernels) while the seeds are fetched (waiting for replies), both
        # before our own last-value queryables and token exist
        warm = self._warm or self._begin_warm_up()
        try:
            self.seeds.update(fetch_seeds(t, vid, spec.output, spec.impl, spec.feedback, self.log))
        finally:
            warm.join()
        self._queryables += [t.queryable(schema.key(vid, topic), self.cache.handler(topic))
                             for topic in dict.fromkeys(topics + [spec.output])]
        self.dispatch.ready = True          # inputs that arrived during the start are processed from now on
        # alive only once it serves: a source that waits for the token (--wait-for) does not run into a
        # warm-up (~24 s on a cold compile cache). A wildcard stage is alive for every vehicle (token
        # vdse/*/alive/<stage>) and also declares vdse/<id>/alive/<stage> for each of the first
        # FLEET_TOKENS vehicles it has seen
        self._tokens[vid] = t.token(schema.alive_key(vid, spec.name))
        self.log(f"{spec.impl} serving vdse/{vid}/{{{','.join(topics)}}} -> {spec.output} "
                 f"({'realtime' if self.realtime else 'lockstep'}"
                 f"{f', polled every {self.poll_s * 1e3:g} ms' if self.poll_s else ''})")

    def close(self) -> None:
        """Stop processing, undeclare the subscribers, then (once a callback at work is done) the tokens,
        queryables and publishers."""
        self.dispatch.ready = False
        for obj in self._subs:
            _undeclare(obj)
        with self.dispatch.exclusive(5.0):      # let a callback that is processing finish
            for obj in list(self._tokens.values()) + self._queryables + list(self._pubs.values()):
                _undeclare(obj)

    def _begin_warm_up(self) -> threading.Thread:
        """Start :meth:`_warm_up` in a thread of its own (once); :meth:`start` joins it."""
        if self._warm is None:
            self._warm = threading.Thread(target=self._warm_up, name="warm-up", daemon=True)
            self._warm.start()
        return self._warm

    def _warm_up(self) -> None:
        """Build one core and step it once on a synthetic sample before any input is processed: the JIT
        backends load their compiled kernels on the first call (~0.5-1 s), which must not happen in a
        callback thread (see :meth:`.dispatch.Dispatch.pump`); :meth:`start` runs it in a thread of its own
        while the seeds are fetched. The result is discarded; a core that rejects the synthetic sample is
        fine (its kernels are loaded by then, or it has none)."""
        t0 = time.monotonic()
        try:
            core = self.spec.make_core(self.vehicle_id)
            core.step(core.initial_state(), schema.synthetic_inputs(self.spec.primaries, self.spec.feedback_fields))
        except Exception as e:  # noqa: BLE001
            self.log(f"warm-up step: {type(e).__name__}: {e} (ignored)")
        dt = time.monotonic() - t0
        if dt > 0.2:
            self.log(f"warm-up took {dt:.1f} s")

    def evict_idle(self, now: float | None = None) -> None:
        """Forget the vehicles without input for ``vehicle_idle_s`` (fleet mode only): their sequencers,
        last values, counters, token and publisher.

        Parameters
        ----------
        now : float, optional
            ``time.monotonic()`` (default: now).
        """
        if "*" not in self.vehicle_id:
            return
        now = time.monotonic() if now is None else now
        idle = [v for v, t in list(self._active.items()) if now - t >= self.vehicle_idle_s]
        if not idle:
            return
        with self.dispatch.exclusive(1.0) as got:
            if not got:
                return
            with self._lock:
                for vid in idle:
                    self.vehicles.pop(vid, None)
                    self._active.pop(vid, None)
                    self.seeds.pop(vid, None)
                    self.counts.forget(vid)
                    self.cache.forget(vid)
                    self.counts.process["evicted"] += 1
            for vid in idle:
                self.admission.forget(vid)
                for d in (self._tokens, self._pubs):
                    obj = d.pop(vid, None)
                    if obj is not None and vid != self.vehicle_id:
                        _undeclare(obj)
        self.log(f"evicted {len(idle)} vehicle(s) idle for {self.vehicle_idle_s:g} s: {', '.join(idle[:5])}"
                 f"{' ...' if len(idle) > 5 else ''}")

    # -- processing --------------------------------------------------------------------------------
    def feed(self, topic: str, key: str, payload: bytes, received: float | None = None) -> str | None:
        """Check one message fully and process it now, in this thread (tests, benches, a hand-driven
        runner; not while :meth:`serve` dispatches).

        Parameters
        ----------
        topic : str
            Its topic (``sensors``, ``state``, ...).
        key : str
            Its key, ``vdse/<id>/<topic>``.
        payload : bytes
        received : float, optional
            When it arrived (``time.monotonic()``): real time sheds it if it waited too long (``SKIP_S``).
            None: no age.

        Returns
        -------
        str or None
            The vehicle id, or None when refused or rejected.
        """
        if received is None:
            return self._handle(topic, key, payload)
        return self._process(topic, key, payload, received)

    def _process(self, topic, ke, payload, t_in, msg=None):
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
        return self._handle(topic, ke, payload, hold, msg)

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
            self.log(f"falling behind: input waited {age * 1e3:.0f} ms, {self.dispatch.queued} queued "
                     f"(vehicle {vid})")

    def _error(self, vid, text: str) -> None:
        """Count an error of vehicle ``vid`` and log it; the stage keeps running."""
        with self._lock:
            self.counts.errors[vid] += 1
            self.counts.last_error = text
        self.log(text)

    def _runner_error(self, text: str) -> None:
        with self._lock:
            self.counts.last_error = text
        self.log(text)

    def _put(self, key: str, payload: bytes) -> None:
        self.transport.put(key, payload)

    def _count_published(self, n: Counter) -> None:
        with self._lock:
            for vid, k in n.items():
                self.counts.published[vid] += k

    def _handle(self, topic, ke, payload, hold: bool = False, msg=None):
        """Validate (unless ``msg`` is given: decoded at admission) and feed one message; publish what it
        completes (unless ``hold``). Returns the vehicle id."""
        vid = schema.vehicle_of(ke)
        if not vid:
            return None
        if msg is None:
            item = self.admission.admit(topic, ke, payload)
            if item is None:
                return None
            msg = item[4]
        now = time.monotonic()
        events = ()
        try:
            with self._lock:        # one lock for the cache, the sequencer and its core (stats read them)
                seqr = self.vehicles.get(vid)
                if seqr is None and len(self.vehicles) < self.max_vehicles:
                    seqr = self.vehicles[vid] = self._new_sequencer(vid)
                if seqr is not None:
                    self._active[vid] = now
                    seqr.hold = hold
                    try:
                        results = seqr.feed(topic, msg, now)
                    finally:
                        seqr.hold = False
                    if seqr.took:       # only what the sequencer accepted can seed a restarted stage
                        self.cache.remember(vid, topic, msg["seq"], msg.get("run"), payload)
                    if seqr.events:     # conflicts, resyncs (rare): reported below, outside the lock
                        events = list(seqr.events)
                        seqr.events.clear()
        except Exception as e:  # noqa: BLE001 - a core failure is counted, the stage keeps running
            self._error(vid, f"core error on {topic} seq {msg.get('seq')}: {type(e).__name__}: {e}")
            return vid
        if seqr is None:
            self.admission.refuse_vehicle(ke)
            return None
        for kind, text in events:
            self.admission.report(schema.key(vid, topic), kind, f"vdse/{vid}: {text}", {"reason": kind})
        if vid not in self._tokens and len(self._tokens) <= FLEET_TOKENS:
            self._tokens[vid] = self.transport.token(schema.alive_key(vid, self.spec.name))
        if results:
            self._publish(vid, seqr, results)
        return vid

    def _new_sequencer(self, vid: str) -> VehicleSequencer:
        """The sequencer of a vehicle seen for the first time (its core made by the spec's factory)."""
        spec = self.spec
        return VehicleSequencer(lambda: self.spec.make_core(vid), spec.primaries, spec.feedback, self.realtime,
                                spec.feedback_fields, seed=self.seeds.get(vid), output=spec.output,
                                max_buffer=self.max_buffer)

    def _publish(self, vid, seqr, results):
        """Encode and put (or queue) each of ``results``, the sequencer's ``(seq, outputs, envelope,
        republished)``; keep the new ones as the output's last value; count them."""
        spec, outbox, cache, counts = self.spec, self._outbox, self.cache, self.counts
        output = spec.output
        for seq, out, env, republished in results:
            pub = self._pubs.get(vid)
            if pub is None:
                pub = self._pubs[vid] = self.transport.publisher(schema.key(vid, output))
            run = env.get("run")
            try:
                data = schema.encode(output, out, seq=seq, stage=spec.name, run=run, impl=spec.impl, src=self.src)
            except (KeyError, TypeError, ValueError) as e:
                self._error(vid, f"cannot encode output seq {seq}: {e}")
                continue
            put_now = outbox.put(vid, pub, data)    # else queued: put with the rest of the burst
            with self._lock:
                if not republished:
                    cache.remember(vid, output, seq, run, data)
                if put_now:
                    counts.published[vid] += 1
                if republished:
                    seqr.counters["republished"] += 1
        outbox.flush_if_full()


def _undeclare(obj) -> None:
    try:
        obj.undeclare()
    except Exception:  # noqa: BLE001
        pass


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
