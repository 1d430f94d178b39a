"""What a busy zenoh-python callback costs: samples dropped while a subscriber's callback thread is stalled.

    python bench/callback_stall.py [--stall 1.0] [--rate 1000] [--samples 2000] [--hold-gil]

Three peers on loopback: A publishes ``--samples`` samples at ``--rate`` (reliable, BLOCK); B's callback
stalls once for ``--stall`` s on the first sample, then re-publishes every sample it gets; C counts what B
re-publishes. Prints how many samples B and C received. With ``time.sleep`` as the stall (the GIL
released, as a core waiting on I/O or a lock) zenoh-python's per-subscriber channel fills and drops
samples; ``--hold-gil`` stalls in a C-level call that keeps the GIL. This is why a stage's callback
thread processes inputs for a short budget only (services/common/dispatch.py, Dispatch.pump) and why
each stage warms its core up before inputs flow.
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import zenoh  # noqa: E402

from services.common.zconfig import free_ports, loopback_config, use_edge_runtime  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stall", type=float, default=1.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--hold-gil", action="store_true")
    args = ap.parse_args(argv)
    use_edge_runtime()

    def stall(s):
        if args.hold_gil:
            end = time.time() + s
            while time.time() < end:
                re.match(r"(a+)+$", "a" * 22 + "b")      # one C call of ~0.1 s that keeps the GIL
        else:
            time.sleep(s)

    p = free_ports(3)
    got_b, got_c = [], []
    kw = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
    with zenoh.open(loopback_config(p[0], [])) as a, zenoh.open(loopback_config(p[1], [p[0]])) as b, \
            zenoh.open(loopback_config(p[2], [p[0], p[1]])) as c:
        pub_b = b.declare_publisher("bench/stall/out", **kw)
        first = [True]

        def on_b(sample):
            if first[0]:
                first[0] = False
                stall(args.stall)
            got_b.append(1)
            pub_b.put(sample.payload.to_bytes())
        sub_b = b.declare_subscriber("bench/stall/in", on_b)
        sub_c = c.declare_subscriber("bench/stall/out", lambda s: got_c.append(1))
        time.sleep(1.5)
        pub_a = a.declare_publisher("bench/stall/in", **kw)
        t0 = time.perf_counter()
        for i in range(args.samples):
            while time.perf_counter() < t0 + i / args.rate:
                time.sleep(0.0002)
            pub_a.put(b"x" * 250)
        time.sleep(2.0 + args.stall)
        for o in (sub_b, sub_c, pub_a, pub_b):
            o.undeclare()
    during = min(args.samples, int(args.stall * args.rate))
    print(f"stall {args.stall:g} s ({'GIL held' if args.hold_gil else 'GIL released'}) at {args.rate:g} Hz: "
          f"B received {len(got_b)} of {args.samples}, C {len(got_c)}; "
          f"{args.samples - len(got_b)} lost of the ~{during} that arrived during the stall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
