"""End-to-end latency, loss, CPU and memory of the distributed pipeline in real time, vs. a bare Zenoh relay.

    python bench/pipeline_latency.py [--rate 1000] [--duration 60] [--scenario serpentine]
                                                   [--drain-timeout 10] [--filter asrckf] [--method sp]
                                                   [--no-relay] [--relay-handoff MODE] [--no-cache]
                                                   [--numba] [--stage-arg 'state_ckf:--core MODULE:CALLABLE' ...]

Processes (all on 127.0.0.1, each a Zenoh peer listening on its own free port and connected to every
other one, multicast scouting off, as `vdse run` and tests/test_pipeline.py):

* the three estimator stages ``python -m services.{tire_force_rls,state_ckf,mu_sp} --realtime``;
* this bench process as the source (it replaces sensor_sim, so that the publish time and the mu arrival
  time are read from one clock, ``time.perf_counter`` of this process): it publishes schema-valid
  ``vdse/<id>/sensors`` messages (plain zenoh + msgpack, reliable, CongestionControl.BLOCK) from a log
  simulated beforehand (``services.sensor_sim.core.simulate`` at ``--rate``; cached in
  ``$TMPDIR/vdse_bench/``), paced by the wall clock at ``--rate``, and subscribes ``vdse/<id>/mu``;
* the reference: three ``bench/zenoh_relay.py`` processes chained ``vdse/<id>/sensors -> a -> b -> c``
  (keys ``bench/<id>/relay/{a,b,c}``) forwarding payloads of the measured tire_force / state / mu sizes.
  They get the very same sensor messages in the same run (same load, same clock), so the ratio
  pipeline / relay is the pipeline's own overhead over Zenoh's.

Phases: start and wait for the stages' liveliness; warm-up (0.5 s of samples, own run id; records the
tire_force / state / mu payload sizes); start the relays with those sizes; a second short warm-up through
both paths; the measured run (new run id: the stages reset their cores, the filter starts at seq 0);
then a drain: wait until every mu is back, or no mu came for ``--idle`` s, or ``--drain-timeout`` s passed
(the stages may not keep up: the state filter costs ~2 ms per sample in CPython, so at 1 kHz a backlog
builds up and is reported, never waited for without bound).

Printed: machine (CPU, load average before/after), code version; pacing of the source; samples published,
mu back by the end of publishing (backlog) and after the drain, lost (no mu within the drain); latency
sensors publish -> mu arrival p50 / p99 / max (and the same for the relay), ratio; per stage CPU time
(utime+stime from /proc/<pid>/stat) during the publishing window, as cores and per processed sample,
and over publish + drain; peak memory (VmHWM from /proc/<pid>/status); the stages' own counters
(processed, lost, late). Targets: lost 0, p50 <= 1 ms, p99 <= 3 ms, ratio <= 1.5, CPU <= 1 core.
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import dataclasses
import math
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from estimator_cost import cpu_model, git_state  # noqa: E402  (one machine line for every bench)

from services.common import schema  # noqa: E402
from services.common.logformat import MEASURED  # noqa: E402

STAGES = ("tire_force_rls", "state_ckf", "mu_sp")
TARGETS = {"p50_ms": 1.0, "p99_ms": 3.0, "ratio": 1.5, "cores": 1.0}
CLK_TCK = os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------- machine / code
def loadavg() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "?"


def cpu_times() -> dict[str, float]:
    """Machine-wide CPU seconds (all cpus) by kind, from the first line of /proc/stat."""
    try:
        v = [int(x) for x in open("/proc/stat").readline().split()[1:9]]
    except (OSError, ValueError):
        return {}
    return dict(zip(("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal"),
                    (x / CLK_TCK for x in v)))


def machine_share(a: dict, b: dict, wall: float) -> str:
    """What the whole machine did between two cpu_times(): busy / idle / steal, in cores."""
    if not a or not b or wall <= 0:
        return "machine: ?"
    d = {k: b[k] - a[k] for k in a}
    busy = sum(d[k] for k in ("user", "nice", "system", "irq", "softirq"))
    return (f"machine over the run: busy {busy / wall:.2f} cores, idle {(d['idle'] + d['iowait']) / wall:.2f}, "
            f"steal {d['steal'] / wall:.2f} (of {os.cpu_count()})")




def machine() -> str:
    cpu = cpu_model()
    try:
        from importlib.metadata import version
        zv = version("eclipse-zenoh")
    except Exception:  # noqa: BLE001
        zv = "?"
    return (f"cpu: {cpu} ({os.cpu_count()} logical cpus)\n"
            f"python {platform.python_version()} ({platform.python_implementation()}), numpy {np.__version__}, "
            f"eclipse-zenoh {zv}, msgpack {'.'.join(map(str, msgpack.version))}\n{git_state()}\n"
            f"ZENOH_RUNTIME={os.environ.get('ZENOH_RUNTIME') or '(unset: vdse sets services.common.zconfig.EDGE_RUNTIME)'}")


# ---------------------------------------------------------------- /proc
class ProcWatch:
    """utime+stime [s] and VmHWM / VmRSS [MiB] of one pid, from /proc."""

    def __init__(self, name: str, pid: int):
        self.name, self.pid = name, pid
        self.marks: dict[str, float] = {}
        self.hwm_mib = float("nan")

    def cpu(self) -> float:
        try:
            with open(f"/proc/{self.pid}/stat") as fh:
                rest = fh.read().rsplit(")", 1)[1].split()
            return (int(rest[11]) + int(rest[12])) / CLK_TCK      # fields 14, 15: utime, stime
        except (OSError, IndexError, ValueError):
            return float("nan")

    def mark(self, label: str) -> None:
        self.marks[label] = self.cpu()

    def read_hwm(self) -> float:
        try:
            for line in open(f"/proc/{self.pid}/status"):
                if line.startswith("VmHWM:"):
                    self.hwm_mib = int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return self.hwm_mib

    def between(self, a: str, b: str) -> float:
        return self.marks.get(b, float("nan")) - self.marks.get(a, float("nan"))


# ---------------------------------------------------------------- source log and payloads
def source_log(scenario: str, rate: float, duration: float, use_cache: bool = True) -> dict[str, np.ndarray]:
    """MEASURED columns of ``scenario`` simulated at ``rate`` for ``duration`` s (cached as npz)."""
    p = Path(tempfile.gettempdir()) / "vdse_bench" / f"{Path(scenario).stem}_{rate:g}hz_{duration:g}s_seed0.npz"
    if use_cache and p.exists():
        with np.load(p) as z:
            if all(k in z for k in MEASURED):
                return {k: z[k] for k in MEASURED}
    from services.sensor_sim import core as sim
    scn = sim.load_scenario(scenario)
    if hasattr(scn, "duration") and abs(scn.duration - duration) > 1e-9:
        scn = dataclasses.replace(scn, duration=float(duration))
    t0 = time.perf_counter()
    log = sim.simulate(scn, rate_hz=rate, seed=0)
    print(f"simulated {scenario} at {rate:g} Hz for {duration:g} s in {time.perf_counter() - t0:.1f} s "
          f"(cached in {p})", flush=True)
    cols = {k: np.asarray(log[k], dtype=float) for k in MEASURED}
    p.parent.mkdir(parents=True, exist_ok=True)
    np.savez(p, **cols)
    return cols


def sensor_payloads(cols: dict[str, np.ndarray], n: int, run_id: str, first: int = 0) -> list[bytes]:
    """Schema-checked sensors messages of rows first..first+n-1 (seq 0..n-1), encoded with plain msgpack."""
    out = []
    m = len(cols["t"])
    for k in range(n):
        i = (first + k) % m
        row = {c: float(cols[c][i]) for c in MEASURED}
        row["t"] = float(k) * float(cols["t"][1] - cols["t"][0]) if m > 1 else 0.0
        msg = schema.make_message("sensors", row, seq=k, stage="bench_source", run=run_id, impl="bench:log")
        schema.validate("sensors", msg)
        out.append(msgpack.packb(msg, use_bin_type=True, use_single_float=False))
    return out


# ---------------------------------------------------------------- zenoh helpers
def data_publisher(session, key: str):
    import zenoh
    return session.declare_publisher(key, encoding=zenoh.Encoding("application/msgpack"),
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


class Arrivals:
    """A subscriber callback that only timestamps and keeps the payload (decoded after the run)."""

    def __init__(self, with_key: bool = False):
        self.items: list = []
        self.with_key = with_key

    def __call__(self, sample) -> None:
        t = time.perf_counter()
        if self.with_key:
            self.items.append((t, str(sample.key_expr), sample.payload.to_bytes()))
        else:
            self.items.append((t, sample.payload.to_bytes()))

    def __len__(self) -> int:
        return len(self.items)


def wait_alive(session, key: str, names, timeout: float, procs=()) -> None:
    end = time.monotonic() + timeout
    seen: set[str] = set()
    while time.monotonic() < end:
        for p in procs:
            if not p.alive():
                raise RuntimeError(f"{p.name} died (exit {p.popen.returncode}):\n{p.tail()}")
        seen = set()
        for r in session.liveliness().get(key, timeout=0.5):
            if r.ok is not None:
                seen.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
        if set(names) <= seen:
            return
        time.sleep(0.1)
    raise RuntimeError(f"not alive after {timeout} s: {sorted(set(names) - seen)}")


def paced_publish(items, rate: float, t_pub: np.ndarray | None = None,
                  tick: float = 0.0) -> tuple[np.ndarray, float, float]:
    """Publish ``items`` = [(publisher, payload)] at ``rate`` items/s by the wall clock (sleep, no spin:
    the machine has 2 cores). Returns (publish times, t0, t_end); item i is put at t0 + i/rate or, when
    late, at once (never skipped); with ``tick`` > 0 [s], at the start of the tick it falls in (the items
    of one tick back to back). The time is read just before ``put``."""
    n = len(items)
    t_pub = np.empty(n) if t_pub is None else t_pub
    t0 = time.perf_counter() + 0.01
    period = 1.0 / rate
    for i, (pub, payload) in enumerate(items):
        due = i * period if tick <= 0.0 else math.floor(i * period / tick) * tick
        delay = t0 + due - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        t_pub[i] = time.perf_counter()
        pub.put(payload)
    return t_pub, t0, time.perf_counter()


def drain(count_fn, want: int, idle: float, limit: float) -> float:
    """Wait until count_fn() >= want, or no progress for ``idle`` s, or ``limit`` s; returns the time waited."""
    t0 = time.monotonic()
    last, last_change = -1, t0
    while time.monotonic() - t0 < limit:
        c = count_fn()
        if c >= want:
            break
        if c != last:
            last, last_change = c, time.monotonic()
        elif time.monotonic() - last_change > idle:
            break
        time.sleep(0.02)
    return time.monotonic() - t0


def first_arrival(items, n: int, decode_seq, run_id: str | None = None) -> np.ndarray:
    """First arrival time per seq (NaN: never), from Arrivals.items [(t, payload)]."""
    out = np.full(n, np.nan)
    for t, payload in items:
        seq, run = decode_seq(payload)
        if run_id is not None and run != run_id:
            continue
        if 0 <= seq < n and np.isnan(out[seq]):
            out[seq] = t
    return out


def vdse_seq(payload: bytes):
    m = msgpack.unpackb(payload, raw=False)
    return int(m["seq"]), m.get("run")


def relay_seq(payload: bytes):
    from zenoh_relay import seq_of
    return seq_of(payload), None


def pct_ms(lat_s: np.ndarray) -> dict[str, float]:
    v = lat_s[~np.isnan(lat_s)] * 1e3
    if not len(v):
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan"), "min": float("nan")}
    return {"n": int(len(v)), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max()), "min": float(v.min())}


def fmt_lat(d: dict) -> str:
    return f"p50 {d['p50']:9.3f} ms   p99 {d['p99']:9.3f} ms   max {d['max']:9.3f} ms   (n={d['n']})"


def verdict(ok: bool) -> str:
    return "ok" if ok else "MISSED"


def start_relay(name, mesh, kin, kout, size, vid, logs, handoff="callback"):
    """bench/zenoh_relay.py (a script, not a package module) as a process, output to logs/<name>.log."""
    from vdse.pipeline import supervisor
    argv = [sys.executable, str(REPO / "bench" / "zenoh_relay.py"), *mesh.args(name), "--in", kin, "--out", kout,
            "--size", str(size), "--token", f"bench/{vid}/alive/{name}"] + ["--handoff", handoff]
    fh = open(logs / f"{name}.log", "ab")
    pop = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                           env=dict(os.environ, PYTHONUNBUFFERED="1"))
    fh.close()
    return supervisor.Proc(name, pop, logs / f"{name}.log", argv)


def parse_stage_args(items) -> dict[str, list[str]]:
    """``--stage-arg STAGE:ARGS`` (repeatable) -> {stage: [args]}, e.g. 'state_ckf:--core mod:factory'."""
    import shlex
    out: dict[str, list[str]] = {}
    for it in items or []:
        stage, _, rest = it.partition(":")
        if stage not in STAGES:
            raise SystemExit(f"--stage-arg {it!r}: stage must be one of {', '.join(STAGES)}")
        out.setdefault(stage, []).extend(shlex.split(rest))
    return out


def add_stage_arg_option(ap) -> None:
    ap.add_argument("--stage-arg", action="append", default=[], metavar="STAGE:ARGS",
                    help="extra flags for one stage, e.g. 'state_ckf:--core MODULE:CALLABLE' (repeatable)")


# ---------------------------------------------------------------- --numba: the services' own --backend numba
STAGE_NAMES = ("tire_force_rls", "state_ckf", "mu_sp")


def numba_args(extra: dict[str, list[str]]) -> dict[str, list[str]]:
    """Add ``--backend numba`` to every stage (numba must be installed)."""
    import numba  # noqa: F401 - fail here, not in three stage processes
    for st in STAGE_NAMES:
        extra.setdefault(st, []).extend(["--backend", "numba"])
    return extra


def add_numba_option(ap) -> None:
    ap.add_argument("--numba", action="store_true",
                    help="run the stages with --backend numba (the kernels of services/<stage>/fast.py)")


def start_stages(mesh, vid: str, logs: Path, extra: dict[str, list[str]] | None = None):
    from vdse.pipeline import supervisor
    env = dict(os.environ)     # `bench.pipeline_latency` importable by the stages (for --numba)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    procs = []
    for s in STAGES:
        procs.append(supervisor.start(s, mesh.args(s) + ["--vehicle-id", vid, "--realtime"]
                                      + (extra or {}).get(s, []), logs, env=env))
    return procs


# ---------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz] (default 1000)")
    ap.add_argument("--duration", type=float, default=60.0, help="measured run [s] (default 60)")
    ap.add_argument("--scenario", default="serpentine")
    ap.add_argument("--filter", choices=("asrckf", "srckf"), default="asrckf")
    ap.add_argument("--method", choices=("sp", "ss"), default="sp")
    ap.add_argument("--drain-timeout", type=float, default=10.0, help="max wait for the backlog [s]")
    ap.add_argument("--idle", type=float, default=3.0, help="drain ends when no mu came for this long [s]")
    ap.add_argument("--no-relay", action="store_true", help="skip the bare Zenoh relay reference")
    ap.add_argument("--relay-handoff", default="callback",
                    choices=("callback", "direct", "queue", "direct-queue"),
                    help="how the reference relays hand a sample to their put (bench/zenoh_relay.py --handoff)")
    ap.add_argument("--relay-queue", action="store_const", const="queue", dest="relay_handoff",
                    help="same as --relay-handoff queue")
    ap.add_argument("--no-cache", action="store_true", help="re-simulate the source log")
    ap.add_argument("--vehicle-id", default="bench")
    add_stage_arg_option(ap)
    add_numba_option(ap)
    args = ap.parse_args(argv)
    extra = parse_stage_args(args.stage_arg)
    if args.numba:
        numba_args(extra)

    import zenoh
    from vdse.pipeline import supervisor
    from vdse.pipeline.status import collect
    from vdse.pipeline.testing import Mesh

    print("== vdse bench: pipeline_latency (real time, 3 stage processes + this source, loopback Zenoh)")
    print(machine())
    load_before = loadavg()
    print(f"load average (1/5/15 min) at start: {load_before}")
    rate, vid = args.rate, args.vehicle_id
    n = int(round(args.rate * args.duration))
    cols = source_log(args.scenario, rate, args.duration, not args.no_cache)
    if len(cols["t"]) < n:
        print(f"note: the log has {len(cols['t'])} samples < {n}; it is repeated (t continues)")
    n_warm = max(20, int(0.5 * rate))
    warm_run, warm2_run, run_id = (uuid.uuid4().hex[:12] for _ in range(3))
    warm = sensor_payloads(cols, n_warm, warm_run, first=0)
    warm2 = sensor_payloads(cols, n_warm, warm2_run, first=0)
    payloads = sensor_payloads(cols, n, run_id, first=0)
    print(f"source: {args.scenario}, {n} samples at {rate:g} Hz ({args.duration:g} s), sensors payload "
          f"{len(payloads[0])} B; filter {args.filter}, friction {args.method}")

    logs = Path(tempfile.mkdtemp(prefix="pipeline_latency_", dir=Path(tempfile.gettempdir())))
    names = ("bench",) + STAGES + (("relay_a", "relay_b", "relay_c") if not args.no_relay else ())
    mesh = Mesh(names)
    from services.common.zconfig import use_edge_runtime
    use_edge_runtime()      # as every vdse process (children inherit it)
    zenoh.init_log_from_env_or("error")
    extra.setdefault("state_ckf", []).extend(["--filter", args.filter])
    extra.setdefault("mu_sp", []).extend(["--method", args.method])
    if args.stage_arg or args.numba:
        print(f"stage flags: {extra}")
    procs = start_stages(mesh, vid, logs, extra)
    relays = []
    watches: list[ProcWatch] = [ProcWatch(p.name, p.popen.pid) for p in procs]
    me = ProcWatch("bench (source)", os.getpid())
    try:
        with zenoh.open(mesh.config("bench")) as session:
            pub = data_publisher(session, schema.key(vid, "sensors"))
            mu = Arrivals()
            sub_mu = session.declare_subscriber(schema.key(vid, "mu"), mu)
            sizes: dict[str, list[int]] = {"tire_force": [], "state": [], "mu": []}

            def size_cb(topic):
                return lambda s: sizes[topic].append(len(s.payload.to_bytes()))
            size_subs = [session.declare_subscriber(schema.key(vid, t), size_cb(t)) for t in ("tire_force", "state")]
            wait_alive(session, f"vdse/{vid}/alive/*", STAGES, 60.0, procs)
            # warm-up 1: stage imports/JIT-free paths, payload sizes
            paced_publish([(pub, b) for b in warm], rate)
            drain(lambda: len(mu), n_warm, 3.0, 30.0)
            for s in size_subs:
                s.undeclare()
            sizes["mu"] = [len(p) for _, p in mu.items]
            size = {k: int(statistics.median(v)) if v else 64 for k, v in sizes.items()}
            print(f"warm-up: {len(mu)} of {n_warm} mu back; payload sizes tire_force {size['tire_force']} B, "
                  f"state {size['state']} B, mu {size['mu']} B")
            relay_arr = Arrivals()
            if not args.no_relay:
                chain = [(schema.key(vid, "sensors"), f"bench/{vid}/relay/a", size["tire_force"], "relay_a"),
                         (f"bench/{vid}/relay/a", f"bench/{vid}/relay/b", size["state"], "relay_b"),
                         (f"bench/{vid}/relay/b", f"bench/{vid}/relay/c", size["mu"], "relay_c")]
                for kin, kout, sz, name in chain:
                    relays.append(start_relay(name, mesh, kin, kout, sz, vid, logs, args.relay_handoff))
                watches += [ProcWatch(r.name, r.popen.pid) for r in relays]
                sub_relay = session.declare_subscriber(f"bench/{vid}/relay/c", relay_arr)
                wait_alive(session, f"bench/{vid}/alive/*", [r.name for r in relays], 30.0, relays)
            # warm-up 2: both paths
            mu.items.clear()
            paced_publish([(pub, b) for b in warm2], rate)
            drain(lambda: min(len(mu), len(relay_arr) if relays else n_warm), n_warm, 3.0, 30.0)
            time.sleep(0.2)
            mu.items.clear()
            relay_arr.items.clear()

            # measured run
            stats0 = collect(session, vid, 2.0).get(vid, {})
            ct0 = cpu_times()
            print(f"run: publishing {n} samples for {args.duration:g} s ...", flush=True)
            for w in watches + [me]:
                w.mark("start")
            t_pub, t0, t_end = paced_publish([(pub, b) for b in payloads], rate)
            for w in watches + [me]:
                w.mark("published")
            pub_wall = t_end - t0
            back_at_end = len({vdse_seq(p)[0] for _, p in list(mu.items)})
            relay_at_end = len(relay_arr)
            waited = drain(lambda: min(len(mu), len(relay_arr) if relays else n), n, args.idle, args.drain_timeout)
            for w in watches + [me]:
                w.mark("drained")
                w.read_hwm()
            ct1 = cpu_times()
            run_wall = pub_wall + waited
            stats = collect(session, vid, 2.0).get(vid, {})
            load_after = loadavg()
            sub_mu.undeclare()
            if relays:
                sub_relay.undeclare()
    except RuntimeError as e:
        print(f"pipeline_latency: error: {e}", file=sys.stderr)
        return 1
    finally:
        supervisor.stop_all(procs + relays)

    # ---------------------------------------------------------------- report
    t_mu = first_arrival(list(mu.items), n, vdse_seq, run_id)
    lat = t_mu - t_pub
    got = int(np.sum(~np.isnan(t_mu)))
    lost = n - got
    late_pub = (t_pub - (t0 + np.arange(n) / rate)) * 1e3
    print()
    print(f"source pacing: {n} samples in {pub_wall:.3f} s (target {n / rate:.3f} s); put later than "
          f"schedule p50 {np.percentile(late_pub, 50):.3f} ms, p99 {np.percentile(late_pub, 99):.3f} ms, "
          f"max {late_pub.max():.3f} ms")
    print(f"samples: published {n}; mu back by the end of publishing {back_at_end} "
          f"(backlog {n - back_at_end}); after the drain ({waited:.1f} s, limit {args.drain_timeout:g} s) "
          f"{got}; lost {lost} [target 0: {verdict(lost == 0)}]")
    if lost:
        miss = np.flatnonzero(np.isnan(t_mu))
        print(f"  seqs without mu: {len(miss)} (first {miss[0]}, last {miss[-1]}); "
              f"mu throughput during publishing {back_at_end / pub_wall:.1f} /s vs. {rate:g} /s offered")
    lp = pct_ms(lat)
    print(f"latency sensors put -> mu arrival: {fmt_lat(lp)}")
    print(f"  targets p50 <= {TARGETS['p50_ms']} ms: {verdict(lp['p50'] <= TARGETS['p50_ms'])}, "
          f"p99 <= {TARGETS['p99_ms']} ms: {verdict(lp['p99'] <= TARGETS['p99_ms'])}")
    if n > 10 * rate:
        first = pct_ms(lat[: int(rate)])
        print(f"  first 1 s only:                  {fmt_lat(first)}")
    if relays:
        t_rc = first_arrival(list(relay_arr.items), n, relay_seq)
        rl = pct_ms(t_rc - t_pub)
        rlost = int(np.sum(np.isnan(t_rc)))
        print(f"bare Zenoh 3-hop relay (same messages, same run; {relay_at_end} back by the end of publishing, "
              f"lost {rlost}):")
        print(f"  latency sensors put -> relay c:  {fmt_lat(rl)}")
        r50, r99 = lp["p50"] / rl["p50"], lp["p99"] / rl["p99"]
        print(f"  ratio pipeline / relay: p50 {r50:.2f}, p99 {r99:.2f} "
              f"[target <= {TARGETS['ratio']}: {verdict(max(r50, r99) <= TARGETS['ratio'])}]")
    print()
    print(f"{'process':<16}{'pid':>8}{'CPU s pub':>11}{'cores pub':>11}{'CPU s +drain':>14}"
          f"{'processed':>11}{'ms CPU/sample':>15}{'VmHWM MiB':>11}  counters")
    tot_pub = tot_all = 0.0
    for w in watches + [me]:
        c_pub, c_all = w.between("start", "published"), w.between("start", "drained")
        st = stats.get(w.name, {})
        processed = st.get("processed")
        if processed is not None:
            processed -= stats0.get(w.name, {}).get("processed", 0)
        per = f"{1e3 * c_all / processed:.3f}" if processed else "-"
        cnt = {k: v - stats0.get(w.name, {}).get("counters", {}).get(k, 0)
               for k, v in st.get("counters", {}).items()}
        cstr = (f"lost={cnt.get('lost', 0)} late={cnt.get('late', 0)} rejected={st.get('rejected', {}) or 0}"
                if st else "")
        print(f"{w.name:<16}{w.pid:>8}{c_pub:>11.2f}{c_pub / pub_wall:>11.3f}{c_all:>14.2f}"
              f"{str(processed if processed is not None else '-'):>11}{per:>15}{w.hwm_mib:>11.1f}  {cstr}")
        if w.name in STAGES:
            tot_pub += c_pub
            tot_all += c_all
    print(f"{'services total':<16}{'':>8}{tot_pub:>11.2f}{tot_pub / pub_wall:>11.3f}{tot_all:>14.2f}"
          f"   [target <= {TARGETS['cores']} core during publishing: {verdict(tot_pub / pub_wall <= TARGETS['cores'])}]")
    print(f"  (CPU s pub = utime+stime during the {pub_wall:.1f} s of publishing; +drain adds the "
          f"{waited:.1f} s drain)")
    print(machine_share(ct0, ct1, run_wall))
    print(f"load average (1/5/15 min) at start {load_before}, at end {load_after}; logs: {logs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
