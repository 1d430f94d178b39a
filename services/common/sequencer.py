"""Per-vehicle sample sequencing of a stage: pure logic, no Zenoh (unit-testable).

A stage has ``primaries`` (topics joined by ``seq``: all must be present for sample k) and an optional
``feedback`` topic (state_ckf: ``mu``). For each sample the core gets one merged mapping:
the primaries in order (later ones override: ``sensors`` then ``tire_force``), then the feedback's
``feedback_fields`` (state_ckf: ``mu_*`` only) -- exactly what :class:`vdse.estimator.Estimator` passes.
Envelope fields are stripped.

Lockstep (default)
    Samples are processed strictly in seq order; out-of-order arrivals are buffered. The first
    complete sample seen is the start. With a feedback topic, sample k > start waits for
    feedback(k-1); the start sample uses the latest feedback known (none: the core's default).
    A primary (the last one in ``primaries``) whose seq was already processed is a duplicate: the
    cached output is re-published (this is how a re-sent sample flows down a running chain to a newly
    started stage, e.g. after a swap). A new ``run`` id resets the vehicle's core state.

Resume (``seed``)
    A (re)started stage may be given the latest messages seen on the bus: ``seed[output]`` (its own last
    output, e.g. from a crashed predecessor) becomes ``core.initial_state(from_outputs=...)`` and
    ``seed[feedback]`` a known feedback for the start sample -- only before the first sample is processed
    and only for the run id the seed belongs to. What a seed claims is checked against the first live
    sample before that sample is stepped: a seed whose seq is more than ``WINDOW`` from the start sample's,
    or whose ``t`` is more than ``SEED_AHEAD_S`` (1 s) after the start sample's, claims a past or a future
    the stream does not have (a re-sent sample just before the seed is fine); and a core may check the seed's physics
    against the live inputs (an optional ``seed_consistent(from_outputs, inputs)`` that returns None or the
    reason; state_ckf: the seed's v_X within the wheel speeds). A seed that fails is dropped before it is
    used: the core starts from its own initial state (own output) or without that feedback, counted
    ``seed_rejected`` and reported with its reason (an event). So a forged or stale resume seed cannot
    steer a restarted stage.

Real time (``realtime=True``)
    The newest complete sample is processed at once with the latest feedback; older incomplete ones are
    dropped and counted ``lost``; arrivals older than the last processed sample are counted ``late``.
    With ``hold`` set, a message is only buffered (the runner holds inputs that waited too long); the
    next message fed without ``hold`` that completes a sample steps it, and the held samples before it
    are dropped and counted ``lost``: a stage that fell behind skips to the latest inputs instead of
    working through stale ones.

Sequence discipline (the same in both modes)
    A message's seq is checked against the stream's own history: the reference is the next expected seq
    (lockstep) or the last processed one (real time); a primary or feedback message more than ``WINDOW``
    (1000) samples away from it, in the same run, is dropped and counted ``seq_jump``. ``RESYNC_N`` (3)
    such messages in a row on one topic, each at most ``WINDOW`` after the one before, are a real jump
    of the stream: the vehicle resynchronises on them (counted ``resyncs``; buffers emptied, the core's
    state kept). So one forged seq (even the largest, 2^63 - 1) is never stepped and never makes the
    real samples late or stale; a stream that really jumps (or whose first message was forged) loses at
    most ``RESYNC_N - 1`` messages: that many samples in real time, that many re-sends in lockstep.
    In lockstep the buffer keeps the seqs nearest to the expected one (a full buffer drops the farthest),
    so future seqs cannot push the real next sample out. A buffer holds ``max_buffer`` messages per topic
    (``MAX_BUFFER``; in a fleet stage the vehicle's share of the stage's byte budget, set by the runner).

Source discipline (two sources or two copies of a stage on one vehicle)
    A new ``run`` id on a primary takes the vehicle over at once (a real restart of the source: the core
    is reset); the displaced run is kept aside for ``QUIET_S`` (1 s). If the displaced run's leading
    topic (the first primary: the source's own key) speaks again within that time, two sources are live:
    the first run gets the vehicle back, as it was (counted ``conflicts``), and messages of any other run
    are dropped (counted ``other_run``) until the first run has been quiet for ``QUIET_S``; then the next
    new run takes over. Per topic, the first producing process (envelope ``src``) wins the same way: a
    message from another ``src`` is dropped (``other_source``) until the first has been quiet for
    ``QUIET_S`` (a restarted stage takes over once its predecessor is gone). Each conflict is described
    in :attr:`VehicleSequencer.events` (the runner reports them on the diagnostics key).
"""
from __future__ import annotations

