"""`vdse view`: latency of state messages from the bus to a Foxglove WebSocket client, on loopback.

    python bench/view_latency.py [--rate 1000] [--duration 10]

Processes: ``vdse view`` (its own process, a Zenoh peer on 127.0.0.1, WebSocket on a free port); this
bench as the source (a Zenoh peer publishing ``vdse/ego/state`` messages, schema-valid, paced by the wall
clock at ``--rate``, each with its publish time ``time.time()`` in ``t``); the client, a process of its
own (``--same-process``: a thread of the bench) with the headless client of vdse.wsclient (the
`websockets` package) subscribed to ``/vdse/ego/state``. Latency = the client's receive time - the
message's publish time (one machine, one clock); split at the view's receive time (its log time).

Printed: machine and load; messages sent / received; latency p50 / p99 / max; the view's CPU
(utime+stime from /proc over the window) in cores. Target: p99 <= 20 ms, nothing lost.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vdse.pipeline.measure import loadavg, proc_cpu  # noqa: E402
from vdse.benchinfo import git_commit  # noqa: E402

from services.common import schema  # noqa: E402
from services.common.zconfig import free_ports, use_edge_runtime  # noqa: E402
from vdse.pipeline.testing import Mesh  # noqa: E402


def connect_client(port: int, end: float):
    from vdse.wsclient import FoxgloveClient
    while True:
        try:
            return FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=2.0)
        except ConnectionError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def child_client(url: str, n: str, out: str) -> int:
    """The client as a process of its own: connect, subscribe to the state channel once it is advertised
    (the warm-up message, sent before, creates it), take n messages or stop after 10 s without one; write
    them as JSON."""
    client = connect_client(int(url.rsplit(":", 1)[1]), time.monotonic() + 60)
    print("connected", flush=True)
    client.wait_channel("/vdse/ego/state", 60.0)
    client.subscribe("/vdse/ego/state")
    print("subscribed", flush=True)
    got = []
    while len(got) < int(n):
        batch = client.take(int(n) - len(got), 10.0)
        if not batch:
            break
        got += batch
    client.close()
    Path(out).write_text(json.dumps([(lt, tr, p.decode()) for _, lt, tr, p in got]))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--same-process", action="store_true",
                    help="run the client in this process (a thread) instead of a process of its own")
    ap.add_argument("--child-client", nargs=3, metavar=("URL", "N", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--view-arg", action="append", default=[], help="extra flag for vdse view (repeatable)")
    a = ap.parse_args()
    if a.child_client:
        return child_client(*a.child_client)
    import zenoh

    use_edge_runtime()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, python "
          f"{platform.python_version()}, load {loadavg()}, code {git_commit()}")
    mesh = Mesh(["bench", "view"])
    port = free_ports(1)[0]
    view = subprocess.Popen([sys.executable, "-m", "vdse.cli", "view", "--port", str(port), "--vehicle-id", "ego",
                             *a.view_arg, *mesh.args("view")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)
    n = int(round(a.rate * a.duration))
    base = schema.synthetic_inputs(["state"])
    try:
        with zenoh.open(mesh.config("bench")) as session:
            pub = session.declare_publisher(schema.key("ego", "state"), congestion_control=zenoh.CongestionControl.BLOCK,
                                            reliability=zenoh.Reliability.RELIABLE)
            end = time.monotonic() + 60
            while not pub.matching_status.matching:
                if time.monotonic() > end or view.poll() is not None:
                    print("vdse view did not come up", view.communicate(timeout=5), file=sys.stderr)
                    return 1
                time.sleep(0.05)
            if a.same_process:
                client = connect_client(port, end)
                pub.put(schema.encode("state", {**base, "t": time.time()}, seq=0, stage="state_ckf", run="warm"))
                client.wait_channel("/vdse/ego/state")
                client.subscribe("/vdse/ego/state")
            else:
                out_file = Path(tempfile.mkdtemp(prefix="vdse_view_lat_")) / "client.json"
                child = subprocess.Popen([sys.executable, __file__, "--child-client", f"ws://127.0.0.1:{port}", str(n),
                                          str(out_file)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                while child.stdout.readline().strip() != "connected":
                    if child.poll() is not None:
                        raise RuntimeError("client process failed")
                pub.put(schema.encode("state", {**base, "t": time.time()}, seq=0, stage="state_ckf", run="warm"))
                if child.stdout.readline().strip() != "subscribed":
                    raise RuntimeError("client process did not subscribe")
            time.sleep(0.5)
            c0, w0 = proc_cpu(view.pid), time.monotonic()
            t_start = time.monotonic()
            for k in range(n):
                d = t_start + k / a.rate - time.monotonic()
                if d > 0:
                    time.sleep(d)
                pub.put(schema.encode("state", {**base, "t": time.time(), "vx": 10.0 + k * 1e-4}, seq=k,
                                      stage="state_ckf", run="bench"))
            pace = (time.monotonic() - t_start) / max(n, 1)
            time.sleep(0.5)                     # the last messages reach the client
            c1, w1 = proc_cpu(view.pid), time.monotonic()
            if a.same_process:
                got = [(lt, tr, p) for _, lt, tr, p in client.take(n, 10.0)]
                client.close()
            else:
                child.communicate(timeout=60)
                got = [(lt, tr, p.encode()) for lt, tr, p in json.loads(out_file.read_text())]
    finally:
        if view.poll() is None:
            view.send_signal(signal.SIGINT)
        out, err = view.communicate(timeout=30)
    lat, hop_bus, hop_ws = [], [], []
    seqs = set()
    for log_time, t_recv, payload in got:
        m = json.loads(payload)
        if m.get("run") == "bench":
            seqs.add(m["seq"])
            lat.append(t_recv - m["t"])
            hop_bus.append(log_time / 1e9 - m["t"])        # the view stamps its receive time as log time
            hop_ws.append(t_recv - log_time / 1e9)
    lat_ms = np.array(lat) * 1e3
    lost = n - len(seqs)
    p50, p99, mx = (float(np.percentile(lat_ms, 50)), float(np.percentile(lat_ms, 99)), float(lat_ms.max())) \
        if len(lat_ms) else (float("nan"),) * 3
    print(f"source: {n} state messages at {a.rate:g} Hz ({pace * 1e3:.3f} ms per message achieved)")
    print(f"client: received {len(seqs)} ({lost} lost)")
    print(f"latency bus -> vdse view -> WebSocket client: p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {mx:.2f} ms "
          f"(target p99 <= 20 ms) -> {'PASS' if p99 <= 20 and lost == 0 else 'MISS'}")
    if len(lat_ms):
        for name, h in (("bus -> vdse view (Zenoh)", hop_bus), ("vdse view -> client (SDK, WebSocket)", hop_ws)):
            h = np.array(h) * 1e3
            print(f"  {name}: p50 {np.percentile(h, 50):.2f} ms, p99 {np.percentile(h, 99):.2f} ms, max {h.max():.2f} ms")
        worst = np.argsort(lat_ms)[-20:]
        print(f"worst 20 at message index: {sorted(int(i) for i in worst)}")
    print(f"vdse view CPU: {(c1 - c0) / max(w1 - w0, 1e-9):.3f} cores over {w1 - w0:.1f} s; load {loadavg()}")
    try:
        print(f"vdse view counters: {out.strip().splitlines()[-1]}")
    except IndexError:
        print(f"vdse view printed nothing; stderr: {err[-500:]}")
    from vdse.benchinfo import write_result
    print("figures: " + str(write_result("view_latency", {
        "rate_hz": a.rate, "messages": n, "lost": lost, "latency_ms": {"p50": p50, "p99": p99, "max": mx},
        "view_cores": (c1 - c0) / max(w1 - w0, 1e-9), "target_p99_ms": 20.0},
        "python bench/view_latency.py " + " ".join(sys.argv[1:]))))
    return 0 if (p99 <= 20 and lost == 0) else 1


if __name__ == "__main__":
    sys.exit(main())
