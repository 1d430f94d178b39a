"""The harness of the pipeline benches (``bench/``): a simulated source log and its sensors payloads, a paced
publisher, arrival stamps, the stages as processes, CPU and memory from /proc, and the three stage runners
chained in one process without Zenoh.

One module, so that the benches share it without importing each other; the machine and code a figure was
measured on come from :mod:`vdse.benchinfo`.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np

from services.common import schema
from services.common.logformat import MEASURED
from services.common.runner import StageRunner
from services.common.transport import FakeTransport
from vdse.pipeline.supervisor import ESTIMATOR_STAGES, proc_cpu  # noqa: F401 (re-exported for the benches)

REPO = Path(__file__).resolve().parents[2]
#: The estimator stages, in pipeline order.
STAGES = ESTIMATOR_STAGES
CLK_TCK = os.sysconf("SC_CLK_TCK")
#: bench/zenoh_relay.py's payload header: MAGIC then the seq as little-endian uint64.
RELAY_MAGIC = b"VDSR"


# ---------------------------------------------------------------- machine and /proc
def loadavg() -> str:
    """The 1/5/15-min load average ("?" where /proc/loadavg is missing)."""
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


class ProcWatch:
    """utime+stime [s] and VmHWM / VmRSS [MiB] of one pid, from /proc."""

    def __init__(self, name: str, pid: int):
        self.name, self.pid = name, pid
        self.marks: dict[str, float] = {}
        self.hwm_mib = float("nan")

    def cpu(self) -> float:
        return proc_cpu(self.pid)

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


def wait_tokens(session, key: str, names, timeout: float, procs=()) -> None:
    """Wait until the liveliness tokens under ``key`` (e.g. ``vdse/ego/alive/*``) include every one of
    ``names``; raise RuntimeError when one of ``procs`` (supervisor.Proc) dies or ``timeout`` [s] passes."""
    from vdse.pipeline import supervisor

    def check():
        for p in procs:
            if not p.alive():
                raise RuntimeError(f"{p.name} died (exit {p.popen.returncode}):\n{p.tail()}")
    try:
        supervisor.wait_tokens(session, key, names, timeout, check)
    except TimeoutError as e:
        raise RuntimeError(str(e)) from None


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
    """The seq of a bench/zenoh_relay.py payload (its header, or a vdse message it forwarded as is)."""
    if payload[:4] == RELAY_MAGIC:
        return struct.unpack_from("<Q", payload, 4)[0], None
    return int(msgpack.unpackb(payload, raw=False)["seq"]), None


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


def start_stages(mesh, vid: str, logs: Path, extra: dict[str, list[str]] | None = None):
    from vdse.pipeline import supervisor
    env = dict(os.environ)     # the stages import this checkout's code, whichever one is installed
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    procs = []
    for s in STAGES:
        procs.append(supervisor.start(s, mesh.args(s) + ["--vehicle-id", vid, "--realtime"]
                                      + (extra or {}).get(s, []), logs, env=env))
    return procs


# ---------------------------------------------------------------- the runners in one process
def build_runners(transports: dict[str, FakeTransport] | None = None) -> dict[str, StageRunner]:
    """The three stage runners as their services build them (real time, vehicle ``ego``, paper car), each
    on its transport (default: a new :class:`~services.common.transport.FakeTransport` each)."""
    from services.mu_sp import service as mu
    from services.state_ckf import service as ckf
    from services.tire_force_rls import service as rls
    base = dict(vehicle=None, core=None, vehicle_id="ego", realtime=True)
    specs = {"tire_force_rls": rls.build_spec(argparse.Namespace(**base)),
             "state_ckf": ckf.build_spec(argparse.Namespace(**base, filter="asrckf")),
             "mu_sp": mu.build_spec(argparse.Namespace(**base, method="sp"))}
    transports = transports or {}
    return {n: StageRunner(s, "ego", realtime=True, log=lambda s: None,
                           transport=transports.get(n) or FakeTransport()) for n, s in specs.items()}


class Chain:
    """The three runners fed by hand (:meth:`StageRunner.feed`), on fake transports, with per-stage CPU
    accumulators."""

    def __init__(self):
        self.buses = {s: FakeTransport() for s in STAGES}
        self.runners = build_runners(self.buses)
        self.cpu = dict.fromkeys(STAGES, 0.0)
        self._sent = dict.fromkeys(STAGES, 0)            # outputs each stage had put
        self.wire: dict[str, list] = {s: [] for s in STAGES}   # stage -> [(payload in, payload out or None)]
        self.profile = None             # (stage, cProfile.Profile): profile that stage's calls only

    def handle(self, stage, topic, payload):
        r = self.runners[stage]
        prof = self.profile[1] if self.profile and self.profile[0] == stage else None
        t0 = time.process_time()
        if prof:
            prof.enable()
        r.feed(topic, f"vdse/ego/{topic}", payload)
        if prof:
            prof.disable()
        self.cpu[stage] += time.process_time() - t0
        pub = self.buses[stage].publishers.get(schema.key("ego", r.spec.output))
        n = len(pub.sent) if pub is not None else 0
        out = pub.sent[-1] if n else None
        self.wire[stage].append((payload, out if n > self._sent[stage] else None))
        self._sent[stage] = n
        return out

    def sample(self, sensors: bytes):
        tf = self.handle("tire_force_rls", "sensors", sensors)
        self.handle("state_ckf", "sensors", sensors)
        st = self.handle("state_ckf", "tire_force", tf)
        mu = self.handle("mu_sp", "state", st)
        self.handle("state_ckf", "mu", mu)


