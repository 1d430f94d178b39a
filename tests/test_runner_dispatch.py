"""services/common/runner.py without Zenoh: the inbox is processed by one thread at a time, in arrival
order, nothing is left behind, a callback thread hands a long backlog to the main thread, and real time
sheds inputs older than SKIP_S."""
import threading
import time
import types

import msgpack

from services.common.runner import POLL_FLUSH, SKIP_S, StageRunner, StageSpec


class _Pub:
    def __init__(self, out):
        self.out = out

    def put(self, data):
        self.out.append(msgpack.unpackb(data))


class _Session:
    def __init__(self):
        self.out = []

    def declare_publisher(self, key, **kw):
        return _Pub(self.out)

    def liveliness(self):
        return types.SimpleNamespace(declare_token=lambda k: types.SimpleNamespace(undeclare=lambda: None))


class _GuardedCore:
    """Fails the test if two threads step it at once; slow enough that the callers overlap."""

    def __init__(self, shared):
        self.shared = shared

    def initial_state(self, from_outputs=None):
        return 0

    def step(self, state, inputs):
        with self.shared["lock"]:
            self.shared["inside"] += 1
            self.shared["max_inside"] = max(self.shared["max_inside"], self.shared["inside"])
        time.sleep(0.0002)
        with self.shared["lock"]:
            self.shared["inside"] -= 1
            self.shared["order"].append(inputs["t"])
        return state + 1, {"t": inputs["t"], **{f"mu_{w}": 0.5 for w in ("fl", "fr", "rl", "rr")},
                           **{f"mu_valid_{w}": 1.0 for w in ("fl", "fr", "rl", "rr")}}


def _runner(realtime=False, poll_s=0.0):
    shared = {"lock": threading.Lock(), "inside": 0, "max_inside": 0, "order": []}
    spec = StageSpec("mu_sp", "mu_sp:test", ("state",), "mu", lambda vid: _GuardedCore(shared))
    r = StageRunner(spec, "ego", realtime=realtime, log=lambda s: None, poll_s=poll_s)
    r._session = _Session()
    r._ready = True
    return r, shared


def _state(seq):
    msg = {"seq": seq, "schema": 1, "stage": "state_ckf", "run": "r", "t": seq * 0.01, "vx": 10.0, "vy": 0.0,
           "yaw_rate": 0.0, "beta": 0.0, "cov": [0.0] * 9}
    for w in ("fl", "fr", "rl", "rr"):
        msg.update({f"fx_{w}": 0.0, f"fy_{w}": 0.0, f"fz_{w}": 4000.0, f"slip_{w}": 0.0, f"alpha_{w}": 0.0})
    return msgpack.packb(msg)


