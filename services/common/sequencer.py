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
    and only for the run id the seed belongs to.

Real time (``realtime=True``)
    The newest complete sample is processed at once with the latest feedback; older incomplete ones are
    dropped and counted ``lost``; arrivals older than the last processed sample are counted ``late``.
    With ``hold`` set, a message is only buffered (the runner holds inputs that waited too long); the
    next message fed without ``hold`` that completes a sample steps it, and the held samples before it
    are dropped and counted ``lost``: a stage that fell behind skips to the latest inputs instead of
    working through stale ones.
"""
from __future__ import annotations

from collections import Counter, OrderedDict
from typing import Any, Callable, Mapping

from services.common.schema import ENVELOPE, payload_fields

MAX_BUFFER = 2000
CACHE = 64


class VehicleSequencer:
    def __init__(self, make_core: Callable[[], Any], primaries: tuple[str, ...], feedback: str | None = None,
                 realtime: bool = False, feedback_fields: tuple[str, ...] | None = None,
                 seed: dict[str, Mapping[str, Any]] | None = None, output: str | None = None):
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

    # -- input -----------------------------------------------------------------------------------
    def feed(self, topic: str, msg: Mapping[str, Any]) -> list[tuple[int, dict, dict, bool]]:
        """Feed one validated message; returns [(seq, outputs, source_envelope, republished)].

        The message is kept as it is, not copied: the caller hands it over and must not change it."""
        self.received[topic] += 1
        seq = int(msg["seq"])
        run = msg.get("run")
        if topic == self.feedback:
            if run is not None and self.run is not None and run != self.run:
                self.counters["stale"] += 1
                return []
            if self.latest_fb is None or seq >= int(self.latest_fb["seq"]):
                self.latest_fb = msg
            if seq in self.fb:          # a second mu for the same sample (e.g. during a swap):
                self.counters["duplicates"] += 1   # keep the first, as the simulator does
            else:
                self.fb[seq] = msg
            if self.realtime:
                # real time steps with latest_fb only; fb serves the duplicate count: keep the newest CACHE
                # (dropping the first inserted is O(1); min() over a full buffer cost ~25 us a message)
                while len(self.fb) > CACHE:
                    del self.fb[next(iter(self.fb))]
                return []
            self._prune(self.fb)
            return self._advance()
        if run is not None and run != self.run:
            if self.run is not None or self.last is not None:
                self.counters["resets"] += 1
            self._reset(run)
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
            self.buf[topic][seq] = msg
            self._prune(self.buf[topic])
            if self.hold:
                return []
            # not holding, every complete sample is stepped as soon as it completes: so when this one
            # completes sample seq, seq is the newest complete sample (the general search is not needed)
            if all(seq in self.buf[p] for p in self.primaries):
                return self._step_newest(seq)
            return []
        if self.next is not None and seq < self.next:
            self.counters["stale"] += 1
            return []
        self.buf[topic][seq] = msg
        self._prune(self.buf[topic])
        return self._advance()

    def _prune(self, d: dict):
        while len(d) > MAX_BUFFER:
            d.pop(min(d))

    def _merged(self, k: int, fb: Mapping | None) -> dict:
        inputs: dict[str, Any] = {}
        for p in self.primaries:
            inputs.update(self.buf[p][k])
        for e in ENVELOPE:
            inputs.pop(e, None)
        if fb is not None:
            if self.feedback_fields is None:
                inputs.update({f: v for f, v in payload_fields(fb).items() if f != "t"})
            else:
                inputs.update({f: fb[f] for f in self.feedback_fields if f in fb})
        return inputs

    def _step(self, k: int, fb: Mapping | None) -> tuple[int, dict, dict, bool]:
        inputs = self._merged(k, fb)
        env = {"run": self.buf[self.primaries[0]][k].get("run")}
        self.state, out = self.core.step(self.state, inputs)
        out = dict(out)
        for p in self.primaries:
            self.buf[p].pop(k, None)
        self.cache[k] = (out, env)
        while len(self.cache) > CACHE:
            self.cache.popitem(last=False)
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
            if not all(k in self.buf[p] for p in self.primaries):
                break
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
