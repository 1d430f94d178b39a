"""Sequence and source discipline (services/common/sequencer.py, pure): the jump bound, the resync rule,
lockstep buffering by the expected seq, two sources (run ids) and two copies of a stage (src) on one
vehicle. The clock is given (``now``), so nothing here depends on the wall clock."""
import random

from services.common import schema
from services.common.sequencer import MAX_BUFFER, QUIET_S, RESYNC_N, WINDOW, VehicleSequencer


class EchoCore:
    def initial_state(self, from_outputs=None):
        return 0

    def step(self, state, inputs):
        return state + 1, {**inputs, "n": state + 1}


def m(seq, run="r", src=None, **f):
    d = {"seq": seq, "schema": 1, "stage": "x", "run": run, "t": seq * 0.01, **f}
    if src is not None:
        d["src"] = src
    return d


def seqs(outs):
    return [o[0] for o in outs]


def test_one_forged_huge_seq_neither_steps_nor_ends_a_realtime_run():
    s = VehicleSequencer(EchoCore, ("sensors",), realtime=True)
    dt = 0.01
    for k in range(10):
        assert seqs(s.feed("sensors", m(k), now=k * dt)) == [k]
    for forged in (10 + 10**9, schema.MAX_SEQ):
        assert s.feed("sensors", m(forged), now=0.1) == []
    got = [seqs(s.feed("sensors", m(k), now=k * dt)) for k in range(10, 50)]
    assert got == [[k] for k in range(10, 50)]
    assert s.counters["seq_jump"] == 2 and s.counters["late"] == 0 and s.counters["resyncs"] == 0
    assert s.counters["lost"] == 0


def test_lockstep_future_seqs_do_not_push_the_next_sample_out():
    """More future seqs than the buffer holds (in the window and beyond it): the expected sample still
    steps, and the join of two primaries is not stalled."""
    s = VehicleSequencer(EchoCore, ("sensors", "tire_force"))
    s.feed("sensors", m(0))
    assert seqs(s.feed("tire_force", m(0))) == [0]
    rng = random.Random(7)
    for _ in range(MAX_BUFFER + 1):
        s.feed("sensors", m(rng.randrange(2, 10**12)))
    s.feed("sensors", m(1))
    assert seqs(s.feed("tire_force", m(1))) == [1]
    assert all(len(b) <= MAX_BUFFER for b in s.buf.values())
    s.feed("tire_force", m(2))
    s.feed("sensors", m(2))
    assert s.next == 3


def test_a_real_jump_resyncs_after_resync_n_messages_in_both_modes():
    for realtime in (False, True):
        s = VehicleSequencer(EchoCore, ("sensors",), realtime=realtime)
        for k in range(5):
            s.feed("sensors", m(k), now=k * 0.01)
        far = 5 + 50 * WINDOW
        outs = [seqs(s.feed("sensors", m(far + i), now=1.0 + i * 0.01)) for i in range(RESYNC_N + 2)]
        assert outs[:RESYNC_N - 1] == [[]] * (RESYNC_N - 1)
        assert outs[RESYNC_N - 1] == [far + RESYNC_N - 1]
        assert outs[RESYNC_N:] == [[far + RESYNC_N], [far + RESYNC_N + 1]]
        assert s.counters["resyncs"] == 1 and s.counters["seq_jump"] == RESYNC_N - 1
        assert s.state == 5 + 3          # the core's state was kept (no reset)
        assert [k for k, _ in s.events] == ["resyncs"]


def test_a_forged_first_message_costs_the_real_stream_resync_n_minus_1_messages():
    """Lockstep: the forged seq became the start; the real source re-sends its sample; after RESYNC_N
    copies the vehicle follows the real stream again."""
    s = VehicleSequencer(EchoCore, ("sensors",))
    assert seqs(s.feed("sensors", m(10**15), now=0.0)) == [10**15]
    got = [seqs(s.feed("sensors", m(0), now=1.0 + i)) for i in range(RESYNC_N)]
    assert got == [[]] * (RESYNC_N - 1) + [[0]]
    assert seqs(s.feed("sensors", m(1), now=5.0)) == [1]


def test_feedback_with_a_forged_seq_is_dropped():
    s = VehicleSequencer(EchoCore, ("sensors",), feedback="state", realtime=True)
    s.feed("sensors", m(0), now=0.0)
    s.feed("state", m(0, mu=0.3), now=0.0)
    for _ in range(RESYNC_N + 1):
        s.feed("state", m(10**12, mu=9.0), now=0.0)
    s.feed("state", m(1, mu=0.4), now=0.01)
    (o,) = s.feed("sensors", m(1), now=0.01)
    assert o[1]["mu"] == 0.4 and s.counters["seq_jump"] == RESYNC_N + 1


