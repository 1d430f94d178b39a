"""services/common/runner.py without Zenoh (a FakeTransport): the inbox is processed by one thread at a
time, in arrival order, nothing is left behind, a callback thread hands a long backlog to the main thread,
real time sheds inputs older than SKIP_S, rejections are counted and reported, a fleet stage caps and
evicts vehicles. Driven through the constructor, the transport and the public methods only."""
import threading
import time

import msgpack

from services.common.runner import POLL_FLUSH, REPORT_RATE, SKIP_S, StageRunner, StageSpec, pack_stats
from services.common.transport import FakeSample, FakeTransport

KEY = "vdse/ego/state"


class _GuardedCore:
    """Fails the test if two threads step it at once; slow enough that the callers overlap. Calls
    ``shared["on_step"](t)`` (if set) inside each step."""

    def __init__(self, shared):
        self.shared = shared

    def initial_state(self, from_outputs=None):
        return 0

    def step(self, state, inputs):
        with self.shared["lock"]:
            self.shared["inside"] += 1
            self.shared["max_inside"] = max(self.shared["max_inside"], self.shared["inside"])
        if self.shared.get("on_step"):
            self.shared["on_step"](inputs["t"])
        time.sleep(0.0002)
        with self.shared["lock"]:
            self.shared["inside"] -= 1
            self.shared["order"].append(inputs["t"])
        return state + 1, {"t": inputs["t"], **{f"mu_{w}": 0.5 for w in ("fl", "fr", "rl", "rr")},
                           **{f"mu_valid_{w}": 1.0 for w in ("fl", "fr", "rl", "rr")}}


def _runner(realtime=False, poll_s=0.0, bus=None, started=False):
    shared = {"lock": threading.Lock(), "inside": 0, "max_inside": 0, "order": []}
    spec = StageSpec("mu_sp", "mu_sp:test", ("state",), "mu", lambda vid: _GuardedCore(shared))
    bus = bus or FakeTransport()
    r = StageRunner(spec, "ego", realtime=realtime, log=lambda s: None, poll_s=poll_s, transport=bus)
    if started:
        r.start()                   # subscribed, seeds fetched, warmed up (one step), processing
        shared["order"].clear()
    return r, shared, bus


def _state(seq):
    msg = {"seq": seq, "schema": 1, "stage": "state_ckf", "run": "r", "t": seq * 0.01, "vx": 10.0, "vy": 0.0,
           "yaw_rate": 0.0, "beta": 0.0, "cov": [0.0] * 9}
    for w in ("fl", "fr", "rl", "rr"):
        msg.update({f"fx_{w}": 0.0, f"fy_{w}": 0.0, f"fz_{w}": 4000.0, f"slip_{w}": 0.0, f"alpha_{w}": 0.0})
    return msgpack.packb(msg)


def _sample(seq, key=KEY):
    return FakeSample(key, _state(seq))


def _seqs(bus):
    return [msgpack.unpackb(p)["seq"] for _, p in bus.outputs]


