"""`vdse run`: the distributed pipeline (one process per stage) on a scenario, on an embedded loopback Zenoh.

Every process is a Zenoh peer listening on its own free port on 127.0.0.1 and connecting to every other
one (multicast scouting off, no router). The estimator stages start first; once their liveliness tokens
are seen the simulator starts (it waits for the stages and this recorder itself). Every estimate is
recorded; DIR gets estimates.csv (columns ESTIMATES, the `vdse replay` format), log.csv (the published
sensor + truth log, so `vdse replay --input DIR/log.csv` can be compared), provenance.csv (which
implementation produced each sample), metrics.json, and logs/<stage>.log.
"""
from __future__ import annotations

import csv
import json
import signal
import sys
import time
from pathlib import Path

import numpy as np

from services.common.logformat import ESTIMATES, MEASURED, TRUTH, has_truth, write_csv
from . import supervisor

STAGES = supervisor.ESTIMATOR_STAGES


def add_arguments(p) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--scenario", default="serpentine", help="scenario name or TOML path (default: serpentine)")
    src.add_argument("--log", metavar="FILE", help="publish this CSV log instead of simulating a scenario")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--realtime", action="store_true", help="real-time mode (default: lockstep)")
    p.add_argument("--rate", type=float, default=100.0, help="sample rate [Hz] (pacing in --realtime)")
    p.add_argument("--filter", choices=("asrckf", "srckf"), default="asrckf", help="state filter")
    p.add_argument("--method", choices=("sp", "ss"), default="sp", help="friction estimator")
    p.add_argument("--backend", choices=("numpy", "numba"), default="numpy",
                   help="core implementation of the estimator stages (numba: pip install -e '.[fast]')")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--vehicle", metavar="FILE", help="vehicle TOML (default: the paper's car)")
    p.add_argument("--vehicle-id", default="ego", help="vehicle id in the keys (default: ego)")
    p.add_argument("--max-samples", type=int, default=None, help="only the first N samples")
    p.add_argument("--timeout", type=float, default=900.0, help="give up after this many seconds")
    p.add_argument("--mcap", metavar="FILE", default=None,
                   help="also record every topic into this MCAP file, as `vdse record` (pip install -e '.[mcap]')")
    p.add_argument("--resend-timeout", type=float, default=0.3,
                   help="lockstep re-send timeout [s]: a restarted or swapped stage gets the pending sample within it")


class StageDied(RuntimeError):
    pass


def _fail(msg: str) -> int:
    print(f"vdse run: error: {msg}", file=sys.stderr)
    return 1


def _check(procs) -> None:
    for p in procs:
        if p.name != "sensor_sim" and not p.alive():
            tail = p.tail()
            raise StageDied(f"stage {p.name} died (exit code {p.popen.returncode})"
                            + (f"; last output:\n{tail}" if tail else ""))


def wait_alive(session, vehicle_id: str, stages, procs, timeout: float) -> None:
    end = time.monotonic() + timeout
    seen: set[str] = set()
    while time.monotonic() < end:
        _check(procs)
        seen = set()
        for r in session.liveliness().get(f"vdse/{vehicle_id}/alive/*", timeout=0.5):
            if r.ok is not None:
                seen.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
        if set(stages) <= seen:
            return
        time.sleep(0.1)
    raise StageDied(f"stages not alive after {timeout} s: {sorted(set(stages) - seen)}")


def wait_drained(rec, n: int, idle: float, limit: float) -> bool:
    """Wait until state and mu of every seq < n are in, or no new one came for ``idle`` s."""
    end = time.monotonic() + limit
    last, last_change = -1, time.monotonic()
    while time.monotonic() < end:
        got = min(rec.count("state"), rec.count("mu"))
        if got >= n and not rec.gaps(n):
            return True
        if got != last:
            last, last_change = got, time.monotonic()
        elif time.monotonic() - last_change > idle:
            return False
        time.sleep(0.05)
    return False


def run(args) -> int:
    import zenoh

    from services.common.zconfig import free_ports, loopback_args, loopback_config, use_edge_runtime
    from .recorder import Recorder

    from services.common.params import load_vehicle
    load_vehicle(args.vehicle)          # a bad vehicle file is reported here (ConfigError), not per stage
    if getattr(args, "mcap", None):
        from vdse.recording.mcapfile import McapMissing, require_mcap
        try:
            require_mcap()
        except McapMissing as e:
            return _fail(str(e))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    vid = args.vehicle_id
    ports = free_ports(5)
    names = ("recorder",) + STAGES + ("sensor_sim",)
    port = dict(zip(names, ports))

    def zargs(name):
        return loopback_args(port[name], [p for n, p in port.items() if n != name])

    common = ["--vehicle-id", vid] + (["--vehicle", args.vehicle] if args.vehicle else []) \
        + (["--realtime"] if args.realtime else [])
    be = ["--backend", getattr(args, "backend", "numpy")]
    own = {"tire_force_rls": be, "state_ckf": ["--filter", args.filter, *be], "mu_sp": ["--method", args.method, *be]}
    procs = []
    rc = 0
    t_start = time.monotonic()

    def on_term(signum, frame):     # SIGTERM: stop the stages like on Ctrl-C, never orphan them
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_term)
    use_edge_runtime()              # this process's recorder session, and inherited by every stage
    zenoh.init_log_from_env_or("error")
    try:
        for s in STAGES:
            procs.append(supervisor.start(s, zargs(s) + common + own[s], logs))
        (out / "pids.json").write_text(json.dumps({p.name: p.popen.pid for p in procs}) + "\n")
        with zenoh.open(loopback_config(port["recorder"], [p for n, p in port.items() if n != "recorder"])) as session:
            rec = Recorder(session, vid)
            mrec = None
            if getattr(args, "mcap", None):
                from vdse.recording.bus import BusRecorder
                mrec = BusRecorder(session, args.mcap, vid, metadata={"command": "vdse run", "vehicle_id": vid})
            try:
                wait_alive(session, vid, STAGES, procs, 60.0)
                src = ["--log", args.log] if args.log else ["--scenario", args.scenario, "--seed", str(args.seed)]
                sim_args = zargs("sensor_sim") + common + src + [
                    "--rate", str(args.rate), "--resend-timeout", str(args.resend_timeout),
                    "--wait-for", ",".join(STAGES + ("recorder",))]
                if args.max_samples is not None:
                    sim_args += ["--max-samples", str(args.max_samples)]
                sim = supervisor.start("sensor_sim", sim_args, logs)
                procs.append(sim)
                (out / "pids.json").write_text(json.dumps({p.name: p.popen.pid for p in procs}) + "\n")
                print(f"vdse run: {', '.join(STAGES)} alive; simulating "
                      f"{args.log or args.scenario} ({'realtime' if args.realtime else 'lockstep'})",
                      file=sys.stderr)
                end = time.monotonic() + args.timeout
                while sim.alive():
                    _check(procs)
                    if time.monotonic() > end:
                        return _fail(f"timeout after {args.timeout} s (received {rec.count('mu')} mu)")
                    time.sleep(0.1)
                _check(procs)
                if sim.popen.returncode != 0:
                    return _fail(f"stage sensor_sim failed (exit code {sim.popen.returncode}):\n{sim.tail()}")
                n = rec.max_seq("sensors") + 1
                if n <= 0:
                    return _fail("no sample was published")
                wait_drained(rec, n, idle=3.0, limit=max(10.0, args.timeout - (time.monotonic() - t_start)))
                gaps = rec.gaps(n)
                from .status import collect
                stats = collect(session, vid, 2.0).get(vid, {})
                (out / "stats.json").write_text(json.dumps(stats, indent=2, default=str) + "\n")
                rc = write_outputs(out, rec, n, gaps, args)
                if args.realtime:
                    for st in STAGES:
                        c = stats.get(st, {}).get("counters", {})
                        print(f"vdse run: {st}: processed {stats.get(st, {}).get('processed', '?')}, "
                              f"lost {c.get('lost', 0)}, late {c.get('late', 0)}, "
                              f"rejected {stats.get(st, {}).get('rejected', {})}")
            finally:
                rec.close()
                if mrec is not None:
                    print(f"vdse run: recorded {args.mcap}: {json.dumps(mrec.close())}", file=sys.stderr)
    except StageDied as e:
        return _fail(str(e))
    finally:
        codes = supervisor.stop_all(procs)
        bad = {k: c for k, c in codes.items() if c not in (0, 130, -2)}
        if bad:
            print(f"vdse run: warning: stage exit codes at stop: {bad}", file=sys.stderr)
    return rc


