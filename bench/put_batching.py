"""CPU per message of a Zenoh put and of its receipt, when the puts of a burst leave together or spread out.

    python bench/put_batching.py [--messages 25000] [--burst 25] [--period-ms 5] [--size 213] [--keys 50]

Two processes on loopback (peers, as the stages: `vdse.pipeline.testing.Mesh`, the edge ZENOH_RUNTIME):
a publisher puts ``--messages`` payloads of ``--size`` bytes on ``--keys`` keys ``b/vNNN/mu``, ``--burst``
of them every ``--period-ms`` ms, and a subscriber drains them from a FIFO (as a stage in poll mode).
Two ways of putting a burst, in the same run:

* ``together``: the burst's puts back to back, then a sleep to the next period (a poll-mode stage since
  `Outbox.flush` in services/common/dispatch.py);
* ``spread``: the same puts spread evenly over the period, a sleep between two (a stage that puts each
  output as soon as it is computed, with ~100-200 us of Python work between two puts).

Prints the CPU (utime+stime of the whole process, Zenoh's threads included) per message of the publisher
(less that of the same pacing without puts, run first) and of the subscriber, and the ratio spread / together. Zenoh sends what its transmit queue holds when its
link is free: puts that follow one another share a batch (one write, one wake-up of the receiver), puts
that find the queue empty leave one by one.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def zenoh_config(zargs):
    """The Zenoh config of a child process from its --mode/--connect/--listen flags, edge runtime selected."""
    from services.common.zconfig import add_config_arguments, get_config_from_args, use_edge_runtime
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    use_edge_runtime()
    return get_config_from_args(p.parse_args(zargs))


def subscriber(zargs, n: int) -> int:
    import zenoh
    with zenoh.open(zenoh_config(zargs)) as s:
        q = s.declare_subscriber("b/**", zenoh.handlers.FifoChannel(1_000_000))
        print("ready", flush=True)
        got, t0, last = 0, None, time.monotonic()
        while got < n and time.monotonic() - last < (5.0 if got else 60.0):
            x = q.try_recv()
            if x is None:
                time.sleep(0.005)
                continue
            if t0 is None:
                t0 = cpu_s()
            x.payload.to_bytes()
            got += 1
            last = time.monotonic()
        print(f"{got} {(cpu_s() - (t0 or cpu_s())) / max(got, 1) * 1e6:.2f}", flush=True)
    return 0


def publisher(zargs, a) -> int:
    import zenoh
    with zenoh.open(zenoh_config(zargs)) as s:
        pubs = [s.declare_publisher(f"b/v{i:03d}/mu", congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE) for i in range(a.keys)]
        time.sleep(1.0)                       # routes to the subscriber
        payload = b"\0" * a.size
        period = a.period_ms / 1e3
        gap = period / a.burst
        n = a.messages // a.burst * a.burst

        def paced(put: bool) -> float:
            t0, due = cpu_s(), time.monotonic()
            for k in range(a.messages // a.burst):
                for j in range(a.burst):
                    if a.put_mode == "spread":
                        due += gap
                        time.sleep(max(0.0, due - time.monotonic()))
                    if put:
                        pubs[(k * a.burst + j) % a.keys].put(payload)
                if a.put_mode == "together":
                    due += period
                    time.sleep(max(0.0, due - time.monotonic()))
            return cpu_s() - t0
        pacing = paced(False)               # the sleeps alone, subtracted: what is left is the puts'
        print(f"{(paced(True) - pacing) / n * 1e6:.2f}", flush=True)
        time.sleep(1.0)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=25000)
    ap.add_argument("--burst", type=int, default=25)
    ap.add_argument("--period-ms", type=float, default=5.0)
    ap.add_argument("--size", type=int, default=213)
    ap.add_argument("--keys", type=int, default=50)
    ap.add_argument("--role", choices=("pub", "sub"), help=argparse.SUPPRESS)
    ap.add_argument("--put", dest="put_mode", choices=("together", "spread"), default="together", help=argparse.SUPPRESS)
    a, rest = ap.parse_known_args(argv)
    if a.role == "sub":
        return subscriber(rest, a.messages)
    if a.role == "pub":
        return publisher(rest, a)
    from vdse.pipeline.testing import Mesh
    from vdse.benchinfo import machine_line
    print("== vdse bench: put_batching (CPU per message, Zenoh put and receipt, loopback peers)")
    print(f"{machine_line()}; {a.messages} messages of {a.size} B on {a.keys} keys, bursts of {a.burst} every "
          f"{a.period_ms:g} ms; load average {os.getloadavg()[0]:.2f}")
    res = {}
    for mode in ("together", "spread"):
        mesh = Mesh(["pub", "sub"])
        common = ["--messages", str(a.messages), "--burst", str(a.burst), "--period-ms", str(a.period_ms),
                  "--size", str(a.size), "--keys", str(a.keys)]
        sub = subprocess.Popen([sys.executable, __file__, "--role", "sub", *common, *mesh.args("sub")],
                               stdout=subprocess.PIPE, text=True)
        assert sub.stdout.readline().strip() == "ready"
        pub = subprocess.run([sys.executable, __file__, "--role", "pub", "--put", mode, *common,
                              *mesh.args("pub")], stdout=subprocess.PIPE, text=True, check=True)
        got, sub_us = sub.communicate(timeout=60)[0].split()
        res[mode] = (float(pub.stdout.split()[-1]), float(sub_us))
        print(f"  {mode:9s} put {res[mode][0]:6.2f} us/msg   receipt {res[mode][1]:6.2f} us/msg   "
              f"({got} of {a.messages} received)")
    print(f"ratio spread / together: put {res['spread'][0] / res['together'][0]:.2f}, "
          f"receipt {res['spread'][1] / res['together'][1]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
