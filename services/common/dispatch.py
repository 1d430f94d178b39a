"""How a stage's inputs reach its processing function: two strategies on one inbox.

:class:`CallbackDispatch` (the default): Zenoh's callbacks append the admitted sample to the inbox; the
first callback thread that finds no other one at work processes the inbox in arrival order, for at most
``CALLBACK_BUDGET_S``; over budget, the rest and the inputs of the next ``INLINE_OFF_S`` go to the main
thread (:meth:`Dispatch.pump`). So a core never runs concurrently with itself, no thread is woken per
message at a normal load, and no callback is kept from its subscriber for long.

:class:`PollDispatch` (``--poll-ms``): the subscribers are channels (real time: a ring that drops its
oldest; lockstep: a FIFO that blocks Zenoh when full) that the main thread drains every ``poll_s``, and
the outputs of a burst are put together (:class:`Outbox`).

Both: the suspects (see :mod:`.admission`) are checked by the main thread when the inbox is empty, at most
``SUSPECT_SHARE`` of the time; a housekeeping function (vehicle eviction) runs about once a second. The
inbox holds at most ``INBOX_BYTES`` (64 MiB) of inputs, each charged :func:`input_bytes` (its payload and
an upper bound of its decoded map): beyond, its oldest inputs are dropped and counted ``inbox_overflow``
(a flood of valid messages faster than the core steps cannot grow the process; in real time an input that
waited that long would be shed anyway, in lockstep the source re-sends).
"""
from __future__ import annotations

import threading
import time
from collections import Counter, deque
from contextlib import contextmanager
from typing import Callable, Iterator

from services.common import schema
from .admission import Admission
from .sequencer import MAX_BUFFER, MIN_BUFFER
from .transport import Transport

CALLBACK_BUDGET_S = 0.005   # a callback thread processes the inbox this long at most, then hands it over
INLINE_OFF_S = 1.0          # ... and for this long after, every input goes to the main thread
POLL_CAPACITY = 200_000     # poll mode: samples each subscriber's channel holds (~10 s of a 200-vehicle fleet)
POLL_FLUSH = 64             # poll mode: the outputs of a burst are put together, at most this many at a time
INBOX_BYTES = 64 * 2**20    # memory the inputs waiting in the inbox take at most (estimated: input_bytes)
ENTRY_BYTES = 120           # a decoded message's map entry at most: key str (~60 B), float (24 B), slot (~40 B)
FLEET_BUFFER_BYTES = 512 * 2**20   # a fleet stage's sequencers buffer this much at most (worst-case messages)
SUSPECT_BUDGET_S = 0.005    # the main thread checks suspects this long at a time, then looks at the inbox again
SUSPECT_SHARE = 0.25        # ... and spends at most this share of the time on them (the valid samples come first)


class Outbox:
    """The outputs of a stage: put at once, or queued and put together (:meth:`flush`).

    Puts spread over a burst each find Zenoh's transmit queue empty and leave one by one (one write, and
    one wake-up of every receiver, per message); put together they share batches: ~10x less CPU per put
    and ~5x less per receipt (bench/put_batching.py). Poll mode always queues (``batch``); callback mode
    queues during a backlog only (:meth:`hold` / :meth:`release`).

    Parameters
    ----------
    counted : callable
        ``counted(Counter)``: outputs put by a flush, by vehicle id.
    error : callable
        ``error(vid, text)``: a failed put (counted; the stage keeps running).
    batch : bool
        Queue always (poll mode).
    """

    def __init__(self, counted: Callable[[Counter], None], error: Callable[[str, str], None], batch: bool):
        self.counted, self.error = counted, error
        self._box: list | None = [] if batch else None     # None: put at once

    def put(self, vid: str, pub, data: bytes) -> bool:
        """Put ``data`` on ``pub`` now (True: the caller counts it) or queue it for the next flush (False)."""
        box = self._box
        if box is None:
            pub.put(data)
            return True
        box.append((vid, pub, data))
        return False

    def flush_if_full(self) -> None:
        """Flush once ``POLL_FLUSH`` outputs wait: the first outputs of a long burst do not wait for its end."""
        if self._box is not None and len(self._box) >= POLL_FLUSH:
            self.flush()

    def flush(self) -> None:
        """Put the queued outputs, back to back, in order; count them."""
        box = self._box
        if not box:
            return
        self._box = []
        n = Counter()
        for vid, pub, data in box:
            try:
                pub.put(data)
                n[vid] += 1
            except Exception as e:  # noqa: BLE001 - a failed put is counted, the stage keeps running
                self.error(vid, f"cannot put output: {type(e).__name__}: {e}")
        self.counted(n)

    def hold(self) -> bool:
        """Queue from now on (a backlog); False if already queuing."""
        if self._box is not None:
            return False
        self._box = []
        return True

    def release(self) -> None:
        """Flush, and put at once from now on."""
        self.flush()
        self._box = None