def test_a_new_run_takes_over_at_once_and_the_old_runs_tail_is_stale():
    """A real restart of the source: the new run is processed at its first message; a late output of the
    old run on a derived topic is dropped, not a second source."""
    s = VehicleSequencer(EchoCore, ("sensors", "tire_force"))
    for k in range(3):
        s.feed("sensors", m(k, run="a"), now=k * 0.01)
        s.feed("tire_force", m(k, run="a"), now=k * 0.01)
    s.feed("sensors", m(3, run="a"), now=0.03)
    s.feed("sensors", m(0, run="b"), now=0.04)             # the source restarted
    assert s.feed("tire_force", m(3, run="a"), now=0.05) == []   # the old run's last output, late
    assert seqs(s.feed("tire_force", m(0, run="b"), now=0.06)) == [0]
    assert s.run == "b" and s.counters["resets"] == 1 and s.counters["conflicts"] == 0
    assert s.counters["stale"] == 1


def test_two_sources_on_one_vehicle_the_first_run_wins_until_it_goes_quiet():
    s = VehicleSequencer(EchoCore, ("sensors",), realtime=True)
    t = 0.0
    outs_a = []
    for k in range(100):                                    # a: 100 Hz; b: another source, same keys
        t = k * 0.01
        outs_a += seqs(s.feed("sensors", m(k, run="a"), now=t))
        s.feed("sensors", m(5000 + k, run="b"), now=t + 0.001)
    assert outs_a == list(range(100))                      # every sample of the first run stepped
    assert s.run == "a" and s.counters["conflicts"] == 1 and s.counters["resets"] == 1
    assert s.counters["other_run"] == 99
    assert s.state == 100                                  # a's core was given back as it was
    assert any(k == "conflicts" and "'a' (the first) kept" in text for k, text in s.events)
    # a goes quiet: b takes over at its first message after QUIET_S
    assert s.feed("sensors", m(5100, run="b"), now=t + QUIET_S / 2) == []
    assert seqs(s.feed("sensors", m(5101, run="b"), now=t + QUIET_S + 0.01)) == [5101]
    assert s.run == "b"


def test_two_copies_of_a_stage_the_first_src_wins_until_it_goes_quiet():
    s = VehicleSequencer(EchoCore, ("state",))
    for k in range(10):
        assert seqs(s.feed("state", m(k, src="p1"), now=k * 0.01)) == [k]
        assert s.feed("state", m(k, src="p2"), now=k * 0.01 + 0.001) == []
    assert s.counters["other_source"] == 10 and s.counters["duplicates"] == 0
    assert any(k == "other_source" and "'p1' holds it" in text for k, text in s.events)
    assert seqs(s.feed("state", m(10, src="p2"), now=0.09 + QUIET_S)) == [10]   # p1 gone: p2 takes over
    assert s.counters["source_changes"] == 1


# -- through a real stage process: a stranger's plain zenoh + msgpack client ---------------------------------
def _stranger_session(mesh):
    import zenoh
    return zenoh.open(mesh.config("stranger"))


def test_a_stranger_is_told_what_is_wrong_in_the_log_and_on_the_diagnostics_key(tmp_path):
    """A client that leaves out ``schema`` and ``stage`` (and one that sends a padded payload) gets a log
    line of the stage naming the key, the reason and the field, and a message on
    vdse/<id>/diagnostics/<stage>; both rate-limited (one per key and reason per second)."""
    import time

    import msgpack

    from services.common.logformat import MEASURED
    from vdse.pipeline import supervisor
    from vdse.pipeline.testing import Mesh, wait_alive, wait_until

    mesh = Mesh(["stranger", "tire_force_rls"])
    proc = supervisor.start("tire_force_rls", mesh.args("tire_force_rls") + ["--vehicle-id", "probe"],
                            tmp_path / "logs")
    diags = []
    try:
        with _stranger_session(mesh) as session:
            sub = session.declare_subscriber("vdse/probe/diagnostics/**",
                                             lambda s: diags.append(msgpack.unpackb(s.payload.to_bytes())))
            assert wait_alive(session, "probe", ["tire_force_rls"], 60)
            pub = session.declare_publisher("vdse/probe/sensors")
            time.sleep(0.3)
            bare = {c: 0.0 for c in MEASURED}
            bare["seq"] = 0
            t0 = time.monotonic()
            for _ in range(50):
                pub.put(msgpack.packb(bare))
            assert wait_until(lambda: any(d.get("reason") == "missing_field" for d in diags), 20, [proc])
            pub.put(msgpack.packb({**bare, "schema": 1, "stage": "x", "pad": "x" * 100_000}))
            assert wait_until(lambda: any(d.get("reason") == "too_large" for d in diags), 20, [proc])
            elapsed = time.monotonic() - t0
            sub.undeclare()
    finally:
        assert supervisor.stop(proc) == 0
    text = "vdse/probe/sensors: missing field 'schema' (see docs/pipeline.md)"
    d = next(d for d in diags if d.get("reason") == "missing_field")
    assert d["key"] == "vdse/probe/sensors" and d["field"] == "schema" and d["stage"] == "tire_force_rls"
    assert d["text"] == text
    big = next(d for d in diags if d.get("reason") == "too_large")
    assert "too large" in big["text"] and big["key"] == "vdse/probe/sensors"
    lines = (tmp_path / "logs" / "tire_force_rls.log").read_text().splitlines()
    told = [ln for ln in lines if text in ln]
    # rate-limited: one line per key and reason per second (50 messages sent)
    assert 1 <= len(told) <= 1 + int(elapsed) + 1, told
    assert sum(1 for d in diags if d.get("reason") == "missing_field") == len(told)