import time
from collections import Counter, OrderedDict, deque
from typing import Any, Callable, Mapping

from services.common.schema import ENVELOPE, payload_fields

MAX_BUFFER = 2000       # messages buffered per topic and vehicle (lockstep: the nearest to the expected seq)
MIN_BUFFER = 2          # ... at least, however many vehicles a fleet stage serves (its limit: the runner's)
CACHE = 64
WINDOW = 1000           # the largest seq jump accepted from the stream's reference [samples]
RESYNC_N = 3            # this many out-of-window messages in a row on a topic, consistent among them: resync
SEED_AHEAD_S = 1.0      # a resume seed may be this far ahead of the first live sample (a re-send) [s]
QUIET_S = 1.0           # a run / a producing process holds the vehicle / topic until quiet this long [s]
#: what belongs to one run (kept aside while another run holds the vehicle)
_RUN_STATE = ("core", "run", "buf", "fb", "latest_fb", "resumed_from", "state", "start", "next", "last", "cache",
              "jump", "led")


class VehicleSequencer:
    """One vehicle's sequencing of a stage's inputs (module docstring).

    Parameters
    ----------
    make_core : callable
        ``make_core()``: a fresh stage core (a new run resets to one).
    primaries : tuple of str
        The topics joined by seq; the first is the source's own key.
    feedback : str, optional
        The feedback topic (state_ckf: ``mu``).
    realtime : bool
        Real time instead of lockstep.
    feedback_fields : tuple of str, optional
        The feedback's fields the core takes (None: all but ``t``).
    seed : dict, optional
        Topic -> the latest message seen on the bus (see "Resume").
    output : str, optional
        The stage's output topic (its seed resumes the core).
    max_buffer : int
        Messages buffered per topic at most (``MAX_BUFFER``; a fleet stage gives each vehicle its share,
        :func:`services.common.dispatch.sequencer_buffer`), at least ``MIN_BUFFER``.
    """

    def __init__(self, make_core: Callable[[], Any], primaries: tuple[str, ...], feedback: str | None = None,
                 realtime: bool = False, feedback_fields: tuple[str, ...] | None = None,
                 seed: dict[str, Mapping[str, Any]] | None = None, output: str | None = None,
                 max_buffer: int = MAX_BUFFER):
        if max_buffer < MIN_BUFFER:
            raise ValueError(f"max_buffer {max_buffer!r}: expected >= {MIN_BUFFER}")
        self.max_buffer = int(max_buffer)       # messages per topic (a fleet stage's share, the runner's)
        self.make_core = make_core
        self.seed = dict(seed or {})
        self.output = output
        self.resumed_from: dict[str, int] = {}
        self.feedback_fields = feedback_fields
        self.primaries = tuple(primaries)
        self.feedback = feedback
        self.realtime = realtime
        self.counters: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.hold = False
        self.took = False                       # the last message fed passed the discipline checks
        self.events: deque = deque(maxlen=16)   # (kind, text) of conflicts and resyncs, for the runner to report
        self.seen = -1e18                       # monotonic time of the last message of the current run
        self.stash: dict | None = None          # the displaced run's state (see "Source discipline")
        self.stash_t = -1e18                    # when it was displaced
        self.refuse_until = -1e18               # other runs are dropped until then (a conflict)
        self.srcs: dict[str, list] = {}         # topic -> [src, last seen]
        self._reset(None)

    # -- state ---------------------------------------------------------------------------------
    def _reset(self, run):
        self.core = self.make_core()
        self.run = run
        self.buf: dict[str, dict[int, dict]] = {p: {} for p in self.primaries}
        self.fb: dict[int, dict] = {}
        self.latest_fb: dict | None = None
        self.resumed_from = {}
        own = self.seed.get(self.output) if self.output else None
        if self.counters["processed"] == 0 and own is not None and own.get("run") == run:
            try:
                self.state = self.core.initial_state(from_outputs=payload_fields(own))
                self.resumed_from[self.output] = int(own["seq"])
            except TypeError:       # a --core plugin without from_outputs: start from its initial state
                self.state = self.core.initial_state()
        else:
            self.state = self.core.initial_state()
        fb = self.seed.get(self.feedback) if self.feedback else None
        if self.counters["processed"] == 0 and fb is not None and fb.get("run") == run:
            self.fb[int(fb["seq"])] = dict(fb)
            self.latest_fb = dict(fb)
            self.resumed_from[self.feedback] = int(fb["seq"])
        self.start: int | None = None
        self.next: int | None = None     # lockstep: next seq to process
        self.last: int | None = None     # last processed seq
        self.cache: OrderedDict[int, dict] = OrderedDict()
        self.jump: dict[str, tuple[int, int]] = {}   # topic -> (last out-of-window seq, how many in a row)
        self.led = False                 # the current run was seen on the leading topic (primaries[0])

    def _snapshot(self) -> dict:
        return {k: getattr(self, k) for k in _RUN_STATE}

    def _restore(self, snap: dict) -> None:
        for k, v in snap.items():
            setattr(self, k, v)

    def _event(self, kind: str, text: str) -> None:
        self.counters[kind] += 1
        self.events.append((kind, text))

    # -- discipline ------------------------------------------------------------------------------
    def _source_ok(self, topic: str, msg: Mapping[str, Any], now: float) -> bool:
        """The first producing process (``src``) of ``topic`` holds it until quiet for QUIET_S."""
        src = msg.get("src")
        cur = self.srcs.get(topic)
        if cur is not None and cur[0] == src:
            cur[1] = now                        # the holder again (every message but the unusual ones)
            return True
        if cur is None:
            self.srcs[topic] = [src, now]
            return True
        if now - cur[1] >= QUIET_S:
            self.srcs[topic] = [src, now]
            self.counters["source_changes"] += 1
            return True
        self.counters["other_source"] += 1
        if self.counters["other_source"] == 1 or self.counters["other_source"] % 1000 == 0:
            self.events.append(("other_source", f"two producers on {topic}: src {cur[0]!r} holds it, "
                                f"src {src!r} dropped until the first is quiet for {QUIET_S:g} s "
                                f"({self.counters['other_source']} dropped)"))
        return False

    def _run_ok(self, topic: str, run, now: float) -> bool:
        """Apply the run rule (see "Source discipline") to a primary message of another run than the current
        one. True: go on with the message (under the run now current)."""
        quiet = now - self.seen >= QUIET_S
        if now < self.refuse_until and not quiet:
            self.refuse_until = now + QUIET_S
            self.counters["other_run"] += 1
            return False
        lead = topic == self.primaries[0]
        back = self.stash is not None and self.stash["run"] == run and now - self.stash_t < QUIET_S
        if back and (not lead or not self.led):
            # a late message of the displaced run: an output derived from it, or its source's tail that
            # crossed the new run's first (derived) message; not a second source
            self.counters["stale"] += 1
            return False
        if back and not quiet:
            # the displaced run speaks again: two live sources. The first one gets the vehicle back.
            other = self.run
            cur = self._snapshot()
            self._restore(self.stash)
            self.stash, self.stash_t = cur, now
            self.refuse_until = now + QUIET_S
            self._event("conflicts", f"two sources: run {run!r} and run {other!r} on one vehicle; "
                        f"run {run!r} (the first) kept, other runs dropped until it is quiet for {QUIET_S:g} s")
            return True
        if self.run is not None and not quiet:
            self.stash, self.stash_t = self._snapshot(), now
        else:
            self.stash = None
        if self.run is not None or self.last is not None:
            self.counters["resets"] += 1
        self._reset(run)
        return True

    def _seq_ok(self, topic: str, seq: int) -> bool:
        """The jump bound and the resync rule (see "Sequence discipline")."""
        ref = self.next if (not self.realtime and self.next is not None) else self.last
        if ref is None or abs(seq - ref) <= WINDOW:
            self.jump.pop(topic, None)
            return True
        cand = self.jump.get(topic)
        n = cand[1] + 1 if cand is not None and 0 <= seq - cand[0] <= WINDOW else 1
        self.jump[topic] = (seq, n)
        if n < RESYNC_N or topic == self.feedback:
            self.counters["seq_jump"] += 1
            return False
        self._event("resyncs", f"{topic}: seq jumped from {ref} to {seq} in {RESYNC_N} messages in a row: "
                    f"resynchronised")
        for b in self.buf.values():
            b.clear()
        self.fb.clear()
        self.latest_fb = None
        self.cache.clear()
        self.jump.clear()
        self.start = self.next = self.last = None
        return True

    # -- input -----------------------------------------------------------------------------------
    def feed(self, topic: str, msg: Mapping[str, Any], now: float | None = None) -> list[tuple[int, dict, dict, bool]]:
        """Feed one validated message; returns [(seq, outputs, source_envelope, republished)].

        ``now``: the caller's monotonic clock [s] (default ``time.monotonic()``), for the quiet times.
        The message is kept as it is, not copied: the caller hands it over and must not change it."""
        self.received[topic] += 1
        self.took = False
        if now is None:
            now = time.monotonic()
        seq = int(msg["seq"])
        run = msg.get("run")
        if not self._source_ok(topic, msg, now):
            return []
        if topic == self.feedback:
            if run is not None and self.run is not None and run != self.run:
                self.counters["stale"] += 1
                return []
            if not self._seq_ok(topic, seq):
                return []
            self.took = True
            if self.latest_fb is None or seq >= int(self.latest_fb["seq"]):
                self.latest_fb = msg
            if seq in self.fb:          # a second mu for the same sample (e.g. during a swap):
                self.counters["duplicates"] += 1   # keep the first, as the simulator does
            else:
                self.fb[seq] = msg
            if self.realtime:
                # real time steps with latest_fb only; fb serves the duplicate count: keep the newest CACHE
                # (dropping the first inserted is O(1); min() over a full buffer cost ~25 us a message)
                while len(self.fb) > min(CACHE, self.max_buffer):
                    del self.fb[next(iter(self.fb))]
                return []
            self._prune(self.fb)
            return self._advance()
        if run is not None and run != self.run:
            if self.run is None and self.last is None and self.next is None:
                self._reset(run)                 # the first run seen
            elif not self._run_ok(topic, run, now):
                return []
        if run is None or run == self.run:
            self.seen = now
            if topic == self.primaries[0]:
                self.led = True
        if not self._seq_ok(topic, seq):
            return []
        self.took = True
        if seq in self.cache:
            if topic == self.primaries[-1]:
                self.counters["duplicates"] += 1
                out, env = self.cache[seq]
                return [(seq, out, env, True)]
            return []
        if self.realtime:
            if self.last is not None and seq <= self.last:
                self.counters["late"] += 1
                return []
            buf = self.buf
            buf[topic][seq] = msg
            self._prune(buf[topic])
            if self.hold:
                return []
            # not holding, every complete sample is stepped as soon as it completes: so when this one
            # completes sample seq, seq is the newest complete sample (the general search is not needed)
            for p in self.primaries:
                if seq not in buf[p]:
                    return []
            return self._step_newest(seq)
        if self.next is not None and seq < self.next:
            self.counters["stale"] += 1
            return []
        self.buf[topic][seq] = msg
        self._prune(self.buf[topic])
        return self._advance()

    def _prune(self, d: dict):
        """Bound a buffer: real time drops the oldest seq; lockstep the one farthest from the expected seq
        (so future seqs cannot push the real next sample out)."""
        while len(d) > self.max_buffer:
            if self.realtime:
                d.pop(min(d))
            else:
                ref = self.next if self.next is not None else min(d)
                d.pop(max(d, key=lambda s: abs(s - ref)))

    def _merged(self, k: int, fb: Mapping | None) -> dict:
        """The core's inputs of sample ``k``: the primaries' messages merged in order without the envelope,
        then the feedback ``fb``'s ``feedback_fields`` that it has (None: all its fields but ``t``)."""
        buf = self.buf
        inputs: dict[str, Any] = {}
        for p in self.primaries:
            inputs.update(buf[p][k])
        for e in ENVELOPE:
            inputs.pop(e, None)
        if fb is not None:
            if self.feedback_fields is None:
                inputs.update({f: v for f, v in payload_fields(fb).items() if f != "t"})
            else:
                inputs.update({f: fb[f] for f in self.feedback_fields if f in fb})
        return inputs

    def _check_seed(self, k: int, fb: Mapping | None) -> Mapping | None:
        """Before the first step (sample ``k``): drop the parts of the resume seed that the live sample
        contradicts (see "Resume"); returns the feedback to step with."""
        inputs = self._merged(k, None)
        t = inputs.get("t")
        for topic in [tp for tp in (self.output, self.feedback) if tp is not None and tp in self.resumed_from]:
            msg = self.seed[topic]
            why = None
            if abs(int(msg["seq"]) - k) > WINDOW:
                why = f"its seq {msg['seq']} is more than {WINDOW} from the first live sample's ({k})"
            elif t is not None and msg.get("t") is not None and float(msg["t"]) - float(t) > SEED_AHEAD_S:
                why = (f"its t {float(msg['t']):.6g} s is more than {SEED_AHEAD_S:g} s after the first live "
                       f"sample's ({float(t):.6g} s)")
            elif topic == self.output:
                check = getattr(self.core, "seed_consistent", None)
                if check is not None:
                    why = check(payload_fields(msg), inputs)
            if why is None:
                continue
            del self.resumed_from[topic]
            if topic == self.output:
                self.state = self.core.initial_state()
            else:
                s = int(msg["seq"])
                if self.fb.get(s) == msg:
                    del self.fb[s]
                if self.latest_fb == msg:
                    self.latest_fb = None
                if fb == msg:
                    fb = None
            self._event("seed_rejected", f"resume seed of {topic} (seq {msg['seq']}) dropped: {why}; "
                        "started without it")
        return fb

    def _step(self, k: int, fb: Mapping | None) -> tuple[int, dict, dict, bool]:
        if self.resumed_from and self.counters["processed"] == 0:
            fb = self._check_seed(k, fb)
        inputs = self._merged(k, fb)
        buf = self.buf
        env = {"run": buf[self.primaries[0]][k].get("run")}
        self.state, out = self.core.step(self.state, inputs)
        out = dict(out)
        for p in self.primaries:
            buf[p].pop(k, None)
        cache = self.cache
        cache[k] = (out, env)
        while len(cache) > CACHE:
            cache.popitem(last=False)
        self.counters["processed"] += 1
        self.last = k
        return (k, out, env, False)

    def _advance(self) -> list:
        outs = []
        while True:
            if self.next is None:
                common = set.intersection(*(set(self.buf[p]) for p in self.primaries))
                if not common:
                    break
                self.start = self.next = min(common)
            k = self.next
            for p in self.primaries:
                if k not in self.buf[p]:
                    return outs         # sample k is not complete yet
            fb = None
            if self.feedback is not None:
                if k == self.start:
                    older = [s for s in self.fb if s < k]
                    fb = self.fb[max(older)] if older else None
                else:
                    fb = self.fb.get(k - 1)
                    if fb is None:
                        break
            outs.append(self._step(k, fb))
            self.next = k + 1
            for s in [s for s in self.fb if s < k - 1]:
                del self.fb[s]
        return outs

    def _step_newest(self, k: int) -> list:
        """Real time: step sample k (the newest complete one) with the latest feedback; drop older inputs."""
        if self.last is not None and k > self.last + 1:
            self.counters["lost"] += k - self.last - 1
        fb = self.latest_fb if self.feedback is not None else None
        res = self._step(k, fb)
        for p in self.primaries:
            b = self.buf[p]
            if b:
                for s in [s for s in b if s <= k]:
                    del b[s]
        return [res]

    def pending(self) -> dict:
        return {"next": self.next, "last": self.last, "buffered": {p: len(b) for p, b in self.buf.items()}}