def write_outputs(out: Path, rec, n: int, gaps: list[int], args) -> int:
    seqs = [k for k in range(n) if k not in set(gaps)]
    est = rec.estimates(seqs)
    write_csv(out / "estimates.csv", est, ESTIMATES)
    log = rec.log_columns()
    order = list(MEASURED) + (list(TRUTH) if has_truth(log) else [])
    write_csv(out / "log.csv", log, order)
    with open(out / "provenance.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["seq", "state_impl", "mu_impl"])
        w.writeheader()
        w.writerows(rec.provenance(seqs))
    summary = {"mode": "realtime" if args.realtime else "lockstep", "samples": n, "estimated": len(seqs),
               "gaps": gaps, "rejected": dict(rec.rejected)}
    (out / "run.json").write_text(json.dumps(summary, indent=2) + "\n")
    if has_truth(log) and seqs:
        try:
            from vdse.metrics import compute_metrics
            idx = np.array(seqs)
            metrics = compute_metrics(est, {c: v[idx] for c, v in log.items()})
            (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
            print(json.dumps(metrics, indent=None))
        except ModuleNotFoundError:
            pass
    print(f"vdse run: wrote {out / 'estimates.csv'} ({len(seqs)} of {n} samples)")
    if gaps:
        if not args.realtime:
            return _fail(f"lockstep run has gaps (missing seqs): {_ranges(gaps)}")
        print(f"vdse run: realtime gaps ({len(gaps)} samples): {_ranges(gaps)}")
    return 0


def _ranges(seqs: list[int]) -> str:
    parts, i = [], 0
    while i < len(seqs):
        j = i
        while j + 1 < len(seqs) and seqs[j + 1] == seqs[j] + 1:
            j += 1
        parts.append(str(seqs[i]) if i == j else f"{seqs[i]}-{seqs[j]}")
        i = j + 1
    return ", ".join(parts)
