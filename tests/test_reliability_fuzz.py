"""Bad input on every input key, through real stage processes (loopback Zenoh).

A lockstep source written here (plain zenoh + msgpack) drives the three stages twice with the same log:
run "clean" without garbage, then run "fuzz" where, before every valid sample, it publishes malformed
messages on every input key (sensors, tire_force, state, mu): at least 10,000 per key in all, from a
seeded generator (:mod:`vdse.pipeline.faults`), each built from a real message of that seq and run id.
The stages keep running, reject and count every malformed message (visible in ``vdse status --json``),
and the outputs of the fuzz run equal those of the clean run bit for bit (and the replay).
"""
import json
import random
import subprocess
import sys
import time

import msgpack
import numpy as np
import zenoh

from services.common import schema
from services.common.logformat import ESTIMATES, MEASURED, read_log
from vdse.pipeline import faults, supervisor
from vdse.pipeline.testing import Mesh, replay_columns, short_log, wait_alive

STAGES = ("tire_force_rls", "state_ckf", "mu_sp")
PRODUCER = {"tire_force": "tire_force_rls", "state": "state_ckf", "mu": "mu_sp"}
KEYS = ("sensors", "tire_force", "state", "mu")
VID = "car9"
N = 100
PER_KEY = 10_000


def test_fuzz_every_input_key_changes_nothing(tmp_path):
    log = read_log(short_log(tmp_path / "log.csv", "serpentine", duration=1.0))
    assert len(log["t"]) >= N
    mesh = Mesh(["test", *STAGES])
    procs = [supervisor.start(s, mesh.args(s) + ["--vehicle-id", VID], tmp_path / "logs") for s in STAGES]
    out = {t: {} for t in PRODUCER}          # topic -> (run, seq) -> message (valid, from its producer)
    rng = random.Random(20261213)
    sent = {k: 0 for k in KEYS}
    per_sample = -(-PER_KEY // N)
    try:
        with zenoh.open(mesh.config("test")) as session:
            def cb(topic):
                def f(sample):
                    try:
                        m = schema.decode(topic, sample.payload.to_bytes())
                    except schema.SchemaError:
                        return                      # our own garbage on the output keys
                    if m["stage"] == PRODUCER[topic]:
                        out[topic].setdefault((m.get("run"), m["seq"]), m)
                return f
            subs = [session.declare_subscriber(schema.key(VID, t), cb(t)) for t in PRODUCER]
            pubs = {k: session.declare_publisher(schema.key(VID, k), encoding=zenoh.Encoding(schema.ENCODING),
                                                 congestion_control=zenoh.CongestionControl.BLOCK,
                                                 reliability=zenoh.Reliability.RELIABLE) for k in KEYS}
            assert wait_alive(session, VID, STAGES, 60)
            time.sleep(0.3)

            def drive(run, garbage):
                for k in range(N):
                    msg = {c: float(log[c][k]) for c in MEASURED}
                    msg.update(seq=k, schema=1, stage="fuzz_source", run=run)
                    if garbage:
                        bases = {"sensors": msg}
                        for t in PRODUCER:   # the clean run's real message of this seq, in this run
                            bases[t] = {**out[t][("clean", k)], "run": run}
                        for _ in range(per_sample):
                            for key in KEYS:
                                data, _cat = faults.malformed(key, bases[key], rng)
                                pubs[key].put(data)
                                sent[key] += 1
                    pubs["sensors"].put(msgpack.packb(msg))
                    end, resend = time.monotonic() + 30, time.monotonic() + 1.0
                    while (run, k) not in out["mu"]:
                        assert time.monotonic() < end, f"run {run}: no mu for sample {k}"
                        for p in procs:
                            assert p.alive(), f"{p.name} died:\n{p.tail()}"
                        if time.monotonic() > resend:
                            pubs["sensors"].put(msgpack.packb(msg))
                            resend = time.monotonic() + 1.0
                        time.sleep(0.001)

            t0 = time.monotonic()
            drive("clean", False)
            t_clean = time.monotonic() - t0
            drive("fuzz", True)
            t_fuzz = time.monotonic() - t0 - t_clean
            time.sleep(0.5)          # the last garbage is counted
            for s in subs:
                s.undeclare()
            for p in pubs.values():
                p.undeclare()
        # the CLI as a peer connected to every stage (peers do not route for each other)
        connect = [a for s in STAGES for a in ("--connect", f"tcp/127.0.0.1:{mesh.port[s]}")]
        for _attempt in range(3):      # a reply can miss one query's timeout on a loaded host: retry
            r = subprocess.run([sys.executable, "-m", "vdse.cli", "status", "--json", "--vehicle-id", VID,
                                "--timeout", "5", *connect], capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, r.stderr
            st = json.loads(r.stdout).get(VID, {})
            if all("rejected" in st.get(s, {}) for s in STAGES):
                break
    finally:
        codes = supervisor.stop_all(procs)
    print(f"clean run {t_clean:.1f} s, fuzz run {t_fuzz:.1f} s, sent {sent}")
    assert all(v >= PER_KEY for v in sent.values()), sent
    assert all(c == 0 for c in codes.values()), codes          # each stage kept running, exited cleanly
    # rejected and counted, by stage: rls reads sensors, ckf sensors+tire_force+mu, mu_sp state
    rej = {s: st[s]["rejected"] for s in STAGES}
    assert sum(rej["tire_force_rls"].values()) == sent["sensors"], rej
    assert sum(rej["state_ckf"].values()) == sent["sensors"] + sent["tire_force"] + sent["mu"], rej
    assert sum(rej["mu_sp"].values()) == sent["state"], rej
    for s in STAGES:
        assert set(rej[s]) >= {"malformed", "not_a_map", "missing_field", "wrong_type", "not_finite",
                               "out_of_range", "bad_version"}, (s, rej[s])
        assert st[s]["processed"] == 2 * N and st[s]["errors"] == 0, st[s]
    # the fuzz run's outputs equal the clean run's, bit for bit, and are finite
    for t in PRODUCER:
        for k in range(N):
            a, b = out[t][("clean", k)], out[t][("fuzz", k)]
            pa, pb = schema.payload_fields(a), schema.payload_fields(b)
            assert pa == pb, (t, k, {f: (pa[f], pb.get(f)) for f in pa if pa[f] != pb.get(f)})
            assert all(np.all(np.isfinite(v)) for v in pb.values())
    # and equal the in-process replay of the same samples
    ref = replay_columns({c: log[c][:N] for c in log})
    from vdse.estimator import estimates_from_messages
    got = estimates_from_messages([out["state"][("fuzz", k)] for k in range(N)],
                                  [out["mu"][("fuzz", k)] for k in range(N)])
    for c in ESTIMATES:
        assert np.max(np.abs(got[c] - ref[c])) <= 1e-9, c