def input_bytes(item) -> int:
    """What an inbox item ``(topic, key, payload, t_in, message)`` takes at most in memory: its payload, as
    much again for the decoded values (no value takes more than its bytes on the wire: the strings) and
    ``ENTRY_BYTES`` per entry of its decoded map (measured with tracemalloc: 0.55-0.89 of this charge, from a
    plain state message of 511 B to one of 8 KB with 32 extra fields and long envelope strings)."""
    return 2 * len(item[2]) + ENTRY_BYTES * len(item[4])


def message_bytes_max(topic: str) -> int:
    """What one decoded message of ``topic`` takes in memory at most: its largest payload (no decoded value
    takes more than its bytes on the wire) and ``ENTRY_BYTES`` per map entry, at most its topic's fields,
    the envelope's and ``schema.MAX_EXTRA_FIELDS`` (the charge of :func:`input_bytes` without the payload
    itself, which a sequencer does not keep).

    Parameters
    ----------
    topic : str

    Returns
    -------
    int
        Bytes.
    """
    entries = len(schema.FIELDS.get(topic, ())) + len(schema.ENVELOPE) + schema.MAX_EXTRA_FIELDS
    return schema.max_payload(topic) + ENTRY_BYTES * entries


def sequencer_buffer(topics, max_vehicles: int) -> int:
    """Messages a vehicle's sequencer buffers per topic (:class:`VehicleSequencer`'s ``max_buffer``).

    A stage of one vehicle keeps ``sequencer.MAX_BUFFER``; a fleet stage gives each of its ``max_vehicles``
    the share of ``FLEET_BUFFER_BYTES`` that its topics' largest messages allow, counted twice (a vehicle
    whose run was displaced keeps the old run's buffers aside for ``sequencer.QUIET_S``), and at least
    ``sequencer.MIN_BUFFER``. So a fleet stage's sequencers hold at most ``FLEET_BUFFER_BYTES`` under any
    flood, or ``MIN_BUFFER`` messages per vehicle and topic where the share is smaller (state_ckf: beyond
    ~4,300 vehicles).

    Parameters
    ----------
    topics : sequence of str
        The topics a sequencer buffers (the primaries and the feedback).
    max_vehicles : int
        Vehicles the stage serves at most (1: a fixed vehicle id).

    Returns
    -------
    int
    """
    if max_vehicles <= 1:
        return MAX_BUFFER
    worst = 2 * max_vehicles * sum(message_bytes_max(t) for t in topics)
    return max(MIN_BUFFER, min(MAX_BUFFER, FLEET_BUFFER_BYTES // worst))


class Dispatch:
    """The inbox, processed in arrival order by one thread at a time; what both strategies share.

    Parameters
    ----------
    process : callable
        ``process(topic, key, payload, t_in, msg)``: one admitted input (the stage's processing function).
    admission : Admission
        Admits what the subscribers receive; holds the suspects.
    outbox : Outbox
    error : callable
        ``error(text)``: processing raised (the stage keeps running).

    Attributes
    ----------
    ready : bool
        Inputs are processed (set once the stage has started; they are queued before).
    """

    def __init__(self, process: Callable[..., None], admission: Admission, outbox: Outbox,
                 error: Callable[[str], None]):
        self.process, self.admission, self.outbox, self.error = process, admission, outbox, error
        self.ready = False
        self._inbox: deque = deque()
        self._inbox_bytes = 0            # input_bytes of the inbox's items (bounded by INBOX_BYTES)
        self._inbox_lock = threading.Lock()
        self._work = threading.Lock()
        self._wake = threading.Event()   # set by a callback that hands the rest of the inbox to the main thread
        self._inline_off_until = 0.0     # monotonic time until which callbacks do not process (see pump)

    @property
    def queued(self) -> int:
        """Inputs waiting in the inbox."""
        return len(self._inbox)

    @property
    def queued_bytes(self) -> int:
        """:func:`input_bytes` of the inputs waiting in the inbox (at most ``INBOX_BYTES``)."""
        return self._inbox_bytes

    def queue(self, item) -> None:
        """Append an admitted input to the inbox; while its inputs take more than ``INBOX_BYTES``
        (:func:`input_bytes`), its oldest are dropped, counted ``inbox_overflow`` (per process; downstream
        they are ``lost``). Any thread."""
        with self._inbox_lock:
            inbox = self._inbox
            inbox.append(item)
            self._inbox_bytes += input_bytes(item)
            while self._inbox_bytes > INBOX_BYTES and len(inbox) > 1:
                old = inbox.popleft()
                self._inbox_bytes -= input_bytes(old)
                self.admission.stats.process["inbox_overflow"] += 1

    def _next(self):
        """The oldest input of the inbox, or None."""
        with self._inbox_lock:
            if not self._inbox:
                return None
            item = self._inbox.popleft()
            self._inbox_bytes -= input_bytes(item)
            return item

    @property
    def inline(self) -> bool:
        """Callbacks process inputs themselves (False for ``INLINE_OFF_S`` after one went over budget)."""
        return time.monotonic() >= self._inline_off_until

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a callback to hand the inbox to the main thread; whether one did."""
        if self._wake.wait(timeout):
            self._wake.clear()
            return True
        return False

    @contextmanager
    def exclusive(self, timeout: float) -> Iterator[bool]:
        """Keep processing out for the block (waiting up to ``timeout`` s for the thread at work); yields
        whether it got the inbox (the block runs either way)."""
        got = self._work.acquire(timeout=timeout)
        try:
            yield got
        finally:
            if got:
                self._work.release()

    def pump(self, budget: float | None = None) -> None:
        """Process the inbox, in the thread that calls this when no other thread is at work.

        zenoh-python runs each subscriber's callback in its own Python thread. A callback appends its
        sample to the inbox and calls this. If no other thread is processing, it processes the inbox (in
        arrival order) itself, for at most ``budget`` seconds; once over budget, what is left and all inputs
        of the next ``INLINE_OFF_S`` go to the stage's main thread (woken: :meth:`wait`), and the callbacks
        only append. If another thread is processing, it returns at once and that thread takes the sample too.

        So a core never runs concurrently with itself; at a normal load no thread is woken per message
        (handing every sample to one thread cost ~0.05 ms of CPU per message and ~0.1 ms of latency per
        hop: bench/README.md); and no callback thread is kept long from its subscriber: a stalled callback
        stalls Zenoh behind it, and beyond a few hundred ms samples are lost (bench/callback_stall.py).
        ``budget=None`` (the main thread) drains all. Checking the inbox again after releasing the lock
        closes the race with a sample appended just before.

        Parameters
        ----------
        budget : float, optional
            Seconds (a callback thread); None: drain the inbox (the main thread).
        """
        inbox = self._inbox
        if budget is not None and time.monotonic() < self._inline_off_until:
            self._wake.set()                # the stage is slow just now: the main thread does the work
            return
        while self.ready and inbox and self._work.acquire(blocking=False):
            over = False
            # a backlog (callback mode): its outputs are put together at its end, as in poll mode
            backlog = len(inbox) > 1 and self.outbox.hold()
            try:
                t0 = time.monotonic()
                while self.ready:
                    item = self._next()
                    if item is None:
                        break
                    self.process(*item)
                    if budget is not None and time.monotonic() - t0 > budget:
                        over = True
                        break
            except Exception as e:  # noqa: BLE001 - never raise into Zenoh; the stage keeps running
                self.error(f"runner error: {type(e).__name__}: {e}")
            finally:
                if backlog:
                    self.outbox.release()
                self._work.release()
            if over:
                # over budget (a long backlog, or one slow step): the rest, and every input for the next
                # INLINE_OFF_S, goes to the main thread; the callbacks only append, so Zenoh's channels are
                # emptied at once and a backlog builds up in the inbox, where its age is seen.
                self._inline_off_until = time.monotonic() + INLINE_OFF_S
                self._wake.set()
                return

    def receive(self, topic: str, sample, cap: int | None = None) -> None:
        """Admit one received sample (:meth:`.admission.Admission.receive`): into the inbox, or the suspects,
        or rejected. What a subscriber does with each sample before :meth:`pump`.

        Parameters
        ----------
        topic : str
        sample
            Has ``key_expr`` and ``payload`` (``len``, ``to_bytes()``).
        cap : int, optional
            ``schema.MAX_PAYLOAD`` of the topic (looked up if not given).
        """
        if cap is None:
            cap = schema.max_payload(topic)
        item = self.admission.receive(topic, cap, sample)
        if item is not None:
            self.queue(item)

    def check_suspects(self, budget: float) -> None:
        """The full check of the suspects for about ``budget`` s; the valid ones join the inbox."""
        self.admission.check_suspects(budget, self.queue)


class CallbackDispatch(Dispatch):
    """Inputs processed in Zenoh's callback threads, within a budget (see :meth:`Dispatch.pump`)."""

    def subscribe(self, transport: Transport, topic: str, key: str):
        """Subscribe ``key`` (topic ``topic``) with a callback that admits and pumps.

        Returns
        -------
        object
            The subscriber (``undeclare()``).
        """
        cap = schema.max_payload(topic)
        receive, pump = self.receive, self.pump

        def cb(sample) -> None:
            # reject here, before queuing: garbage never waits in the inbox in front of valid samples
            receive(topic, sample, cap)
            pump(CALLBACK_BUDGET_S)
        return transport.subscribe(key, cb)

    def serve(self, stop: threading.Event, every_second: Callable[[float], None]) -> None:
        """The main thread until ``stop``: what the callbacks hand over, the suspects, ``every_second(now)``."""
        next_evict = time.monotonic() + 1.0
        suspects_due = 0.0
        while not stop.is_set():
            wait = 0.1
            if self.admission.suspects:
                wait = min(wait, max(0.0, suspects_due - time.monotonic()))
            self.wait(wait)                  # a callback handed the rest of the inbox over
            self.pump()                      # (and a safety net every 0.1 s)
            if self.admission.suspects and time.monotonic() >= suspects_due:
                t0 = time.monotonic()
                self.check_suspects(SUSPECT_BUDGET_S)
                suspects_due = t0 + (time.monotonic() - t0) / SUSPECT_SHARE
                self.pump()
            if time.monotonic() >= next_evict:
                every_second(time.monotonic())
                next_evict = time.monotonic() + 1.0


class PollDispatch(Dispatch):
    """Poll mode (``poll_s`` > 0): every ``poll_s`` the main thread drains each subscriber's channel and
    processes what came, in one burst (:meth:`burst`). No Python code runs per message in Zenoh's threads
    and the outputs leave in bursts that Zenoh batches, which cuts the CPU per message by a quarter to a
    third (bench/message_floor.py --poll-ms) at the price of up to ``poll_s`` of latency per stage. The age
    of an input (``BEHIND_S``/``SKIP_S``) counts from the drain, not from its arrival.

    Parameters
    ----------
    process, admission, outbox, error
        As :class:`Dispatch`.
    poll_s : float
        The period, seconds.
    ring : bool
        Real time: ring channels that drop their oldest when full (they would be shed anyway, and the
        sequencer counts them lost); else FIFOs that block Zenoh when full (back-pressure).
    """

    def __init__(self, process, admission, outbox, error, poll_s: float, ring: bool):
        super().__init__(process, admission, outbox, error)
        self.poll_s, self.ring = poll_s, ring
        self._channels: list = []

    def subscribe(self, transport: Transport, topic: str, key: str):
        """Subscribe ``key`` (topic ``topic``) into a channel of ``POLL_CAPACITY`` samples, drained by
        :meth:`burst`.

        Returns
        -------
        object
            The subscriber (``undeclare()``).
        """
        sub = transport.subscribe_channel(key, POLL_CAPACITY, self.ring)
        self._channels.append((topic, schema.max_payload(topic), sub))
        return sub

    def burst(self) -> None:
        """Drain the channels, process what came, check suspects (at most ``SUSPECT_SHARE`` of the period),
        put the outputs."""
        for topic, cap, sub in self._channels:
            while (sample := sub.try_recv()) is not None:
                self.receive(topic, sample, cap)
        self.pump()
        if self.admission.suspects:
            self.check_suspects(min(SUSPECT_BUDGET_S, self.poll_s * SUSPECT_SHARE))
            self.pump()
        self.outbox.flush()

    def serve(self, stop: threading.Event, every_second: Callable[[float], None]) -> None:
        """The main thread until ``stop``: a :meth:`burst` every ``poll_s``, ``every_second(now)``."""
        due = time.monotonic()
        next_evict = due + 1.0
        while True:
            due += self.poll_s
            if stop.wait(max(0.0, due - time.monotonic())):
                return
            due = max(due, time.monotonic() - self.poll_s)     # a burst longer than the period: no catch-up
            self.burst()
            if time.monotonic() >= next_evict:
                every_second(time.monotonic())
                next_evict = time.monotonic() + 1.0