def test_fleet_stage_with_10000_vehicle_ids_is_capped_and_vdse_status_pages(tmp_path):
    """A fleet runner (vehicle id '*', max_vehicles 10,000) gets a valid message from each of 10,500 vehicle
    ids: it serves 10,000 and refuses the rest (counted). Its stats queryable, on a real Zenoh session, and
    `vdse status` (a subprocess, its queries time out after 2 s; the command has a functional deadline of
    60 s) answer with a summary and one page. (In-process runner: a stage process fed 10,000 ids through
    the bus on this loaded 2-core machine took minutes, see docs/reliability.md, Limits.)"""
    import json
    import subprocess
    import sys
    import time

    import msgpack
    import zenoh

    from services.common.runner import StageRunner, StageSpec
    from services.common.transport import ZenohTransport
    from services.common.zconfig import free_ports, loopback_config
    from vdse.pipeline.testing import ConstantMuCore

    class CountingTransport(ZenohTransport):
        """The real transport, counting the liveliness tokens and publishers declared."""
        tokens = publishers = 0

        def token(self, key):
            self.tokens += 1
            return super().token(key)

        def publisher(self, key):
            self.publishers += 1
            return super().publisher(key)

    cap, n = 10_000, 10_500
    state = {"seq": 0, "schema": 1, "stage": "state_ckf", "run": "r", "t": 0.0, "vx": 10.0, "vy": 0.0,
             "yaw_rate": 0.0, "beta": 0.0, "cov": [0.0] * 9}
    for w in ("fl", "fr", "rl", "rr"):
        state.update({f"fx_{w}": 0.0, f"fy_{w}": 0.0, f"fz_{w}": 4000.0, f"slip_{w}": 0.0, f"alpha_{w}": 0.0})
    data = msgpack.packb(state)
    port, = free_ports(1)
    with zenoh.open(loopback_config(port, [])) as session:
        bus = CountingTransport(session)
        r = StageRunner(StageSpec("mu_sp", "mu_sp:test", ("state",), "mu", lambda vid: ConstantMuCore()), "*",
                        realtime=True, log=lambda s: None, max_vehicles=cap, transport=bus)
        r.start()           # its subscriber, stats queryable (vdse/*/stats/mu_sp), wildcard token, ...
        try:
            for k in range(n):
                r.feed("state", f"vdse/v{k:05d}/state", data)
            s = r.summary()
            assert len(s["ids"]) == cap and s["process"]["refused_vehicles"] == n - cap
            assert bus.tokens <= 101 and bus.publishers == cap       # the wildcard token + FLEET_TOKENS
            t0 = time.monotonic()
            out = subprocess.run([sys.executable, "-m", "vdse.cli", "status", "--json", "--limit", "20",
                                  "--offset", "100", "--connect", f"tcp/127.0.0.1:{port}"],
                                 capture_output=True, text=True, timeout=60)
            took = time.monotonic() - t0
            assert out.returncode == 0, out.stderr
            page = json.loads(out.stdout)
            assert sorted(page) == [f"v{k:05d}" for k in range(100, 120)]
            assert all(page[v]["mu_sp"]["processed"] == 1 for v in page)
            assert f"{cap} vehicles; showing 20 from #100" in out.stderr
            out = subprocess.run([sys.executable, "-m", "vdse.cli", "status", "--connect", f"tcp/127.0.0.1:{port}"],
                                 capture_output=True, text=True, timeout=60)
            assert out.returncode == 0 and f"{cap} vehicles; showing 50 from #0" in out.stdout, out.stdout + out.stderr
            assert f"refused_vehicles {n - cap}" in out.stdout
            assert out.stdout.count("\nvehicle v") == 50
        finally:
            r.close()
    print(f"vdse status --limit 20 with {cap} vehicles: {took:.2f} s (with the interpreter's start)")


