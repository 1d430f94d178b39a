"""Round-trip latency of valid samples while a flood of malformed messages arrives on every input key.

    python bench/flood.py [--rate 100] [--duration 10] [--flood 10000] [--repeat 5] [--poll-ms 0]

Processes (loopback, each a Zenoh peer on its own port connected to every other one, as `vdse run`):

* the three estimator stages ``python -m services.{tire_force_rls,state_ckf,mu_sp} --realtime``;
* this process as the source and the sink: it publishes schema-valid ``vdse/<id>/sensors`` (plain zenoh +
  msgpack) from a simulated log, paced at ``--rate``, and times each sample's ``vdse/<id>/mu`` (one clock);
* a flooder (this file with ``--flooder``, its own process: it must not take the source's CPU) putting
  ``--flood`` malformed messages per second on **each** of the keys the stages read (``sensors``,
  ``tire_force``, ``state``, ``mu``), in bursts every 10 ms, from :func:`vdse.pipeline.faults.malformed`
  (seeded; random bytes, wrong types, missing fields, NaN, out-of-range values, bad version, truncated,
  trailing bytes), each built from a real message of that key.

Phases: warm-up (own run id); ``quiet`` (``--duration`` s, no flood); ``--repeat`` times ``flood``
(``--duration`` s with a fresh flooder running; a new run id each). One flooded phase's p99 on the shared
2-core machine varies by about a factor 2 from run to run (the flooder, the source and three stages share the
cores), so the figure is the p99 of every flooded sample of all repeats pooled, and each repeat's own
figures are listed beside it (``flood_runs``). Printed and written (bench/results/flood.json,
vdse/benchinfo.py): per phase the samples sent, the mu back, round trip p50 / p99 / max [ms]; the flood rate
achieved per key (the slowest repeat's); per stage the peak memory (VmHWM) and CPU during the floods, its
rejected counters. Target (issue 18): flooded p99 <= 20 ms.
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import random
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.common import schema  # noqa: E402
from services.common.logformat import MEASURED  # noqa: E402
from vdse.pipeline.supervisor import proc_cpu  # noqa: E402

STAGES = ("tire_force_rls", "state_ckf", "mu_sp")
KEYS = ("sensors", "tire_force", "state", "mu")
VID = "flood"
TARGET_P99_MS = 20.0


def proc_mem_mb(pid: int) -> dict:
    out = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmHWM", "VmRSS")):
                k, v = line.split(":")
                out[k] = int(v.split()[0]) / 1024
    return out


def _open(config_json: str):
    import zenoh
    conf = zenoh.Config.from_json5(config_json)
    return zenoh.open(conf)


# ------------------------------------------------------------------------------------------- flooder
def flooder(args) -> int:
    """Put ``--flood`` malformed messages per second per key until stdin closes; print what was sent."""
    import zenoh

    from vdse.pipeline import faults
    zenoh.init_log_from_env_or("error")
    bases = json.loads(Path(args.bases).read_text())
    rng = random.Random(args.seed)
    keys = [k for k in args.keys.split(",") if k]
    pool = {k: [faults.malformed(k, bases[k], rng)[0] for _ in range(2000)] for k in keys}
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    sent = {k: 0 for k in keys}
    with _open(args.zconfig) as session:
        pubs = {k: session.declare_publisher(schema.key(VID, k)) for k in keys}
        time.sleep(0.5)
        print("ready", flush=True)
        period = 0.01
        per = max(1, int(round(args.flood * period)))
        t0 = due = time.monotonic()
        i = 0
        while not stop.is_set():
            for k in keys:
                p, pl = pubs[k], pool[k]
                for _ in range(per):
                    p.put(pl[i % len(pl)])
                    i += 1
                sent[k] += per
            due += period
            d = due - time.monotonic()
            if d > 0:
                time.sleep(d)
            elif d < -0.5:
                due = time.monotonic()      # cannot keep up: do not burst to catch up
        dt = time.monotonic() - t0
    print(json.dumps({"sent": sent, "seconds": dt}), flush=True)
    return 0


# ------------------------------------------------------------------------------------------- source/sink
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=100.0, help="valid samples per second (default 100)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per phase (default 10)")
    ap.add_argument("--flood", type=int, default=10_000, help="malformed messages per key per second")
    ap.add_argument("--poll-ms", type=float, default=0.0, help="stages in poll mode (default 0: callbacks)")
    ap.add_argument("--repeat", type=int, default=5, help="flooded phases, each with a fresh flooder (default 5)")
    ap.add_argument("--keys", default=",".join(KEYS), help="keys flooded (default: all four)")
    ap.add_argument("--seed", type=int, default=18)
    ap.add_argument("--out", default=None, help="JSON path (default bench/results/flood.json)")
    ap.add_argument("--flooder", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--bases", help=argparse.SUPPRESS)
    ap.add_argument("--zconfig", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.flooder:
        return flooder(args)

    import tempfile

    import zenoh

    from services.common.zconfig import free_ports, loopback_args, loopback_config
    from services.sensor_sim import core as sim
    from vdse.benchinfo import machine_line, write_result
    from vdse.pipeline import supervisor
    from vdse.pipeline.testing import wait_alive
    zenoh.init_log_from_env_or("error")
    print(machine_line())

    if args.repeat < 1:
        raise SystemExit("--repeat must be >= 1")
    n_needed = int(args.rate * (2 * args.duration + 3)) + 10
    scn = sim.load_scenario("serpentine")
    import dataclasses
    scn = dataclasses.replace(scn, duration=n_needed / args.rate + 0.1)
    log = sim.simulate(scn, rate_hz=args.rate, seed=0)
    rows = [{c: float(log[c][k]) for c in MEASURED} for k in range(len(log["t"]))]

    names = ["bench", "flooder", *STAGES]
    port = dict(zip(names, free_ports(len(names))))

    def zargs(n):
        return loopback_args(port[n], [p for m, p in port.items() if m != n])

    tmp = Path(tempfile.mkdtemp(prefix="vdse_flood_"))
    extra = ["--poll-ms", str(args.poll_ms)] if args.poll_ms else []
    procs = [supervisor.start(s, zargs(s) + ["--vehicle-id", VID, "--realtime"] + extra, tmp / "logs")
             for s in STAGES]
    arrivals: dict[tuple, float] = {}
    last_msgs: dict[str, dict] = {}
    sent_t: dict[tuple, float] = {}
    phases = {}
    fl = None
    try:
        with zenoh.open(loopback_config(port["bench"], [p for m, p in port.items() if m != "bench"])) as session:
            typed = schema._TYPED["mu"]     # the C decoder: this process gets the flood on mu too

            def on_mu(sample):
                t = time.perf_counter()
                data = sample.payload.to_bytes()
                try:
                    m = typed.decode(data)
                    run, seq, stage = m.run, m.seq, m.stage
                except Exception:  # noqa: BLE001 - garbage, or a valid map with extra fields
                    if b"mu_sp" not in data:
                        return
                    try:
                        d = schema.decode("mu", data)
                    except schema.SchemaError:
                        return
                    run, seq, stage = d.get("run"), d["seq"], d["stage"]
                if stage == "mu_sp":
                    arrivals.setdefault((run, seq), t)

            def keep(topic):
                def f(sample):
                    try:
                        last_msgs[topic] = schema.decode(topic, sample.payload.to_bytes())
                    except schema.SchemaError:
                        pass
                return f
            subs = [session.declare_subscriber(schema.key(VID, "mu"), on_mu)]
            subs += [session.declare_subscriber(schema.key(VID, t), keep(t)) for t in ("tire_force", "state", "mu")]
            pub = session.declare_publisher(schema.key(VID, "sensors"), encoding=zenoh.Encoding(schema.ENCODING),
                                            congestion_control=zenoh.CongestionControl.BLOCK,
                                            reliability=zenoh.Reliability.RELIABLE)
            if not wait_alive(session, VID, STAGES, 120):
                raise SystemExit("stages not alive:\n" + "\n".join(p.tail() for p in procs))
            time.sleep(0.5)
            k_next = 0
            latencies: dict[str, list] = {}

            def summary(n, lat):
                a = np.array(lat) if lat else np.array([np.nan])
                return {"sent": n, "back": len(lat), "lost": n - len(lat),
                        "p50_ms": round(float(np.percentile(a, 50)), 2), "p99_ms": round(float(np.percentile(a, 99)), 2),
                        "max_ms": round(float(np.max(a)), 2)}

            def drive(run, seconds):
                nonlocal k_next
                n = int(seconds * args.rate)
                t0 = time.perf_counter()
                ks = []
                for i in range(n):
                    due = t0 + i / args.rate
                    d = due - time.perf_counter()
                    if d > 0:
                        time.sleep(d)
                    k = k_next
                    k_next += 1
                    seq = i
                    sent_t[(run, seq)] = time.perf_counter()
                    pub.put(schema.encode("sensors", rows[k % len(rows)], seq=seq, stage="bench", run=run))
                    ks.append(seq)
                time.sleep(1.0)           # the last samples come back
                lat = [(arrivals[(run, s)] - sent_t[(run, s)]) * 1e3 for s in ks if (run, s) in arrivals]
                latencies[run] = lat
                return summary(n, lat)

            end = time.monotonic() + 180          # the stages load their kernels after their token is up
            while not all(t in last_msgs for t in ("tire_force", "state", "mu")):
                if time.monotonic() > end:
                    raise SystemExit("no output from the stages:\n" + "\n".join(p.tail() for p in procs))
                drive("warmup-" + uuid.uuid4().hex[:6], 1.5)
            drive("warmup-" + uuid.uuid4().hex[:6], 1.5)
            for sub in subs[1:]:          # the bases are known: only mu is listened to from here on
                sub.undeclare()
            subs = subs[:1]
            bases = {"sensors": {**rows[0], "seq": 0, "schema": 1, "stage": "bench", "run": "x"}}
            for t in ("tire_force", "state", "mu"):
                bases[t] = last_msgs[t]
            bpath = tmp / "bases.json"
            bpath.write_text(json.dumps(bases))
            phases["quiet"] = drive("quiet-" + uuid.uuid4().hex[:6], args.duration)
            print("quiet:", phases["quiet"], flush=True)
            runs, floods, cpu_s, wall = [], [], dict.fromkeys(STAGES, 0.0), 0.0
            for r in range(args.repeat):
                fl = subprocess.Popen([sys.executable, __file__, "--flooder", "--flood", str(args.flood),
                                       "--seed", str(args.seed + r), "--bases", str(bpath), "--keys", args.keys,
                                       "--zconfig", _config_json(port, "flooder")],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                      env={**os.environ, "PYTHONPATH": str(REPO)})
                assert fl.stdout.readline().strip() == "ready"
                time.sleep(1.0)               # the flood is established
                cpu0 = {p.name: proc_cpu(p.popen.pid) for p in procs}
                w0 = time.monotonic()
                run = "flood-" + uuid.uuid4().hex[:6]
                runs.append(drive(run, args.duration))
                wall += time.monotonic() - w0
                for p in procs:
                    cpu_s[p.name] += proc_cpu(p.popen.pid) - cpu0[p.name]
                fl_cpu = proc_cpu(fl.pid)
                out, _ = fl.communicate("", timeout=30)
                fl = None
                flood = json.loads(out.strip().splitlines()[-1])
                flood["cpu_s"] = fl_cpu
                floods.append(flood)
                print(f"flood {r + 1} of {args.repeat}:", runs[-1], flush=True)
            pooled = [x for run in latencies if run.startswith("flood-") for x in latencies[run]]
            phases["flood"] = summary(sum(x["sent"] for x in runs), pooled)
            print("flood, all repeats pooled:", phases["flood"], flush=True)
            cpu = {name: round(c / wall, 2) for name, c in cpu_s.items()}
            mem = {p.name: proc_mem_mb(p.popen.pid) for p in procs}
            stats = {}
            for r in session.get(f"vdse/{VID}/stats/*", timeout=5.0):
                if r.ok is not None:
                    st = msgpack.unpackb(r.ok.payload.to_bytes())
                    stats[st["stage"]] = {"rejected": st.get("rejected"), "processed": st.get("processed"),
                                          "received": st.get("received"),
                                          "process": st.get("process"),
                                          "counters": st.get("counters")}
            for s in subs:
                s.undeclare()
    finally:
        if fl is not None and fl.poll() is None:
            fl.kill()
        supervisor.stop_all(procs)
    rate = {k: min(round(f["sent"][k] / f["seconds"]) for f in floods) for k in floods[0]["sent"]}
    figures = {"rate_hz": args.rate, "duration_s": args.duration, "flood_per_key_per_s": args.flood,
               "flood_achieved_per_key_per_s": rate, "poll_ms": args.poll_ms, "repeat": args.repeat,
               "quiet": phases["quiet"], "flood": phases["flood"], "flood_runs": runs,
               "stage_cpu_cores_during_flood": cpu,
               "stage_memory_mb": mem, "stages": stats, "target_p99_ms": TARGET_P99_MS,
               "met": bool(phases["flood"]["p99_ms"] <= TARGET_P99_MS and phases["flood"]["lost"] == 0)}
    print(json.dumps({k: figures[k] for k in ("flood_achieved_per_key_per_s", "stage_cpu_cores_during_flood",
                                               "stage_memory_mb", "met")}, indent=1))
    for s, st in stats.items():
        print(f"{s}: processed {st['processed']}, rejected {sum((st['rejected'] or {}).values())}")
    path = write_result("flood", figures, "python bench/flood.py " + " ".join(sys.argv[1:]), args.out)
    print(f"written {path}")
    return 0


def _config_json(port: dict, name: str) -> str:
    others = [f"tcp/127.0.0.1:{p}" for n, p in port.items() if n != name]
    return json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port[name]}"]},
                       "connect": {"endpoints": others}, "scouting": {"multicast": {"enabled": False}}})


if __name__ == "__main__":
    sys.exit(main())
