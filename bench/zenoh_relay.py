"""A bare Zenoh relay hop: the reference that `pipeline_latency.py` compares the pipeline's latency with.

    python bench/zenoh_relay.py --in KEY --out KEY --size BYTES [--token KEY] [--queue]
                                              [zenoh flags: -l ENDPOINT -e ENDPOINT ... --no-multicast-scouting]

Subscribes ``--in``, and for every sample publishes on ``--out`` a payload of ``--size`` bytes carrying
the same sample number: no schema check, no core, nothing but one Zenoh receive and one Zenoh put
(reliable, CongestionControl.BLOCK, encoding application/msgpack, as the stages' data publishers).
Three of these chained, sensors -> a -> b -> c, with the sizes of tire_force / state / mu, form the same
4 network hops and 3 processes as the pipeline's critical path (source -> tire_force_rls -> state_ckf ->
mu_sp -> source).

Sample number: an incoming payload that starts with ``VDSR`` carries it as a little-endian uint64 at
bytes 4..12 (relay to relay); anything else is taken as a vdse msgpack map (``seq`` field; the first
hop reads the real ``vdse/<id>/sensors`` messages). The output is ``VDSR`` + seq + zero padding.

``--handoff`` picks how a sample reaches the code that puts (to show what each hand-off costs):

* ``callback`` (default): the put happens in the Zenoh callback, which zenoh-python runs in its own
  Python thread (``Callback(indirect=True)``, the default): the barest relay;
* ``direct``: the same, with ``Callback(indirect=False)``: the callback runs in the Zenoh network thread;
* ``queue``: the callback hands the sample to the main thread through a ``queue.Queue`` (the design of
  ``services/common/runner.py`` before the direct hand-off);
* ``direct-queue``: ``indirect=False`` callback + ``queue.Queue`` + main thread (the runner's design).
"""
from __future__ import annotations

import argparse
import os
import queue
import signal
import struct
import sys
import threading
from pathlib import Path

import msgpack
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from services.common.zconfig import add_config_arguments, get_config_from_args  # noqa: E402

from vdse.pipeline.measure import RELAY_MAGIC as MAGIC  # noqa: E402


def seq_of(payload: bytes) -> int:
    if payload[:4] == MAGIC:
        return struct.unpack_from("<Q", payload, 4)[0]
    return int(msgpack.unpackb(payload, raw=False)["seq"])


def relay_payload(seq: int, size: int) -> bytes:
    head = MAGIC + struct.pack("<Q", seq)
    return head + b"\0" * max(0, size - len(head))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="zenoh_relay", description=__doc__.splitlines()[0])
    add_config_arguments(p)
    p.add_argument("--in", dest="inp", required=True, metavar="KEY")
    p.add_argument("--out", required=True, metavar="KEY")
    p.add_argument("--size", type=int, required=True, help="output payload size [bytes] (>= 12)")
    p.add_argument("--token", default=None, metavar="KEY", help="liveliness token to declare once ready")
    p.add_argument("--handoff", choices=("callback", "direct", "queue", "direct-queue"), default="callback",
                   help="how a sample reaches the put (default: callback)")
    p.add_argument("--queue", action="store_const", const="queue", dest="handoff",
                   help="same as --handoff queue")
    args = p.parse_args(argv)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    from services.common.zconfig import use_edge_runtime
    use_edge_runtime()      # as every vdse process (children inherit it)
    zenoh.init_log_from_env_or("error")
    size = max(12, args.size)
    with zenoh.open(get_config_from_args(args)) as session:
        pub = session.declare_publisher(args.out, encoding=zenoh.Encoding("application/msgpack"),
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        q: queue.Queue = queue.Queue()
        if args.handoff.endswith("queue"):
            def cb(sample):
                q.put(sample.payload.to_bytes())
        else:
            def cb(sample):
                pub.put(relay_payload(seq_of(sample.payload.to_bytes()), size))
        handler = zenoh.handlers.Callback(cb, indirect=not args.handoff.startswith("direct"))
        sub = session.declare_subscriber(args.inp, handler)
        token = session.liveliness().declare_token(args.token) if args.token else None
        print(f"[relay] pid {os.getpid()} {args.inp} -> {args.out} ({size} B, {args.handoff})",
              file=sys.stderr, flush=True)
        while not stop.is_set():
            try:
                data = q.get(timeout=0.05)
            except queue.Empty:
                continue
            pub.put(relay_payload(seq_of(data), size))
        for obj in (token, sub, pub):
            if obj is not None:
                obj.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
