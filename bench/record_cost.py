"""`vdse record` beside a real-time pipeline: messages lost (counted in = written) and the recorder's CPU.

    python bench/record_cost.py [--rate 1000] [--duration 10] [--scenario serpentine]

Processes (all on 127.0.0.1, each a Zenoh peer on its own free port connected to every other one, as
`vdse run`): the three estimator stages ``--realtime``, ``vdse record --vehicle-id ego`` attached as a separate
process, and ``sensor_sim --realtime --rate RATE --max-samples N`` started once the stages and the
recorder are up. After the source ends, the stages' counters are read (``vdse status``'s query) and
the recorder is stopped with SIGINT; it prints what it received, wrote and rejected.

Printed: machine and load; per topic the messages the producers published (sensor_sim: N sensors and
N truth; the stages: their ``published`` counters) and what the recorder wrote; the recorder's CPU
(utime+stime from /proc/<pid>/stat) over the source's publishing window, in cores; the file's size.
Targets: lost 0 (written = published on every topic), CPU <= 0.1 core.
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.common import schema  # noqa: E402
from vdse.pipeline import supervisor  # noqa: E402
from vdse.benchinfo import git_commit  # noqa: E402
from vdse.pipeline.measure import loadavg, proc_cpu  # noqa: E402
from vdse.pipeline.testing import Mesh, wait_alive  # noqa: E402

STAGES = supervisor.ESTIMATOR_STAGES


def thread_cpu(pid: int) -> dict[str, float]:
    """utime+stime [s] of each thread of ``pid`` by thread name (summed over threads of one name)."""
    out: dict[str, float] = {}
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/stat") as fh:
                head, rest = fh.read().rsplit(")", 1)
            name = head.split("(", 1)[1]
            f = rest.split()
            out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of samples")
    ap.add_argument("--scenario", default="serpentine")
    ap.add_argument("--stage-arg", action="append", default=[], metavar="FLAG",
                    help="extra flag for the three estimator stages (repeatable), e.g. --stage-arg=--poll-ms=5")
    ap.add_argument("--recorder-env", action="append", default=[], metavar="KEY=VALUE",
                    help="environment of the recorder only (repeatable), e.g. ZENOH_RUNTIME='()' for Zenoh's default runtime")
    ap.add_argument("--router", action="store_true",
                    help="every process a client of one router (deploy/router.py) instead of a full mesh of peers")
    ap.add_argument("--callbacks", action="store_true", help="vdse record --callbacks (exact receive times)")
    ap.add_argument("--floor", choices=("drain", "nodrain"), default=None,
                    help="instead of vdse record, a bare Zenoh subscriber on the same keys that takes every sample "
                         "and drops it (drain) or never takes any (nodrain: Zenoh's own cost of receiving)")
    ap.add_argument("--child-floor", default=None, help=argparse.SUPPRESS)
    ap.add_argument("rest", nargs="*", help=argparse.SUPPRESS)
    ap.add_argument("--keep", action="store_true", help="keep the MCAP file and the logs")
    a = ap.parse_args()
    if a.child_floor:
        return floor_child(a.child_floor, a.rest)
    import zenoh

    from services.common.zconfig import use_edge_runtime
    use_edge_runtime()
    n = int(round(a.duration * a.rate))
    work = Path(tempfile.mkdtemp(prefix="vdse_record_cost_"))
    out = work / "bench.mcap"
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, python "
          f"{platform.python_version()}, load {loadavg()}, code {git_commit()}")
    print(f"zenoh: {'clients of one router' if a.router else 'a full mesh of peers'}")
    print(f"pipeline: {a.scenario} at {a.rate:g} Hz for {a.duration:g} s ({n} samples), realtime, stage "
          f"flags {' '.join(a.stage_arg) or '(none)'}; recorder: vdse record --vehicle-id ego"
          f"{' --callbacks' if a.callbacks else ''} (its own process)")
    mesh = Mesh(["bench", "recorder", *STAGES, "sensor_sim", "router"])
    router = None
    if a.router:
        rport = mesh.port["router"]
        router = subprocess.Popen([sys.executable, str(REPO / "deploy" / "router.py"), "--listen",
                                   f"tcp/127.0.0.1:{rport}"], stdout=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        time.sleep(1.0)
        client_args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{rport}", "--no-multicast-scouting"]
        mesh.args = lambda name: list(client_args)          # noqa: E731 - every process: a client of the router

        def _cfg(name):
            from services.common.zconfig import loopback_config
            return loopback_config(None, [rport], mode="client")
        mesh.config = _cfg
    procs = [supervisor.start(s, mesh.args(s) + ["--vehicle-id", "ego", "--realtime"] + a.stage_arg,
                             work / "logs")
             for s in STAGES]
    if a.floor:
        argv = [sys.executable, __file__, "--child-floor", a.floor, "--", *mesh.args("recorder")]
    else:
        argv = [sys.executable, "-m", "vdse.cli", "record", "--out", str(out), "--vehicle-id", "ego",
                *(["--callbacks"] if a.callbacks else []), *mesh.args("recorder")]
    renv = dict(os.environ, **dict(kv.split("=", 1) for kv in a.recorder_env))
    rec = subprocess.Popen(argv, env=renv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           stdin=subprocess.DEVNULL)
    rc = 0
    try:
        with zenoh.open(mesh.config("bench")) as session:
            if not wait_alive(session, "ego", STAGES, 120.0):
                print("stages not alive", file=sys.stderr)
                return 1
            # the recorder is up when a publisher of ours matches its subscriber
            probe = session.declare_publisher("vdse/ego/mu")
            end = time.monotonic() + 60
            while not probe.matching_status.matching and time.monotonic() < end:
                time.sleep(0.05)
            probe.undeclare()
            sim = supervisor.start("sensor_sim", mesh.args("sensor_sim") + [
                "--vehicle-id", "ego", "--realtime", "--rate", str(a.rate), "--scenario", a.scenario,
                "--max-samples", str(n), "--wait-for", ",".join(STAGES)], work / "logs")
            procs.append(sim)
            c0 = w0 = None
            while sim.alive():          # the publishing window: from the first sample to the end
                if c0 is None and (work / "logs" / "sensor_sim.log").exists() and _started(session):
                    c0, w0, th0 = proc_cpu(rec.pid), time.monotonic(), thread_cpu(rec.pid)
                time.sleep(0.02)
            c1, w1, th1 = proc_cpu(rec.pid), time.monotonic(), thread_cpu(rec.pid)
            if c0 is None:
                c0, w0, th0 = c1, w1, th1
            time.sleep(1.5)                             # the last outputs reach the recorder
            from vdse.pipeline.status import collect
            stats = collect(session, "ego", 2.0).get("ego", {})
        published = {"sensors": n, "truth": n}
        for topic, st in schema.PRODUCER.items():
            if st != "sensor_sim":
                published[topic] = stats.get(st, {}).get("published")
        rec.send_signal(signal.SIGINT)
        so, se = rec.communicate(timeout=60)
        counts = json.loads(so.strip().splitlines()[-1])
        lost_any = False
        print(f"{'topic':<12}{'published':>11}{'written':>10}{'lost':>7}")
        for t in schema.TOPICS:
            p, w = published.get(t), counts["written"].get(t, 0)
            if a.floor == "nodrain":
                w = p
            lost = None if p is None else p - w
            lost_any |= lost != 0
            print(f"{t:<12}{p if p is not None else '?':>11}{w:>10}{lost if lost is not None else '?':>7}")
        print(f"recorder: received {counts['received']}, rejected {counts['rejected']}, dropped {counts['dropped']}; "
              f"liveliness changes {counts['written'].get('alive', 0)}")
        cores = (c1 - c0) / max(w1 - w0, 1e-9)
        print(f"recorder CPU over the publishing window ({w1 - w0:.1f} s): {c1 - c0:.2f} s = {cores:.3f} cores "
              f"(target <= 0.1) -> {'PASS' if cores <= 0.1 else 'MISS'}")
        by_thread = {k: v - th0.get(k, 0.0) for k, v in th1.items()}
        print("recorder CPU by thread: " + ", ".join(f"{k} {v / max(w1 - w0, 1e-9):.3f}" for k, v in
                                                     sorted(by_thread.items(), key=lambda kv: -kv[1]) if v > 0))
        print(f"lost: {'none' if not lost_any else 'SOME'} (target 0) -> {'PASS' if not lost_any else 'MISS'}")
        print(f"file: {out.stat().st_size / 1e6:.1f} MB, {sum(counts['written'].values())} messages; load {loadavg()}")
        rc = 0 if (cores <= 0.1 and not lost_any) else 1
        from vdse.benchinfo import write_result
        print("figures: " + str(write_result("record_cost", {
            "rate_hz": a.rate, "duration_s": a.duration, "router": bool(a.router), "published": published,
            "written": dict(counts["written"]), "lost_any": bool(lost_any), "recorder_cores": cores,
            "target_cores": 0.1}, "python bench/record_cost.py " + " ".join(sys.argv[1:]))))
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.communicate()
        supervisor.stop_all(procs)
        if router is not None:
            router.send_signal(signal.SIGINT)
            router.wait(10)
        if not a.keep:
            import shutil
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"kept {work}")
    return rc


def floor_child(mode: str, zargs: list[str]) -> int:
    """A bare subscriber of vdse/ego/<topic> (ring channels), for --floor; prints counts like vdse record."""
    import threading

    import zenoh

    from services.common.zconfig import add_config_arguments, get_config_from_args, use_edge_runtime
    use_edge_runtime()
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    conf = get_config_from_args(p.parse_args(zargs))
    stop = threading.Event()
    for sg in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sg, lambda *_: stop.set())
    n = {t: 0 for t in schema.TOPICS}
    with zenoh.open(conf) as session:
        subs = [(t, session.declare_subscriber(schema.key("ego", t), zenoh.handlers.RingChannel(200_000)))
                for t in schema.TOPICS]
        while not stop.wait(0.01):
            if mode == "drain":
                for t, sub in subs:
                    while (smp := sub.try_recv()) is not None:
                        smp.payload.to_bytes()
                        n[t] += 1
    print(json.dumps({"received": n, "written": n if mode == "drain" else {}, "rejected": {}, "dropped": {}}))
    return 0


def _started(session) -> bool:
    """True once the source's liveliness token is up (it publishes right after the stages are seen)."""
    for r in session.liveliness().get("vdse/ego/alive/sensor_sim", timeout=0.2):
        if r.ok is not None:
            return True
    return False


if __name__ == "__main__":
    sys.exit(main())
