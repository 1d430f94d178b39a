"""The Zenoh + Python floor of the pipeline's message pattern: bare relays in place of the three stages.

    python bench/message_floor.py [--vehicles 50] [--rate 100] [--duration 5] [--size-sensors 280] [--poll-ms MS]

Three relay processes subscribe by key wildcard as the stages do and forward payloads without decoding
them, with the pipeline's message pattern per vehicle-sample: ``rls`` gets ``vdse/*/sensors`` and puts
``tire_force``; ``ckf`` gets ``sensors``, ``tire_force`` and ``mu`` and puts ``state`` on each
``tire_force``; ``mu`` gets ``state`` and puts ``mu``. This process is the source of ``--vehicles``
vehicles at ``--rate`` Hz each (staggered as bench/scale.py) and counts the mu that come back. Prints
each relay's CPU (utime+stime, cores) while publishing and the mu back. Whatever a real stage does on top
(decode, sequence, step, encode) comes on top of this: if the relays alone need more than the machine has,
no stage implementation in Python over zenoh-python serves that many vehicles on it.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

KEYS = {"rls": (("sensors",), "sensors", "tire_force"),
        "ckf": (("sensors", "tire_force", "mu"), "tire_force", "state"),
        "mu": (("state",), "state", "mu")}
SIZES = {"tire_force": 210, "state": 545, "mu": 213}


def relay(role: str, zargs: list[str], poll: float = 0.0) -> int:
    import zenoh

    from services.common.zconfig import add_config_arguments, get_config_from_args, use_edge_runtime
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    args = p.parse_args(zargs)
    use_edge_runtime()
    subs_topics, trigger, out = KEYS[role]
    payload = b"\0" * SIZES[out]
    with zenoh.open(get_config_from_args(args)) as s:
        pubs = {}

        def make_cb(topic):
            def cb(sample):
                sample.payload.to_bytes()
                if topic != trigger:
                    return
                vid = str(sample.key_expr).split("/")[1]
                pub = pubs.get(vid)
                if pub is None:
                    pub = pubs[vid] = s.declare_publisher(f"vdse/{vid}/{out}",
                                                          congestion_control=zenoh.CongestionControl.BLOCK,
                                                          reliability=zenoh.Reliability.RELIABLE)
                pub.put(payload)
            return cb
        if poll:     # as the stages' --poll-ms: the main thread drains FIFOs in bursts
            cbs = [make_cb(t) for t in subs_topics]
            subs = [s.declare_subscriber(f"vdse/*/{t}", zenoh.handlers.FifoChannel(200_000)) for t in subs_topics]
        else:
            subs = [s.declare_subscriber(f"vdse/*/{t}", make_cb(t)) for t in subs_topics]
        tok = s.liveliness().declare_token(f"bench/floor/alive/{role}")
        try:
            due = time.monotonic()
            while True:
                if not poll:
                    time.sleep(1.0)
                    continue
                due = max(due + poll, time.monotonic())
                time.sleep(max(0.0, due - time.monotonic()))
                for sub, cb in zip(subs, cbs):
                    while (smp := sub.try_recv()) is not None:
                        cb(smp)
        except KeyboardInterrupt:
            pass
        for o in subs + [tok]:
            o.undeclare()
    return 0


def cpu_s(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--size-sensors", type=int, default=280)
    ap.add_argument("--poll-ms", type=float, default=0.0,
                    help="relays drain their subscribers every MS ms instead of putting in the callbacks")
    ap.add_argument("--role", choices=tuple(KEYS), help=argparse.SUPPRESS)
    args, rest = ap.parse_known_args(argv)
    if args.role:
        return relay(args.role, rest, args.poll_ms / 1e3)
    import zenoh

    from services.common.zconfig import use_edge_runtime
    from vdse.pipeline.testing import Mesh
    use_edge_runtime()
    mesh = Mesh(["src", *KEYS])
    procs = {r: subprocess.Popen([sys.executable, __file__, "--role", r,
                                            "--poll-ms", str(args.poll_ms), *mesh.args(r)]) for r in KEYS}
    n, got = args.vehicles, [0]
    try:
        with zenoh.open(mesh.config("src")) as s:
            sub = s.declare_subscriber("vdse/*/mu", lambda smp: got.__setitem__(0, got[0] + 1))
            end = time.monotonic() + 30
            while time.monotonic() < end:
                alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in s.liveliness().get("bench/floor/alive/*",
                                                                                            timeout=0.5) if r.ok}
                if set(KEYS) <= alive:
                    break
            pubs = [s.declare_publisher(f"vdse/v{i:03d}/sensors", congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE) for i in range(n)]
            payload = b"\0" * args.size_sensors
            for p in pubs:                 # one sample each first: routes and the relays' publishers in place
                p.put(payload)
            time.sleep(1.0)
            got[0] = 0
            c0 = {r: cpu_s(p.pid) for r, p in procs.items()}
            t0 = time.perf_counter()
            steps = int(args.duration * args.rate)
            for k in range(steps):
                for i, p in enumerate(pubs):
                    target = t0 + (k + i / n) / args.rate
                    while time.perf_counter() < target:
                        time.sleep(max(0.0, target - time.perf_counter() - 0.0002))
                    p.put(payload)
            wall = time.perf_counter() - t0
            c1 = {r: cpu_s(p.pid) for r, p in procs.items()}
            time.sleep(2.0)
            sent = steps * n
            print(f"== vdse bench: message_floor ({n} vehicles x {args.rate:g} Hz = {n * args.rate:,.0f} samples/s, "
                  f"{args.duration:g} s; bare relays with the stages' message pattern"
                  f"{f', polled every {args.poll_ms:g} ms' if args.poll_ms else ', put in the callbacks'})")
            print(f"source pace: {sent} samples in {wall:.2f} s (planned {args.duration:g} s); mu back {got[0]} of {sent}")
            tot = 0.0
            for r in KEYS:
                cores = (c1[r] - c0[r]) / wall
                tot += cores
                print(f"  {r:4s} relay: {cores:.3f} cores, {(c1[r] - c0[r]) / sent * 1e3:.3f} ms CPU per vehicle-sample")
            print(f"  relays total: {tot:.3f} cores ({tot / (n * args.rate) * 1e3:.3f} ms per vehicle-sample)")
            sub.undeclare()
    finally:
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            p.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