def test_callbacks_of_four_threads_step_one_at_a_time_in_order_and_lose_nothing():
    r, shared, bus = _runner(started=True)
    n_threads, per = 4, 150
    samples = [_sample(k) for k in range(n_threads * per)]
    next_seq = iter(range(len(samples)))
    take = threading.Lock()

    def callback_thread():
        for _ in range(per):
            with take:                          # arrival order = seq order, as one subscriber in lockstep
                r.dispatch.receive("state", samples[next(next_seq)])
            r.dispatch.pump()

    threads = [threading.Thread(target=callback_thread) for _ in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    r.dispatch.pump()
    assert r.dispatch.queued == 0
    assert shared["max_inside"] == 1
    assert len(bus.outputs) == n_threads * per == r.stats("ego")["published"]
    assert _seqs(bus) == list(range(n_threads * per))
    assert shared["order"] == sorted(shared["order"])
    r.close()


class _EarlyBus(FakeTransport):
    """Delivers a sample while the stage starts (at its seed query: subscribed, not processing yet)."""

    def get(self, key, timeout):
        if not self.gets:
            self.deliver(KEY, _state(0))       # through the stage's subscriber callback
            self.outputs_then = len(self.outputs)
        return super().get(key, timeout)


def test_nothing_is_processed_before_the_runner_is_ready():
    bus = _EarlyBus()
    r, shared, _ = _runner(bus=bus, started=True)
    assert bus.outputs_then == 0 and not bus.outputs and r.dispatch.queued == 1
    r.dispatch.pump(0.005)                                      # the next callback, once started
    assert r.dispatch.queued == 0 and _seqs(bus) == [0]
    r.close()
    assert not bus.subscribers and not bus.tokens and not bus.queryables and not bus.publishers


def test_a_callback_hands_a_long_backlog_to_the_main_thread():
    """With a budget, the callback thread stops after it and wakes the main thread for the rest."""
    r, shared, bus = _runner(started=True)
    for k in range(40):                      # 40 steps of >= 0.2 ms: more than a 1 ms budget
        r.dispatch.receive("state", _sample(k))
    r.dispatch.pump(0.001)
    done = len(bus.outputs)
    assert 1 <= done < 40 and r.dispatch.queued == 40 - done and r.dispatch.wait(0)
    assert not r.dispatch.wait(0)            # (waiting clears the wake-up)
    r.dispatch.receive("state", _sample(40))
    r.dispatch.pump(0.001)                   # for INLINE_OFF_S after, a callback only appends and wakes
    assert len(bus.outputs) == done and r.dispatch.wait(0) and not r.dispatch.inline
    r.dispatch.pump()                        # what the main thread does when woken
    assert _seqs(bus) == list(range(41))
    r.close()


def test_one_slow_step_sends_the_next_inputs_to_the_main_thread():
    """A core step longer than the budget (a single-topic stage has no backlog in the inbox to show it)
    also switches the callbacks to append-only, so Zenoh's per-subscriber channel cannot fill up."""
    r, shared, bus = _runner(started=True)
    assert r.dispatch.inline
    r.dispatch.receive("state", _sample(0))
    r.dispatch.pump(0.0001)                  # a step of >= 0.2 ms is over this budget
    assert len(bus.outputs) == 1 and not r.dispatch.inline
    r.dispatch.receive("state", _sample(1))
    r.dispatch.pump(0.0001)
    assert len(bus.outputs) == 1 and r.dispatch.queued == 1
    r.close()


def test_a_subscriber_callback_processes_in_its_own_thread_at_a_normal_load():
    r, shared, bus = _runner(started=True)
    assert list(bus.subscribers) == [KEY]
    for k in range(3):
        bus.deliver(KEY, _state(k))          # Zenoh's callback: admitted and processed at once
        assert _seqs(bus) == list(range(k + 1)) and r.dispatch.queued == 0
    r.close()


def test_serve_processes_what_a_slow_callback_hands_over_and_undeclares_everything_at_stop():
    r, shared, bus = _runner()
    shared["on_step"] = lambda t: time.sleep(0.02) if t == 0.0 else None     # one step over the 5 ms budget
    stop = threading.Event()
    main = threading.Thread(target=r.serve, args=(stop,))
    main.start()
    try:
        deadline = time.monotonic() + 10
        while not r.dispatch.ready and time.monotonic() < deadline:
            time.sleep(0.01)
        for k in range(20):
            bus.deliver(KEY, _state(k))     # after seq 0, the callbacks only queue: the main thread steps
        assert not r.dispatch.inline                 # (the outputs below are the main thread's)
        deadline = time.monotonic() + 10
        while len(bus.outputs) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _seqs(bus) == list(range(20)) and shared["max_inside"] == 1
    finally:
        stop.set()
        main.join(10)
    assert not main.is_alive()
    assert not bus.subscribers and not bus.tokens and not bus.queryables and not bus.publishers


def test_warm_up_steps_one_core_on_a_synthetic_sample_and_survives_a_core_that_rejects_it():
    r, shared, bus = _runner()
    r.start()
    assert len(shared["order"]) == 1 and not bus.outputs and not r.vehicles
    r.close()

    class Picky:
        def initial_state(self, from_outputs=None):
            return 0

        def step(self, state, inputs):
            raise ValueError("no such car")
    logs = []
    r2 = StageRunner(StageSpec("mu_sp", "x", ("state",), "mu", lambda vid: Picky()), log=logs.append,
                     transport=FakeTransport())
    r2.start()
    assert any("warm-up step: ValueError" in line for line in logs)
    r2.close()


def test_the_liveliness_token_is_declared_only_once_the_warm_up_is_done_and_inputs_are_processed():
    """A source waiting for the token (--wait-for) must not start into a warm-up that can take ~24 s."""
    r, shared, bus = _runner()
    seen = {}
    shared["on_step"] = lambda t: seen.setdefault("tokens_at_warm_up", dict(bus.tokens))
    r.start()
    assert seen["tokens_at_warm_up"] == {}                  # the warm-up step ran with no token yet
    assert list(bus.tokens) == ["vdse/ego/alive/mu_sp"] and r.dispatch.ready
    r.close()


def test_the_inbox_is_bounded_in_memory_and_drops_its_oldest_inputs_counted():
    """A flood of valid inputs faster than the core steps (here: not processing at all) cannot grow the
    process: the inbox keeps at most INBOX_BYTES of them (charged input_bytes, which the real memory stays
    below: measured with tracemalloc), drops its oldest, counts them ``inbox_overflow``, and then steps the
    newest in order."""
    import tracemalloc

    from services.common.dispatch import INBOX_BYTES
    r, shared, bus = _runner(started=True, realtime=False)
    r.dispatch.ready = False                       # nothing is processed: everything waits in the inbox

    def padded(seq):                               # valid, near the 8 KB cap of the topic: long envelope strings
        m = msgpack.unpackb(_state(seq))
        m.update(run="r" * 3000, impl="i" * 3000, src="s" * 1500)
        return msgpack.packb(m)
    payloads = [padded(k) for k in range(12000)]   # ~94 MiB of payload
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for p in payloads:
            bus.deliver(KEY, p)
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    n = r.dispatch.queued
    assert 0 < n < len(payloads) and r.dispatch.queued_bytes <= INBOX_BYTES
    assert held <= INBOX_BYTES, held
    assert r.counts.process["inbox_overflow"] == len(payloads) - n
    assert msgpack.unpackb(next(iter(bus.query("vdse/ego/stats/mu_sp")))[1])["process"]["inbox_overflow"] == \
        len(payloads) - n
    r.dispatch.ready = True
    r.dispatch.pump()
    assert shared["order"] == [k * 0.01 for k in range(len(payloads) - n, len(payloads))]
    r.close()


def test_a_fleet_stage_buffers_at_most_its_share_of_the_fleet_budget_per_vehicle():
    """A fleet stage's sequencers hold at most FLEET_BUFFER_BYTES under a flood of valid, in-window, padded
    messages that never complete a sample: each vehicle buffers ``sequencer_buffer`` messages per topic
    (its share at the topic's largest message; lockstep keeps the seqs nearest the expected one), and a
    decoded message of the largest kind takes less than ``message_bytes_max`` (measured with tracemalloc),
    so the bound is the count times that. One vehicle keeps MAX_BUFFER."""
    import tracemalloc

    from services.common import schema
    from services.common.dispatch import FLEET_BUFFER_BYTES, message_bytes_max, sequencer_buffer
    from services.common.sequencer import MAX_BUFFER
    shared = {"lock": threading.Lock(), "inside": 0, "max_inside": 0, "order": []}
    spec = StageSpec("mu_sp", "mu_sp:test", ("state",), "mu", lambda vid: _GuardedCore(shared))
    bus = FakeTransport()
    r = StageRunner(spec, "*", realtime=False, log=lambda s: None, transport=bus, max_vehicles=1000)
    share = sequencer_buffer(("state",), 1000)
    assert r.max_buffer == share and 2 <= share < MAX_BUFFER
    assert 2 * 1000 * share * message_bytes_max("state") <= FLEET_BUFFER_BYTES
    one = StageRunner(spec, "ego", realtime=False, log=lambda s: None, transport=FakeTransport())
    assert one.max_buffer == MAX_BUFFER

    def padded(seq, vid):          # valid, at the topic's cap: 32 extra fields and long envelope strings
        m = msgpack.unpackb(_state(seq))
        m.update({f"x{j:02d}": float(j) for j in range(schema.MAX_EXTRA_FIELDS)})
        m.update(run="r", impl="i" * 3600, src="s" * 3600)
        return msgpack.packb(m)
    assert schema.max_payload("state") - 200 < len(padded(0, "v")) <= schema.max_payload("state")
    vids = [f"v{j}" for j in range(30)]
    for vid in vids:
        r.feed("state", f"vdse/{vid}/state", padded(0, vid))          # the start: stepped
        for k in range(2, 200):                                       # seq 1 never comes: all buffered
            assert r.feed("state", f"vdse/{vid}/state", padded(k, vid)) == vid
    for vid in vids:
        p = r.vehicles[vid].pending()
        assert p["next"] == 1 and p["buffered"]["state"] == share, p
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        held = [schema.decode("state", padded(k, "v")) for k in range(200)]
        per_message = (tracemalloc.get_traced_memory()[0] - before) / len(held)
    finally:
        tracemalloc.stop()
    assert per_message <= message_bytes_max("state"), (per_message, message_bytes_max("state"))
    print(f"decoded padded state message: {per_message:.0f} B, charged {message_bytes_max('state')} B")
    r.close()
    one.close()


def test_realtime_input_older_than_skip_is_shed_then_the_fresh_one_steps():
    r, shared, bus = _runner(realtime=True)
    now = time.monotonic()
    r.feed("state", KEY, _state(0), received=now)
    for k in range(1, 6):                     # waited SKIP_S + 1 s: buffered, not stepped
        r.feed("state", KEY, _state(k), received=now - SKIP_S - 1.0)
    assert _seqs(bus) == [0]
    r.feed("state", KEY, _state(6), received=time.monotonic())
    assert _seqs(bus) == [0, 6]
    c = r.stats("ego")["counters"]
    assert c["lost"] == 5 and c["behind"] == 5


def test_poll_mode_puts_a_bursts_outputs_together_in_order_and_counts_them():
    """Poll mode queues the outputs of a burst and puts them back to back (they share Zenoh's batches);
    a long burst is put every POLL_FLUSH outputs, so its first outputs do not wait for its end."""
    r, shared, bus = _runner(realtime=True, poll_s=0.005, started=True)
    (channel,) = bus.subscribers.values()
    assert channel.ring and channel.capacity >= 100_000        # real time: a ring channel
    n = POLL_FLUSH + 10
    for k in range(n):
        bus.deliver(KEY, _state(k))                            # queued in the channel, nothing processed
    assert not bus.outputs
    seen = []
    shared["on_step"] = lambda t: seen.append(len(bus.outputs))    # outputs put so far, at each step
    r.dispatch.burst()
    assert seen == [0] * POLL_FLUSH + [POLL_FLUSH] * 10      # the first POLL_FLUSH put together, mid-burst
    assert _seqs(bus) == list(range(n))                       # ... the rest at the burst's end, in order
    assert r.stats("ego")["published"] == n
    r.dispatch.burst()                                        # nothing came: no put, no count
    assert r.stats("ego")["published"] == n and len(bus.outputs) == n
    r.close()


def test_a_callback_backlog_is_put_together_at_its_end_a_lone_input_at_once():
    r, shared, bus = _runner(realtime=True, started=True)
    seen = []
    arrive = {0: 1, 5: 6}                  # while seq k is stepped, seq arrive[k] arrives

    def on_step(t):
        seen.append(len(bus.outputs))      # outputs put so far, at each step
        k = round(t * 100)
        if k in arrive:
            r.dispatch.receive("state", _sample(arrive.pop(k)))
    shared["on_step"] = on_step
    r.dispatch.receive("state", _sample(0))
    r.dispatch.pump(1.0)                   # a lone input: its output leaves before the next step
    assert seen == [0, 1] and _seqs(bus) == [0, 1]
    for k in (2, 3, 4):                    # a backlog of three
        r.dispatch.receive("state", _sample(k))
    r.dispatch.pump(1.0)
    assert seen == [0, 1, 2, 2, 2]         # nothing put while the backlog was processed ...
    assert _seqs(bus) == [0, 1, 2, 3, 4]   # ... then all of it, in order
    r.dispatch.receive("state", _sample(5))
    r.dispatch.pump(1.0)                   # lone again after the backlog: put at once
    assert seen[5:] == [5, 6] and _seqs(bus) == list(range(7)) and r.stats("ego")["published"] == 7
    r.close()


def _fleet(max_vehicles=3, idle=10.0):
    shared = {"lock": threading.Lock(), "inside": 0, "max_inside": 0, "order": []}
    spec = StageSpec("mu_sp", "mu_sp:test", ("state",), "mu", lambda vid: _GuardedCore(shared))
    logs = []
    bus = FakeTransport()
    r = StageRunner(spec, "*", log=logs.append, max_vehicles=max_vehicles, vehicle_idle_s=idle, transport=bus)
    return r, logs, bus


def test_rejections_are_counted_before_queuing_and_reported_rate_limited():
    r, logs, bus = _fleet()
    bad = msgpack.packb({"seq": 0, "t": 0.0})                  # no schema, no stage
    for _ in range(100):
        r.dispatch.receive("state", FakeSample("vdse/probe/state", bad))
    assert r.dispatch.queued == 0 and r.admission.suspects == 100     # not in the inbox: held for the full check
    r.dispatch.check_suspects(5.0)
    assert r.dispatch.queued == 0 and r.admission.suspects == 0
    assert r.stats("probe")["rejected"] == {"missing_field": 100}
    r.dispatch.receive("state", FakeSample("vdse/probe/state", b"\x00" * 9000))   # over MAX_PAYLOAD
    assert r.admission.suspects == 0 and r.stats("probe")["rejected"]["too_large"] == 1   # rejected at once
    text = "vdse/probe/state: missing field 'schema' (see docs/pipeline.md)"
    assert logs.count(text) == 1                               # one report per key and reason per second
    (key, d), big = [(k, msgpack.unpackb(p)) for k, p in bus.puts[:2]]
    assert key == "vdse/probe/diagnostics/mu_sp" and d["text"] == text and d["field"] == "schema"
    assert d["reason"] == "missing_field" and d["key"] == "vdse/probe/state" and d["count"] == 1
    assert big[1]["reason"] == "too_large"
    assert r.feed("state", "vdse/probe/state", bad) is None   # the full check of a hand-fed message too
    for k in range(50):                                        # 50 keys at once: at most REPORT_RATE reports
        r.feed("state", f"vdse/p{k}/state", bad)
    assert len(bus.puts) == REPORT_RATE
    assert not bus.outputs


def test_fleet_mode_caps_vehicles_refuses_new_ids_and_evicts_idle_ones():
    r, logs, bus = _fleet(max_vehicles=3, idle=10.0)
    for v in ("a", "b", "c", "d", "e"):
        r.feed("state", f"vdse/{v}/state", _state(0))
    s = r.summary()
    assert s["ids"] == ["a", "b", "c"] and s["process"]["refused_vehicles"] == 2
    assert sorted(bus.tokens) == [f"vdse/{v}/alive/mu_sp" for v in "abc"]
    assert sorted(bus.publishers) == [f"vdse/{v}/mu" for v in "abc"]
    now = time.monotonic()
    r.feed("state", "vdse/b/state", _state(1))                 # b and c active after now, a not
    r.feed("state", "vdse/c/state", _state(1))
    r.evict_idle(now + 10.0)                                   # a idle for 10 s
    assert r.summary()["ids"] == ["b", "c"] and r.summary()["process"]["evicted"] == 1
    assert not any(v == "a" for v, _ in r.cache.latest)
    assert "vdse/a/alive/mu_sp" not in bus.tokens and "vdse/a/mu" not in bus.publishers
    assert r.stats("a")["published"] == 0                      # its counters are gone too
    assert r.feed("state", "vdse/d/state", _state(0)) == "d"   # room again
    s = r.summary()
    assert s["ids"] == ["b", "c", "d"] and s["process"]["refused_vehicles"] == 2


def test_the_stats_queryable_answers_summary_ranges_and_pages():
    r, logs, bus = _fleet(max_vehicles=10)
    r.start()
    for v in ("a", "b", "c", "d", "e"):
        r.feed("state", f"vdse/{v}/state", _state(0))

    def ask(key, params=None):
        return [(k, msgpack.unpackb(p)) for k, p in bus.query(key, params)]
    (k, s), = ask("vdse/*/stats/mu_sp", {"summary": ""})
    assert k == "vdse/*/stats/mu_sp" and s["ids"] == list("abcde") and s["published"] == 5
    assert [m["vehicle"] for _, m in ask("vdse/*/stats/mu_sp")] == list("abcde")
    assert [m["vehicle"] for _, m in ask("vdse/*/stats/mu_sp", {"from": "b", "to": "d"})] == ["b", "c", "d"]
    assert [m["vehicle"] for _, m in ask("vdse/*/stats/mu_sp", {"offset": "1", "limit": "2"})] == ["b", "c"]
    (k, m), = ask("vdse/c/stats/mu_sp")
    assert k == "vdse/c/stats/mu_sp" and m["processed"] == 1 and m["process"]["vehicles"] == 5
    assert [k for k, _ in ask("vdse/*/mu")] == [f"vdse/{v}/mu" for v in "abcde"]     # the last values
    r.close()


def test_a_restarted_stage_resumes_from_its_last_output_on_the_bus():
    r, shared, bus = _runner()
    r.feed("state", KEY, _state(7))
    (key, out), = bus.outputs
    r2, _, bus2 = _runner(bus=FakeTransport(replies={"vdse/ego/mu": [out]}))
    r2.start()
    assert bus2.gets[0] == "vdse/ego/mu"
    assert r2.seeds["ego"]["mu"]["seq"] == 7
    r2.feed("state", KEY, _state(8))
    assert r2.stats("ego")["resumed_from"] == {"mu": 7}
    r2.close()


def test_stats_of_a_vehicle_with_a_huge_seq_still_encode():
    r, _, _ = _runner()
    r.feed("state", KEY, _state(2**63 - 1), received=time.monotonic())
    d = msgpack.unpackb(pack_stats(r.stats("ego")))
    assert d["last"] == 2**63 - 1 and d["next"] in (None, str(2**63), 2**63)
    assert msgpack.unpackb(pack_stats({"x": 2**70}))["x"] == str(2**70)


def test_outputs_carry_the_process_src():
    r, _, bus = _runner()
    r.feed("state", KEY, _state(0))
    assert msgpack.unpackb(bus.outputs[0][1])["src"] == r.src
