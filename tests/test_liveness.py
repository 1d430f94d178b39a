"""Liveness that does not depend on how a stage was started (issue 18, item 2).

A stage started by hand with no config file gets the 1 s lease of services/common/zconfig.py
(``DEFAULT_LEASE_MS``, keep-alive every 250 ms) instead of Zenoh's 10 s. Here the stage is given only
``--connect`` (no config file, no lease flag); the observer is a plain ``zenoh.Config()`` session with
Zenoh's own 10 s lease, listening on loopback, so what ends the hung stage's link is the stage's own lease.
The stage is SIGSTOPped; its liveliness token ``vdse/ego/alive/<stage>`` must vanish within
:data:`DEADLINE_S` = 1.5 s (the issue's target; the lease is 1 s, the rest is margin for a loaded 2-core
machine and the 20 ms poll), both through a liveliness subscriber and in what `vdse status` lists.
"""
import json
import os
import signal
import threading
import time

import pytest
import zenoh

from services.common.zconfig import DEFAULT_LEASE_MS, free_ports
from vdse.pipeline import supervisor
from vdse.pipeline.status import collect
from vdse.pipeline.testing import seconds_until_unlisted, wait_alive

DEADLINE_S = 1.5


@pytest.mark.parametrize("stage", ["tire_force_rls", "mu_sp"])
def test_sigstopped_stage_without_config_is_reported_within_1_5_s(stage, tmp_path):
    assert DEFAULT_LEASE_MS <= 1000
    (port,) = free_ports(1)
    conf = zenoh.Config()            # Zenoh's defaults: lease 10 s on this side
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 10000
    proc = supervisor.start(stage, ["--connect", f"tcp/127.0.0.1:{port}"], tmp_path / "logs")
    try:
        with zenoh.open(conf) as session:
            gone = threading.Event()
            gone_at = []

            def on_alive(sample):
                if sample.kind == zenoh.SampleKind.DELETE and str(sample.key_expr).endswith(f"/alive/{stage}"):
                    gone_at.append(time.monotonic())
                    gone.set()
            sub = session.liveliness().declare_subscriber("vdse/ego/alive/*", on_alive)
            try:
                assert wait_alive(session, "ego", [stage], 60), proc.tail()
                time.sleep(0.5)
                assert stage in collect(session, "ego", 1.0).get("ego", {})
                os.kill(proc.popen.pid, signal.SIGSTOP)
                t_stop = time.monotonic()
                try:
                    listed_until = seconds_until_unlisted(session, "ego", stage, t_stop)
                    assert gone.wait(10), "the token never went away"
                finally:
                    os.kill(proc.popen.pid, signal.SIGCONT)
            finally:
                sub.undeclare()
        token_gone = gone_at[0] - t_stop
        print(f"{stage}: token deleted {token_gone:.3f} s after SIGSTOP; missing in status from {listed_until:.3f} s")
        assert token_gone <= DEADLINE_S, token_gone
        assert listed_until is not None and listed_until <= DEADLINE_S, listed_until
        assert token_gone >= 0.5 * DEFAULT_LEASE_MS / 1e3, "gone before the lease could expire?"
    finally:
        supervisor.stop_all([proc])


def _put_past_a_hung_stage(tmp_path, realtime):
    """A source started without a config file (zconfig defaults) publishes with the stages' publisher
    (``transport.data_publisher``, blocking or, ``realtime``, dropping on congestion) at 500 Hz, 64 kB each
    (malformed: the stages only count them), to tire_force_rls and state_ckf, for 5 s after tire_force_rls
    is SIGSTOPped. Returns the longest put [s], the number of puts after it and how many of all the puts
    state_ckf (the healthy sibling) counted."""
    import argparse
    from services.common.transport import data_publisher
    from services.common.zconfig import add_config_arguments, get_config_from_args
    (port,) = free_ports(1)
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    conf = get_config_from_args(p.parse_args(["--listen", f"tcp/127.0.0.1:{port}"]))
    procs = [supervisor.start(s, ["--connect", f"tcp/127.0.0.1:{port}"], tmp_path / "logs")
             for s in ("tire_force_rls", "state_ckf")]

    def rejected(session):
        st = collect(session, "ego", 1.0).get("ego", {}).get("state_ckf", {})
        return sum(st.get("rejected", {}).values()) if "rejected" in st else None
    try:
        with zenoh.open(conf) as session:
            assert wait_alive(session, "ego", ["tire_force_rls", "state_ckf"], 60), [x.tail() for x in procs]
            pub = data_publisher(session, "vdse/ego/sensors", realtime)
            payload = b"\xc1" * 64000
            time.sleep(0.5)
            before = rejected(session)
            os.kill(procs[0].popen.pid, signal.SIGSTOP)
            t0 = time.monotonic()
            worst, worst_end, times = 0.0, 0.0, []
            try:
                while time.monotonic() - t0 < 5.0:
                    a = time.monotonic()
                    pub.put(payload)
                    b = time.monotonic()
                    times.append(b)
                    if b - a > worst:
                        worst, worst_end = b - a, b
                    time.sleep(max(0.0, 0.002 - (time.monotonic() - a)))
                time.sleep(1.0)
                after = None
                end = time.monotonic() + 10
                while after is None and time.monotonic() < end:
                    after = rejected(session)
            finally:
                os.kill(procs[0].popen.pid, signal.SIGCONT)
        later = sum(1 for t in times if t > worst_end)
        counted = None if after is None else after - (before or 0)
        print(f"{'realtime' if realtime else 'lockstep'}: longest put {worst:.3f} s; {len(times)} puts, "
              f"{later} after it; sibling counted {counted}")
        return worst, len(times), later, counted
    finally:
        supervisor.stop_all(procs)


def test_hung_stage_blocks_its_lockstep_source_at_most_1_5_s(tmp_path):
    """Lockstep: once the queue to the stopped stage is full a put blocks until Zenoh closes that link
    (``block/wait_before_close``, 1 s by default here, 5 s in Zenoh). Asserted: no put blocks longer than
    1.5 s, and the sibling goes on receiving: it counts at least half of the messages put after the
    longest block."""
    worst, _, later, counted = _put_past_a_hung_stage(tmp_path, realtime=False)
    assert worst <= DEADLINE_S, worst
    assert counted is not None and counted >= later // 2, (counted, later)


def test_hung_stage_never_blocks_a_realtime_source(tmp_path):
    """Real time: the publisher drops the stopped stage's messages after ``drop/wait_before_drop`` (1 ms)
    instead of blocking. Asserted: no put takes 0.25 s (the lockstep publisher's block is 1 s; the rest
    is margin for a loaded machine), and the sibling counts at least half of all the puts."""
    worst, n, _, counted = _put_past_a_hung_stage(tmp_path, realtime=True)
    assert worst <= 0.25, worst
    assert counted is not None and counted >= n // 2, (counted, n)