def test_callbacks_of_four_threads_step_one_at_a_time_in_order_and_lose_nothing():
    r, shared = _runner()
    n_threads, per = 4, 150
    payloads = [_state(k) for k in range(n_threads * per)]
    next_seq = iter(range(len(payloads)))
    take = threading.Lock()

    def callback_thread():
        for _ in range(per):
            with take:                          # arrival order = seq order, as one subscriber in lockstep
                k = next(next_seq)
                r._inbox.append(("state", "vdse/ego/state", payloads[k], time.monotonic()))
            r._pump(None)

    threads = [threading.Thread(target=callback_thread) for _ in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    r._pump(None)
    assert not r._inbox
    assert shared["max_inside"] == 1
    assert len(r._session.out) == n_threads * per == r.published["ego"]
    assert [m["seq"] for m in r._session.out] == list(range(n_threads * per))
    assert shared["order"] == sorted(shared["order"])


def test_nothing_is_processed_before_the_runner_is_ready():
    r, shared = _runner()
    r._ready = False
    r._inbox.append(("state", "vdse/ego/state", _state(0), time.monotonic()))
    r._pump(0.005)
    assert len(r._inbox) == 1 and not r._session.out
    r._ready = True
    r._pump(0.005)
    assert not r._inbox and [m["seq"] for m in r._session.out] == [0]


def test_a_callback_hands_a_long_backlog_to_the_main_thread():
    """With a budget, the callback thread stops after it and wakes the main thread for the rest."""
    r, shared = _runner()
    for k in range(40):                      # 40 steps of >= 0.2 ms: more than a 1 ms budget
        r._inbox.append(("state", "vdse/ego/state", _state(k), time.monotonic()))
    r._pump(0.001)
    done = len(r._session.out)
    assert 1 <= done < 40 and len(r._inbox) == 40 - done and r._wake.is_set()
    r._inbox.append(("state", "vdse/ego/state", _state(40), time.monotonic()))
    r._wake.clear()
    r._pump(0.001)                           # for INLINE_OFF_S after, a callback only appends and wakes
    assert len(r._session.out) == done and r._wake.is_set()
    r._pump(None)                            # what the main thread does when woken
    assert [m["seq"] for m in r._session.out] == list(range(41))


def test_one_slow_step_sends_the_next_inputs_to_the_main_thread():
    """A core step longer than the budget (a single-topic stage has no backlog in the inbox to show it)
    also switches the callbacks to append-only, so Zenoh's per-subscriber channel cannot fill up."""
    r, shared = _runner()
    r._inbox.append(("state", "vdse/ego/state", _state(0), time.monotonic()))
    r._pump(0.0001)                          # a step of >= 0.2 ms is over this budget
    assert len(r._session.out) == 1 and r._inline_off_until > time.monotonic()
    r._inbox.append(("state", "vdse/ego/state", _state(1), time.monotonic()))
    r._pump(0.0001)
    assert len(r._session.out) == 1 and len(r._inbox) == 1


def test_warm_up_steps_one_core_on_a_synthetic_sample_and_survives_a_core_that_rejects_it():
    r, shared = _runner()
    r._warm_up()
    assert len(shared["order"]) == 1 and not r._session.out and not r.vehicles

    class Picky:
        def initial_state(self, from_outputs=None):
            return 0

        def step(self, state, inputs):
            raise ValueError("no such car")
    logs = []
    r2 = StageRunner(StageSpec("mu_sp", "x", ("state",), "mu", lambda vid: Picky()), log=logs.append)
    r2._warm_up()
    assert any("warm-up step: ValueError" in line for line in logs)


def test_realtime_input_older_than_skip_is_shed_then_the_fresh_one_steps():
    r, shared = _runner(realtime=True)
    now = time.monotonic()
    r._process("state", "vdse/ego/state", _state(0), now)
    for k in range(1, 6):                     # waited SKIP_S + 1 s: buffered, not stepped
        r._process("state", "vdse/ego/state", _state(k), now - SKIP_S - 1.0)
    assert [m["seq"] for m in r._session.out] == [0]
    r._process("state", "vdse/ego/state", _state(6), time.monotonic())
    assert [m["seq"] for m in r._session.out] == [0, 6]
    c = r.vehicles["ego"].counters
    assert c["lost"] == 5 and c["behind"] == 5


def test_poll_mode_puts_a_bursts_outputs_together_in_order_and_counts_them():
    """Poll mode queues the outputs of a burst and puts them back to back (they share Zenoh's batches);
    a long burst is put every POLL_FLUSH outputs, so its first outputs do not wait for its end."""
    r, _ = _runner(realtime=True, poll_s=0.005)
    n = POLL_FLUSH + 10
    now = time.monotonic()
    for k in range(n):
        r._inbox.append(("state", "vdse/ego/state", _state(k), now))
    puts_seen = []
    orig = r._flush

    def flush():
        puts_seen.append(len(r._outbox))
        orig()
    r._flush = flush
    r._pump(None)
    assert [m["seq"] for m in r._session.out] == list(range(POLL_FLUSH))    # the first POLL_FLUSH, put at once
    assert r.published["ego"] == POLL_FLUSH
    r._flush()                                                             # the end of the burst
    assert [m["seq"] for m in r._session.out] == list(range(n))
    assert r.published["ego"] == n and puts_seen == [POLL_FLUSH, 10]
    r._flush()                                                             # nothing left: no put, no count
    assert r.published["ego"] == n and len(r._session.out) == n


def test_a_callback_backlog_is_put_together_at_its_end_a_lone_input_at_once():
    r, _ = _runner(realtime=True)
    seen = []
    orig = r._process

    def process(*a):
        orig(*a)
        seen.append(len(r._session.out))     # outputs put so far, right after each step
    r._process = process
    now = time.monotonic()
    r._inbox.append(("state", "vdse/ego/state", _state(0), now))
    r._pump(1.0)                              # a lone input: its output leaves during its processing
    assert seen == [1] and r._outbox is None
    for k in (1, 2, 3):                       # a backlog of three
        r._inbox.append(("state", "vdse/ego/state", _state(k), now))
    r._pump(1.0)
    assert seen == [1, 1, 1, 1]               # nothing put while the backlog was processed ...
    assert [m["seq"] for m in r._session.out] == [0, 1, 2, 3]   # ... then all of it, in order
    assert r._outbox is None and r.published["ego"] == 4


class _DiagSession(_Session):
    def __init__(self):
        super().__init__()
        self.diag = []

    def put(self, key, data, **kw):
        self.diag.append((key, msgpack.unpackb(data)))


def _fleet(max_vehicles=3, idle=10.0):
    shared = {"lock": threading.Lock(), "inside": 0, "max_inside": 0, "order": []}
    spec = StageSpec("mu_sp", "mu_sp:test", ("state",), "mu", lambda vid: _GuardedCore(shared))
    logs = []
    r = StageRunner(spec, "*", log=logs.append, max_vehicles=max_vehicles, vehicle_idle_s=idle)
    r._session = _DiagSession()
    r._ready = True
    return r, logs


def test_rejections_are_counted_before_queuing_and_reported_rate_limited():
    r, logs = _fleet()
    bad = msgpack.packb({"seq": 0, "t": 0.0})                  # no schema, no stage
    for _ in range(100):
        assert r._admit("state", "vdse/probe/state", bad) is None
    assert not r._inbox and r.rejected["probe"]["missing_field"] == 100
    assert r._admit("state", "vdse/probe/state", b"\x00" * 9000) is None     # over MAX_PAYLOAD: not decoded
    assert r.rejected["probe"]["too_large"] == 1
    text = "vdse/probe/state: missing field 'schema' (see docs/pipeline.md)"
    assert logs.count(text) == 1                               # one report per key and reason per second
    (key, d), big = r._session.diag[0], r._session.diag[1]
    assert key == "vdse/probe/diagnostics/mu_sp" and d["text"] == text and d["field"] == "schema"
    assert d["reason"] == "missing_field" and d["key"] == "vdse/probe/state" and d["count"] == 1
    assert big[1]["reason"] == "too_large"
    for k in range(50):                                        # 50 keys at once: at most REPORT_RATE reports
        r._admit("state", f"vdse/p{k}/state", bad)
    from services.common.runner import REPORT_RATE
    assert len(r._session.diag) == REPORT_RATE


def test_fleet_mode_caps_vehicles_refuses_new_ids_and_evicts_idle_ones():
    r, logs = _fleet(max_vehicles=3, idle=10.0)
    for v in ("a", "b", "c", "d", "e"):
        item = r._admit("state", f"vdse/{v}/state", _state(0))
        if item is not None:
            r._process(*item)
    assert sorted(r.vehicles) == ["a", "b", "c"] and r.process["refused_vehicles"] == 2
    assert sorted(r._tokens) == ["a", "b", "c"] and sorted(r._pubs) == ["a", "b", "c"]
    now = time.monotonic()
    r._active["a"] = now - 20.0                                # a idle for 20 s, b and c active
    r._evict_idle(now)
    assert sorted(r.vehicles) == ["b", "c"] and r.process["evicted"] == 1
    assert not any(v == "a" for v, _ in r.latest) and "a" not in r._tokens
    item = r._admit("state", "vdse/d/state", _state(0))        # room again
    r._process(*item)
    assert sorted(r.vehicles) == ["b", "c", "d"]
    s = r.summary()
    assert s["ids"] == ["b", "c", "d"] and s["process"]["refused_vehicles"] == 2


def test_stats_of_a_vehicle_with_a_huge_seq_still_encode():
    from services.common.runner import pack_stats
    r, _ = _runner()
    r._process("state", "vdse/ego/state", _state(2**63 - 1), time.monotonic())
    d = msgpack.unpackb(pack_stats(r.stats("ego")))
    assert d["last"] == 2**63 - 1 and d["next"] in (None, str(2**63), 2**63)
    assert msgpack.unpackb(pack_stats({"x": 2**70}))["x"] == str(2**70)


def test_outputs_carry_the_process_src():
    r, _ = _runner()
    r._process("state", "vdse/ego/state", _state(0), time.monotonic())
    assert r._session.out[0]["src"] == r.src
