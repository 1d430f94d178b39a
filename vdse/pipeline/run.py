"""`vdse run`: the distributed pipeline (one process per stage) on a scenario, on an embedded loopback Zenoh.

Every process is a Zenoh peer listening on its own free port on 127.0.0.1 and connecting to every other
one (multicast scouting off, no router). Every input is checked before any process starts. The estimator
stages start first; once their liveliness tokens are seen the simulator starts (it waits for the stages
and this recorder itself). Every estimate is recorded; DIR gets estimates.csv (columns ESTIMATES, the
`vdse replay` format), log.csv (the published sensor + truth log, so `vdse replay --input DIR/log.csv` can
be compared), provenance.csv (which implementation produced each sample), metrics.json, run.json,
stats.json (each stage's counters), endpoints.json (each process's pid and Zenoh endpoints, for
`vdse status --run DIR`), pids.json and logs/<stage>.log.

On a terminal a progress bar shows the samples estimated, their rate and the samples lost; the run ends
with a short summary table. Ctrl-C (or SIGTERM) stops the stages and writes what was estimated so far.
Exit codes: 0 done; 1 a stage died, a lockstep gap, or samples lost in real time (unless --allow-loss);
2 a bad input; 130 interrupted.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from services.common import cliargs
from services.common.logformat import ESTIMATES, MEASURED, TRUTH, LogError, has_truth, write_csv
from . import supervisor

STAGES = supervisor.ESTIMATOR_STAGES

#: the files `vdse run` writes into --out
OUTPUTS = ("estimates.csv", "log.csv", "provenance.csv", "metrics.json", "run.json", "stats.json",
           "endpoints.json", "pids.json")


def add_arguments(p) -> None:
    from ..commands.common import add_estimator_arguments
    src = p.add_mutually_exclusive_group()
    src.add_argument("--scenario", default="serpentine", type=cliargs.scenario, metavar="NAME|FILE",
                     help="shipped scenario name (see `vdse scenarios`) or scenario TOML file")
    log_file = cliargs.input_file(True, "CSV log")
    src.add_argument("--input", dest="log", type=log_file, metavar="LOG.csv",
                     help="publish this CSV log instead of simulating a scenario")
    src.add_argument("--log", dest="log", type=log_file, help=argparse.SUPPRESS)   # the old spelling of --input
    p.add_argument("--out", required=True, type=cliargs.output_dir, metavar="DIR",
                   help="output folder (estimates.csv, metrics.json, run.json, endpoints.json, logs/, ...)")
    p.add_argument("--realtime", action="store_true",
                   help="pace the samples by the wall clock at --rate and never wait for the estimates "
                        "(default: lockstep, sample k+1 is sent after the estimate of sample k)")
    p.add_argument("--rate", type=cliargs.rate, default=100.0, metavar="HZ",
                   help="sample rate [Hz]: the simulation's, and the pacing in --realtime")
    add_estimator_arguments(p)
    p.add_argument("--seed", type=cliargs.seed, default=0, metavar="N", help="sensor-noise seed")
    p.add_argument("--vehicle-id", type=cliargs.vehicle_id, default="ego", metavar="ID",
                   help="vehicle id in the keys vdse/<id>/...")
    p.add_argument("--max-samples", type=cliargs.integer(1), default=None, metavar="N",
                   help="only the first N samples (default: all)")
    p.add_argument("--timeout", type=cliargs.number(0.0, lo_open=True, unit="s"), default=900.0, metavar="S",
                   help="give up after this many seconds")
    p.add_argument("--mcap", metavar="FILE", default=None,
                   help="also record every topic into this MCAP file, as `vdse record` (pip install -e '.[mcap]')")
    p.add_argument("--resend-timeout", type=cliargs.number(0.0, lo_open=True, unit="s"), default=0.3, metavar="S",
                   help="lockstep re-send timeout [s]: a restarted or swapped stage gets the pending sample within it")
    p.add_argument("--allow-loss", action="store_true",
                   help="exit 0 even when samples were lost in --realtime (default: exit 1)")
    p.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                   help="progress bar on stderr (auto: only when stderr is a terminal)")


class StageDied(RuntimeError):
    pass


def _say(msg: str) -> None:
    print(f"vdse run: {msg}", file=sys.stderr)


def _fail(msg: str) -> int:
    print(f"vdse run: error: {msg}", file=sys.stderr)
    return 1


def _check(procs) -> None:
    for p in procs:
        if p.name != "sensor_sim" and not p.alive():
            tail = p.tail()
            raise StageDied(f"stage {p.name} died (exit code {p.popen.returncode})"
                            + (f"; last output:\n{tail}" if tail else ""))


#: the stages' start may take this long [s] when it keeps working (a cold compile cache on a slow or busy
#: machine: every kernel is compiled; bench/startup.py's replay_cold_s measures how long)
START_LIMIT_S = 600.0
#: ... but not this long [s] without working: no stage used START_WORK_S of CPU in that time
START_STALL_S = 20.0
START_WORK_S = 0.5
#: a start without /proc (macOS, Windows), where the work cannot be seen, waits this long [s]
START_BLIND_S = 180.0


class StartWatch:
    """Whether the stages' start still works: their processes' CPU time grew by ``work_s`` within the last
    ``stall_s`` seconds (a stage compiling its kernels uses ~1 CPU second per second; a hung one ~0).

    Parameters
    ----------
    procs : list of supervisor.Proc
        The stage processes.
    stall_s, work_s : float
        The window [s] and the CPU time [s] in it that count as working.
    clock : callable, optional
        Monotonic seconds (default ``time.monotonic``).
    """

    def __init__(self, procs, stall_s: float = START_STALL_S, work_s: float = START_WORK_S, clock=time.monotonic):
        self.procs, self.stall_s, self.work_s, self.clock = procs, stall_s, work_s, clock
        self.t0 = clock()
        self.mark_t, self.mark_cpu = self.t0, self.cpu()

    def cpu(self) -> float | None:
        """CPU seconds of all ``procs``; None when one cannot be read."""
        cpus = [p.cpu_seconds() for p in self.procs]
        return None if any(c is None for c in cpus) else sum(cpus)

    def stalled(self) -> bool:
        """True when the stages have not worked for ``stall_s`` s (never where the CPU time is not readable:
        then only the caller's limit applies)."""
        now, cpu = self.clock(), self.cpu()
        if cpu is None or self.mark_cpu is None:
            return False
        if cpu - self.mark_cpu >= self.work_s:
            self.mark_t, self.mark_cpu = now, cpu
            return False
        return now - self.mark_t > self.stall_s


def wait_alive(session, vehicle_id: str, stages, procs, limit_s: float = START_LIMIT_S,
               stall_s: float = START_STALL_S) -> None:
    """Wait for the liveliness tokens of ``stages`` while their processes work (:class:`StartWatch`): up to
    ``limit_s`` s in all (``START_BLIND_S`` where the CPU time cannot be read), or until one of ``procs`` dies,
    or for ``stall_s`` s without work; then StageDied. Says once, after 5 s, that a first run compiles."""
    watch = StartWatch(procs, stall_s)
    limit_s = limit_s if watch.mark_cpu is not None else min(limit_s, START_BLIND_S)
    said = [False]

    def check() -> None:
        _check(procs)
        waited = watch.clock() - watch.t0
        if not said[0] and waited > 5.0:
            said[0] = True
            _say("waiting for the stages to serve (a first run compiles the kernels into numba's cache, "
                 "which takes a while; later starts load it)")
        if watch.stalled():
            raise StageDied(f"stages not alive after {waited:.1f} s, and their processes have not worked for "
                            f"{stall_s:g} s (hung?): {[p.name for p in procs]}")
    try:
        supervisor.wait_tokens(session, f"vdse/{vehicle_id}/alive/*", stages, limit_s, check)
    except TimeoutError as e:
        raise StageDied(f"stages {e}") from None


def wait_drained(rec, n: int, idle: float, limit: float, on_tick=None) -> bool:
    """Wait until state and mu of every seq < n are in, or no new one came for ``idle`` s."""
    end = time.monotonic() + limit
    last, last_change = -1, time.monotonic()
    while time.monotonic() < end:
        got = min(rec.count("state"), rec.count("mu"))
        if on_tick:
            on_tick()
        if got >= n and not rec.gaps(n):
            return True
        if got != last:
            last, last_change = got, time.monotonic()
        elif time.monotonic() - last_change > idle:
            return False
        time.sleep(0.05)
    return False


# ------------------------------------------------------------------------------------------- checks
def check_source(args) -> tuple[str, int]:
    """Check the sample source before any process starts: the log (every cell, as the simulator will
    publish it) or the scenario file. Returns (label, number of samples to publish).

    Parameters
    ----------
    args : argparse.Namespace
        ``log``, ``scenario``, ``rate``, ``max_samples``.

    Returns
    -------
    (str, int)
        What is published and how many samples.
    """
    if args.log:
        from services.common import schema
        from services.common.logformat import read_log
        log = read_log(args.log)
        n = len(log["t"]) if args.max_samples is None else min(len(log["t"]), args.max_samples)
        for k in range(n):       # the simulator's own check, here so that it fails before any process starts
            msg = schema.make_message("sensors", {c: float(log[c][k]) for c in MEASURED}, seq=k, stage="sensor_sim")
            try:
                schema.validate("sensors", msg)
            except schema.SchemaError as e:
                raise LogError(f"{args.log}: row {k + 2}: does not fit the sensors schema: {e}") from None
        return str(args.log), n
    from services.sensor_sim.core import load_scenario
    sc = load_scenario(args.scenario)
    n = int(math.floor(sc.duration * args.rate + 1e-9)) + 1       # as services/sensor_sim/core.run_plant
    return sc.name, n if args.max_samples is None else min(n, args.max_samples)


# -------------------------------------------------------------------------------------------- run
def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def write_endpoints(out: Path, procs, port: dict) -> list[dict]:
    """endpoints.json: this recorder and every started stage, with pid and Zenoh endpoints."""
    rows = [{"stage": "recorder", "pid": os.getpid(), "endpoints": [f"tcp/127.0.0.1:{port['recorder']}"]}]
    rows += [{"stage": p.name, "pid": p.popen.pid, "endpoints": [f"tcp/127.0.0.1:{port[p.name]}"]} for p in procs]
    _write_json(out / "endpoints.json", rows)
    _write_json(out / "pids.json", {p.name: p.popen.pid for p in procs})
    supervisor.register_run(out, rows)          # so that `vdse status` with no flags finds this run
    return rows


class _Bar:
    """The run's progress bar (tqdm): samples estimated, their rate, and samples lost so far. It appears at
    the first tick (after the stages' endpoints are printed); nothing when disabled."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.bar = total, enabled, None

    def tick(self, rec) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from ..commands.common import progress_bar
            self.bar = progress_bar(self.total, "vdse run")
        done = rec.count("mu")
        lost = max(0, rec.max_seq("mu") + 1 - done)
        if done != self.bar.n:
            self.bar.set_postfix(lost=lost, refresh=False)
            self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.enabled, self.bar = False, None


def run(args) -> int:
    from ..commands.common import check_vehicle_file, progress_enabled
    # every check before any process starts: the source, the vehicle file, then the output folder
    label, total = check_source(args)
    check_vehicle_file(args.vehicle)
    if getattr(args, "mcap", None):
        from vdse.recording.mcapfile import McapMissing, require_mcap
        try:
            require_mcap()
        except McapMissing as e:
            return _fail(str(e))
    out = cliargs.probe_dir(args.out)
    cliargs.probe_files(out, OUTPUTS)
    out.mkdir(parents=True, exist_ok=True)

    import zenoh

    from services.common.zconfig import free_ports, loopback_args, loopback_config, use_edge_runtime
    from .recorder import Recorder

    logs = out / "logs"
    vid = args.vehicle_id
    ports = free_ports(5)
    names = ("recorder",) + STAGES + ("sensor_sim",)
    port = dict(zip(names, ports))

    def zargs(name):
        return loopback_args(port[name], [p for n, p in port.items() if n != name])

    common = ["--vehicle-id", vid] + (["--vehicle", args.vehicle] if args.vehicle else []) \
        + (["--realtime"] if args.realtime else [])
    own = {"tire_force_rls": [], "state_ckf": ["--filter", args.state_filter],
           "mu_sp": ["--method", args.mu_method]}
    procs: list[supervisor.Proc] = []
    t_start = time.monotonic()
    bar = _Bar(total, progress_enabled(args.progress))

    def on_term(signum, frame):     # SIGTERM: stop the stages like on Ctrl-C, never orphan them
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_term)
    # SIGINT too, whatever this process inherited: a shell starts a background job with SIGINT ignored,
    # and a parent may have left it blocked; vdse run is asked to stop by it (and then writes what it has)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    use_edge_runtime()              # this process's recorder session, and inherited by every stage
    zenoh.init_log_from_env_or("error")
    rc = 0
    try:
        # the stages run in their own process group: a Ctrl-C on the terminal reaches this process only,
        # which then writes what it has and stops them in order
        for s in STAGES:
            procs.append(supervisor.start(s, zargs(s) + common + own[s], logs, own_group=True))
        write_endpoints(out, procs, port)
        with zenoh.open(loopback_config(port["recorder"], [p for n, p in port.items() if n != "recorder"])) as session:
            rec = Recorder(session, vid)
            mrec = None
            if getattr(args, "mcap", None):
                from vdse.recording.bus import BusRecorder
                mrec = BusRecorder(session, args.mcap, vid, metadata={"command": "vdse run", "vehicle_id": vid})
            interrupted = False
            sim = None
            try:
                try:
                    wait_alive(session, vid, STAGES, procs)
                    src = ["--log", str(args.log)] if args.log else ["--scenario", args.scenario, "--seed", str(args.seed)]
                    sim_args = zargs("sensor_sim") + common + src + [
                        "--rate", repr(args.rate), "--resend-timeout", repr(args.resend_timeout),
                        "--wait-for", ",".join(STAGES + ("recorder",))]
                    if args.max_samples is not None:
                        sim_args += ["--max-samples", str(args.max_samples)]
                    sim = supervisor.start("sensor_sim", sim_args, logs, own_group=True)
                    procs.append(sim)
                    rows = write_endpoints(out, procs, port)
                    _say(f"{label}: {total} samples, {'real time' if args.realtime else 'lockstep'}, "
                         f"{args.state_filter} + {args.mu_method}; stages (`vdse status --run {out}`):")
                    for r in rows:
                        print(f"  {r['stage']:<15} pid {r['pid']:<8} {' '.join(r['endpoints'])}", file=sys.stderr)
                    end = time.monotonic() + args.timeout
                    while sim.alive():
                        _check(procs)
                        bar.tick(rec)
                        if time.monotonic() > end:
                            bar.close()
                            return _fail(f"timeout after {args.timeout:g} s (received {rec.count('mu')} mu)")
                        time.sleep(0.1)
                    _check(procs)
                    if sim.popen.returncode != 0:
                        bar.close()
                        return _fail(f"stage sensor_sim failed (exit code {sim.popen.returncode}):\n{sim.tail()}")
                    n = rec.max_seq("sensors") + 1
                    if n <= 0:
                        bar.close()
                        return _fail("no sample was published")
                    wait_drained(rec, n, idle=3.0, limit=max(10.0, args.timeout - (time.monotonic() - t_start)),
                                 on_tick=lambda: bar.tick(rec))
                except KeyboardInterrupt:
                    interrupted = True
                    if sim is not None:             # no new sample; what is in flight has a moment to land
                        supervisor.stop_all([sim], timeout=1.0)
                        time.sleep(0.3)
                bar.tick(rec)
                bar.close()
                n = rec.max_seq("sensors") + 1
                if interrupted and n <= 0:
                    _say("interrupted before the first sample: nothing was estimated")
                    return 130
                gaps = rec.gaps(n)
                from .status import collect
                stats = collect(session, vid, 0.5 if interrupted else 2.0).get(vid, {})   # interrupted: be quick
                _write_json(out / "stats.json", stats)
                # the stages have given all they will: stop them before the outputs are written (which may
                # take seconds, a first run compiling the metrics' kernels), so a Ctrl-C stops them at once
                supervisor.stop_all(procs)
                rc = write_outputs(out, rec, n, gaps, args, stats=stats, label=label,
                                   elapsed=time.monotonic() - t_start, interrupted=interrupted, planned=total)
            finally:
                rec.close()
                if mrec is not None:
                    print(f"vdse run: recorded {args.mcap}: {json.dumps(mrec.close())}", file=sys.stderr)
    except StageDied as e:
        bar.close()
        return _fail(str(e))
    finally:
        bar.close()
        supervisor.unregister_run()
        codes = supervisor.stop_all(procs)
        bad = {k: c for k, c in codes.items() if c not in (0, 130, -2)}
        if bad:
            _say(f"warning: stage exit codes at stop: {bad}")
    return rc


# ------------------------------------------------------------------------------------------ outputs
def stage_table(stats: dict) -> str:
    """Each stage's counters from its stats reply: processed, published, republished (the outputs put again for
    an input the source re-sent in lockstep: published = processed + republished), lost, late, behind, rejected.

    Parameters
    ----------
    stats : dict
        Stage name -> its stats reply (``processed``, ``published``, ``counters``, ``rejected``).

    Returns
    -------
    str
        The table.
    """
    from tabulate import tabulate
    rows = []
    for st in (*STAGES, "sensor_sim"):
        s = stats.get(st)
        if s is None:
            if st != "sensor_sim":        # the simulator has usually exited by the time stats are asked
                rows.append([st, "no answer", "", "", "", "", "", ""])
            continue
        c = s.get("counters") or {}
        rej = s.get("rejected") or {}
        rows.append([st, s.get("processed", ""), s.get("published", ""), c.get("republished", 0), c.get("lost", 0),
                     c.get("late", 0), c.get("behind", 0), ", ".join(f"{k} {v}" for k, v in rej.items()) or 0])
    return tabulate(rows, headers=["stage", "processed", "published", "republished", "lost", "late", "behind",
                                   "rejected"],
                    colalign=("left", "right", "right", "right", "right", "right", "right", "right"))


def write_outputs(out: Path, rec, n: int, gaps: list[int], args, stats: dict | None = None, label: str = "",
                  elapsed: float | None = None, interrupted: bool = False, planned: int | None = None) -> int:
    """Write estimates.csv, log.csv, provenance.csv, run.json and metrics.json for samples 0..n-1 of which
    ``gaps`` have no estimate; print the summary; return the exit code (0, 1 for a loss, 130 interrupted)."""
    gapset = set(gaps)
    seqs = [k for k in range(n) if k not in gapset]
    est = rec.estimates(seqs)
    write_csv(out / "estimates.csv", est, ESTIMATES)
    log, log_seqs = rec.log_columns(), rec.log_seqs()
    order = list(MEASURED) + (list(TRUTH) if has_truth(log) else [])
    write_csv(out / "log.csv", log, order)
    with open(out / "provenance.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["seq", "state_impl", "mu_impl"])
        w.writeheader()
        w.writerows(rec.provenance(seqs))
    realtime = bool(getattr(args, "realtime", False))
    summary = {"mode": "realtime" if realtime else "lockstep", "samples": n, "estimated": len(seqs),
               "gaps": gaps, "rejected": dict(rec.rejected), "interrupted": interrupted}
    _write_json(out / "run.json", summary)
    metrics = None
    if has_truth(log) and seqs:
        try:
            from vdse.metrics import compute_metrics
            # a row of the log for every estimated sample that has one (the recorder may have missed a
            # sensors message in real time: its rows are then not the seqs' positions)
            row_of = {q: i for i, q in enumerate(log_seqs)}
            both = np.array([j for j, q in enumerate(seqs) if q in row_of], dtype=int)
            idx = np.array([row_of[seqs[j]] for j in both], dtype=int)
            metrics = compute_metrics({c: np.asarray(v)[both] for c, v in est.items()},
                                      {c: v[idx] for c, v in log.items()})
            metrics["samples_without_log_row"] = len(seqs) - len(both)
            _write_json(out / "metrics.json", metrics)
        except ModuleNotFoundError:
            pass
    # ---- the summary ----
    from ..commands.common import metrics_summary
    head = f"{label + ': ' if label else ''}{len(seqs)} of {n} samples estimated, {len(gaps)} lost"
    if elapsed:
        head += f", {summary['mode']}, in {elapsed:.1f} s"
    if interrupted:
        head += f" (interrupted after {n}" + (f" of {planned}" if planned else "") + " samples)"
    print(head)
    if stats:
        print()
        print(stage_table(stats))
    if metrics is not None:
        print()
        print(metrics_summary(metrics))
    print()
    written = ["estimates.csv", "log.csv", "provenance.csv", "run.json"] + (["metrics.json"] if metrics else [])
    print(f"wrote {out}/: {', '.join(written)}" + (", stats.json, endpoints.json, logs/" if stats is not None else ""))
    if interrupted:
        _say(f"interrupted: wrote the {len(seqs)} samples estimated so far (partial results) to {out}")
        return 130
    if gaps:
        where = f"{len(gaps)} of {n} samples have no estimate ({_ranges(gaps, 5)}; run.json lists them)"
        if not realtime:
            return _fail(f"lockstep run has gaps: {where}")
        if getattr(args, "allow_loss", False):
            _say(f"warning: {where}; accepted (--allow-loss)")
            return 0
        return _fail(f"{where}; pass --allow-loss to accept losses in real time")
    return 0


def _ranges(seqs: list[int], limit: int | None = None) -> str:
    """``[3, 7, 8, 9, 15]`` -> ``"3, 7-9, 15"``; with ``limit``, only the first ``limit`` stretches."""
    parts, i = [], 0
    while i < len(seqs):
        j = i
        while j + 1 < len(seqs) and seqs[j + 1] == seqs[j] + 1:
            j += 1
        parts.append(str(seqs[i]) if i == j else f"{seqs[i]}-{seqs[j]}")
        i = j + 1
    if limit is not None and len(parts) > limit:
        return f"{len(parts)} stretches: {', '.join(parts[:limit])}, ..."
    return ", ".join(parts)