def test_two_sources_and_two_copies_of_a_stage_are_reported_and_resolved(tmp_path):
    """Real processes: two plain sources (runs 'first' and 'second') interleave on one vehicle: rls keeps
    the first run, reports the conflict on vdse/<id>/diagnostics/tire_force_rls and counts it; a second copy
    of rls started on the same vehicle is shown by `vdse status` as COPIES, and a consumer of its output
    (a test subscriber here: state_ckf's rule is tested in the sequencer tests) sees two `src`."""
    import subprocess
    import sys
    import time

    import msgpack
    import zenoh

    from services.common.logformat import MEASURED
    from vdse.pipeline import supervisor
    from vdse.pipeline.status import collect
    from vdse.pipeline.testing import Mesh, wait_alive, wait_until

    vid = "dup"
    mesh = Mesh(["test", "rls1", "rls2"])
    p1 = supervisor.start("tire_force_rls", mesh.args("rls1") + ["--vehicle-id", vid, "--realtime"], tmp_path / "a")
    procs = [p1]
    diags, srcs, firsts = [], set(), []
    try:
        with zenoh.open(mesh.config("test")) as session:
            session.declare_subscriber(f"vdse/{vid}/diagnostics/**",
                                       lambda s: diags.append(msgpack.unpackb(s.payload.to_bytes())))

            def on_tf(s):
                m = msgpack.unpackb(s.payload.to_bytes())
                srcs.add(m.get("src"))
                firsts.append(m.get("run"))
            session.declare_subscriber(f"vdse/{vid}/tire_force", on_tf)
            pub = session.declare_publisher(f"vdse/{vid}/sensors", congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_alive(session, vid, ["tire_force_rls"], 60)
            row = {c: 0.0 for c in MEASURED}
            row["omega_fl"] = row["omega_fr"] = row["omega_rl"] = row["omega_rr"] = 30.0

            def put(seq, run):
                pub.put(msgpack.packb({**row, "t": seq * 0.01, "seq": seq, "schema": 1, "stage": "src", "run": run}))
            put(0, "first")
            assert wait_until(lambda: len(firsts) >= 1, 120, procs)        # the stage has loaded its kernels
            for k in range(1, 60):
                put(k, "first")
                put(10_000 + k, "second")
                time.sleep(0.01)
            assert wait_until(lambda: any(d.get("reason") == "conflicts" for d in diags), 30, procs), diags
            assert wait_until(lambda: len(firsts) >= 60, 30, procs)
            st = collect(session, vid, 5.0)[vid]["tire_force_rls"]
            c = st["counters"]
            assert c["conflicts"] == 1 and c["other_run"] >= 50 and st["processed"] >= 60, c
            assert firsts.count("second") <= 1                             # at most the one sample that took over
            d = next(d for d in diags if d.get("reason") == "conflicts")
            assert "'first' (the first) kept" in d["text"]
            # a second copy of the stage on the same vehicle
            p2 = supervisor.start("tire_force_rls", mesh.args("rls2") + ["--vehicle-id", vid, "--realtime"],
                                  tmp_path / "b")
            procs.append(p2)
            assert wait_until(lambda: len(collect(session, vid, 2.0).get(vid, {}).get("tire_force_rls", {})
                                          .get("copies") or []) == 2, 120, procs)
            n0 = len(firsts)
            for k in range(60, 400):
                put(k, "first")
                time.sleep(0.005)
                if len(srcs) >= 2 and len(firsts) > n0 + 20:
                    break
            assert wait_until(lambda: len(srcs) >= 2, 60, procs), srcs
        r = subprocess.run([sys.executable, "-m", "vdse.cli", "status", "--vehicle-id", vid, "--connect",
                            f"tcp/127.0.0.1:{mesh.port['rls1']}", "--connect", f"tcp/127.0.0.1:{mesh.port['rls2']}"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "COPIES: pids" in r.stdout, r.stdout + r.stderr
        assert "conflicts=1" in r.stdout
    finally:
        supervisor.stop_all(procs)
