"""How many vehicles one process per stage serves live: N vehicles at 100 Hz each, stages on `--vehicle-id '*'`.

    python bench/scale.py [--ns 1,2,5,10,20,50,100] [--rate 100] [--duration 5] [--warmup 1]
                                        [--p99-limit 100] [--drain-timeout 10] [--keep-going] [--no-bisect] [--retries 1]
                                        [--json FILE] [--poll-ms MS] [--source-tick-ms MS] [--stage-arg 'state_ckf:--core MODULE:CALLABLE' ...]

For each N (fresh processes every time): the three estimator stages ``python -m services.<stage>
--vehicle-id '*' --realtime`` (one process each, loopback peers, multicast scouting off, as
`pipeline_latency.py`), and this bench as the source of N vehicles ``v000..``: every vehicle publishes
schema-valid ``vdse/<vid>/sensors`` (plain zenoh + msgpack, one publisher per vehicle, its own run id and
its own start offset in the log) at ``--rate`` Hz, paced by the wall clock, the vehicles staggered
evenly within the period (so the stages see an even N x rate stream, not bursts of N). With
``--source-tick-ms MS`` the samples due within each MS ms tick are put together at its start (vehicles
whose clocks are not evenly spread; their puts then share Zenoh's batches, see bench/put_batching.py). The bench
subscribes ``vdse/*/mu`` and times every (vehicle, seq) from its put to its mu with one clock.

A trial starts with a join: seq 0 of every vehicle, unpaced, and a wait (<= 120 s) for all N mu, so that
each stage has created its per-vehicle core, publisher and liveliness token (and loaded its compiled
kernels) before the clock runs. Then ``--warmup`` + ``--duration`` s of paced samples; the warm-up ones
must come out too (loss counts every seq) but are not in the latency figures. Then a drain (every mu back, or none for 3 s, or ``--drain-timeout``).

N passes when every seq of every vehicle came out (lost 0) and the latency p99 <= ``--p99-limit`` ms
(default 100) and the source kept its pace (published within 10 % of the planned time). A failing N is re-run
``--retries`` times (default 1: on the shared machine one load spike fails a trial; every attempt is
printed). The ladder stops at the first failure and bisects between the last passing and the first failing N (``--no-bisect``:
not; ``--keep-going`` runs the whole ladder, no bisection). Printed: machine and load, then one row per N:
offered msgs/s, mu back, lost, latency p50 / p99 / max, CPU of the three stages during publishing (cores,
total and per stage), peak memory (VmHWM) per stage, the source's own CPU, pass/fail; then the largest
N that passed (target >= 50 on the 2-core development machine).
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import sys
import tempfile
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout, whichever is installed
from vdse.benchinfo import machine_line, write_result  # noqa: E402
from services.common.transport import data_publisher  # noqa: E402
from vdse.pipeline.measure import (STAGES, Arrivals, ProcWatch, add_stage_arg_option, cpu_times,  # noqa: E402
                                   drain, loadavg, machine_share, paced_publish, parse_stage_args,
                                   pct_ms, sensor_payloads, source_log, start_stages, wait_tokens)

from services.common import schema  # noqa: E402

TARGET_N = 50


def trial(N: int, args, cols, logs_root: Path) -> dict:
    import zenoh
    from vdse.pipeline import supervisor
    from vdse.pipeline.testing import Mesh

    rate = args.rate
    n_warm = int(round(args.warmup * rate))
    n = 1 + n_warm + int(round(args.duration * rate))
    m = len(cols["t"])
    vids = [f"v{i:03d}" for i in range(N)]
    tag = uuid.uuid4().hex[:6]
    runs = {f"{tag}-{i}": i for i in range(N)}
    run_of = list(runs)
    payloads = [sensor_payloads(cols, n, run_of[i], first=(i * 97) % max(1, m - n)) for i in range(N)]
    logs = logs_root / f"n{N}"
    mesh = Mesh(("bench",) + STAGES)
    extra = parse_stage_args(args.stage_arg)
    if args.poll_ms:
        for st in STAGES:
            extra.setdefault(st, []).extend(["--poll-ms", f"{args.poll_ms:g}"])
    procs = start_stages(mesh, "*", logs, extra)
    watches = [ProcWatch(p.name, p.popen.pid) for p in procs]
    me = ProcWatch("bench", os.getpid())
    res = {"N": N, "offered": N * rate, "published": N * n, "error": ""}
    try:
        with zenoh.open(mesh.config("bench")) as session:
            pubs = [data_publisher(session, schema.key(v, "sensors"), realtime=True) for v in vids]
            mu = Arrivals()
            sub = session.declare_subscriber("vdse/*/mu", mu)
            wait_tokens(session, "vdse/*/alive/*", STAGES, 60.0, procs)
            time.sleep(0.2)
            # join: seq 0 of every vehicle, unpaced, and wait for its mu, so that each stage has created
            # its per-vehicle core/publisher/token (and loaded its compiled kernels) before the clock runs
            t_pub = np.empty(N * n)
            for i in range(N):
                t_pub[i] = time.perf_counter()
                pubs[i].put(payloads[i][0])
            drain(lambda: len(mu), N, 120.0, 120.0)      # no idle cut: a cold cache compiles ~25 s first
            if len(mu) < N:
                raise RuntimeError(f"join: only {len(mu)} of {N} vehicles got their first mu within 120 s")
            items = [(pubs[i], payloads[i][k]) for k in range(1, n) for i in range(N)]
            for w in watches + [me]:
                w.mark("start")
            ct0 = cpu_times()
            _, t0, t_end = paced_publish(items, N * rate, t_pub[N:], tick=args.source_tick_ms / 1e3)
            for w in watches + [me]:
                w.mark("published")
            pub_wall = t_end - t0
            back_at_end = len(mu)
            waited = drain(lambda: len(mu), N * n, 3.0, args.drain_timeout)
            ct1 = cpu_times()
            for w in watches + [me]:
                w.read_hwm()
            sub.undeclare()
    except RuntimeError as e:
        res["error"] = str(e)
        return res
    finally:
        supervisor.stop_all(procs)
    t_mu = np.full((N, n), np.nan)
    for t, payload in list(mu.items):
        msg = msgpack.unpackb(payload, raw=False)
        i = runs.get(msg.get("run"))
        k = int(msg["seq"])
        if i is not None and 0 <= k < n and np.isnan(t_mu[i, k]):
            t_mu[i, k] = t
    t_pub = t_pub.reshape(n, N).T
    lat = (t_mu - t_pub)[:, 1 + n_warm:].ravel()
    lp = pct_ms(lat)
    full = (t_mu - t_pub)
    full[:, : 1 + n_warm] = np.nan
    if np.any(~np.isnan(full)):                  # where the worst sample was (bursts vs. steady backlog)
        i, k = np.unravel_index(np.nanargmax(full), full.shape)
        slow = (full > 0.01).sum()
        res["worst"] = (f"worst {vids[i]} seq {k} at +{t_pub[i, k] - t0:.2f} s of the run; "
                        f"{slow} samples > 10 ms")
    lost = int(np.sum(np.isnan(t_mu)))
    cores = {w.name: w.between("start", "published") / pub_wall for w in watches + [me]}
    res.update(back=int(np.sum(~np.isnan(t_mu))), back_at_end=back_at_end, lost=lost, lat=lp,
               pub_wall=pub_wall, planned=(n - 1) / rate, waited=waited, cores=cores,
               hwm={w.name: w.hwm_mib for w in watches}, machine=machine_share(ct0, ct1, pub_wall + waited),
               load=loadavg())
    res["paced"] = pub_wall <= 1.1 * ((n - 1) / rate)
    res["pass"] = lost == 0 and lp["p99"] <= args.p99_limit and res["paced"]
    return res


def row(r: dict) -> str:
    if r["error"]:
        return f"{r['N']:>5}  error: {r['error'].splitlines()[0]}"
    c = r["cores"]
    stage_cores = sum(c[s] for s in STAGES)
    lp = r["lat"]
    return (f"{r['N']:>5}{r['offered']:>9.0f}{r['published']:>9}{r['back']:>9}{r['lost']:>7}"
            f"{lp['p50']:>10.2f}{lp['p99']:>10.2f}{lp['max']:>10.1f}{stage_cores:>8.2f}"
            f"  {c['tire_force_rls']:.2f}/{c['state_ckf']:.2f}/{c['mu_sp']:.2f}"
            f"  {r['hwm']['tire_force_rls']:.0f}/{r['hwm']['state_ckf']:.0f}/{r['hwm']['mu_sp']:.0f}"
            f"{c['bench']:>7.2f}{r['pub_wall']:>7.1f}/{r['planned']:<4.0f}  {'pass' if r['pass'] else 'FAIL'}")


HEADER = (f"{'N':>5}{'msgs/s':>9}{'sent':>9}{'mu back':>9}{'lost':>7}{'p50 ms':>10}{'p99 ms':>10}{'max ms':>10}"
          f"{'cores':>8}  rls/ckf/mu cores  VmHWM MiB r/c/m  bench  pub s   result")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ns", default="1,2,5,10,20,50,100", help="vehicle counts to try, ascending")
    ap.add_argument("--rate", type=float, default=100.0, help="samples/s per vehicle (default 100)")
    ap.add_argument("--duration", type=float, default=5.0, help="measured seconds per trial (default 5)")
    ap.add_argument("--warmup", type=float, default=1.0, help="seconds of samples before the measured part")
    ap.add_argument("--p99-limit", type=float, default=100.0, help="pass: latency p99 <= this [ms]")
    ap.add_argument("--drain-timeout", type=float, default=10.0)
    ap.add_argument("--scenario", default="serpentine")
    ap.add_argument("--source-tick-ms", type=float, default=0.0,
                    help="the source puts the samples due within each tick of MS ms together (default 0: "
                         "every sample at its own time, the vehicles evenly staggered)")
    ap.add_argument("--poll-ms", type=float, default=0.0,
                    help="run every stage with --poll-ms MS (inputs drained in bursts; default 0: callbacks)")
    ap.add_argument("--keep-going", action="store_true", help="do not stop at the first failing N")
    ap.add_argument("--retries", type=int, default=1,
                    help="re-run a failing N this many times before calling it failed (default 1; 0 on a quiet host)")
    ap.add_argument("--no-bisect", action="store_true",
                    help="do not bisect between the last passing and the first failing N")
    add_stage_arg_option(ap)
    ap.add_argument("--json", metavar="FILE", default=None, help="write the figures here (default bench/results/scale.json)")
    args = ap.parse_args(argv)
    parse_stage_args(args.stage_arg)
    ns = [int(x) for x in args.ns.split(",") if x.strip()]
    import zenoh
    from services.common.zconfig import use_edge_runtime
    use_edge_runtime()      # as every vdse process (children inherit it)
    zenoh.init_log_from_env_or("error")
    print("== vdse bench: scale (one process per stage, --vehicle-id '*', N vehicles from this source)")
    print(machine_line())
    print(f"load average (1/5/15 min) at start: {loadavg()}")
    cols = source_log(args.scenario, args.rate, 30.0)
    print(f"source: {args.scenario} at {args.rate:g} Hz per vehicle, trial = {args.warmup:g} s warm-up + "
          f"{args.duration:g} s measured; pass = lost 0, p99 <= {args.p99_limit:g} ms, source on pace")
    print("stages take their inputs " + (f"in bursts every {args.poll_ms:g} ms (--poll-ms)" if args.poll_ms
                                         else "in Zenoh's callbacks (inline dispatch)"))
    print("the source puts " + (f"the samples due in each {args.source_tick_ms:g} ms tick together (--source-tick-ms)"
                                if args.source_tick_ms > 0 else "every sample at its own time (vehicles evenly staggered)"))
    logs_root = Path(tempfile.mkdtemp(prefix="scale_", dir=tempfile.gettempdir()))
    print(HEADER, flush=True)
    results = []

    def run_one(N):
        for attempt in range(1 + max(0, args.retries)):
            if attempt:
                print(f"       retry {attempt} of N={N} (--retries {args.retries}: a load spike on a shared "
                      f"machine fails a trial)", flush=True)
            r = trial(N, args, cols, logs_root)
            results.append(r)
            print(row(r), flush=True)
            if not r["error"]:
                print(f"       {r['machine']}; load {r['load']}; mu back by end of publishing "
                      f"{r['back_at_end']}, drain {r['waited']:.1f} s; {r.get('worst', '')}", flush=True)
            if r.get("pass"):
                return True
        return False

    last_pass, first_fail = 0, None
    for N in ns:
        if run_one(N):
            last_pass = max(last_pass, N)
        else:
            first_fail = N if first_fail is None else first_fail
            if not args.keep_going:
                break
    if first_fail is not None and not args.no_bisect and not args.keep_going:
        lo, hi = last_pass, first_fail          # bisect between the last pass and the first failure
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if run_one(mid):
                lo = mid
            else:
                hi = mid
    ok = [r["N"] for r in results if r.get("pass")]
    best = max(ok) if ok else 0
    print(f"largest N live without loss (p99 <= {args.p99_limit:g} ms): {best} "
          f"[target >= {TARGET_N}: {'ok' if best >= TARGET_N else 'MISSED'}]")
    print(f"load average (1/5/15 min) at end: {loadavg()}; logs: {logs_root}")
    keep = ("N", "offered", "published", "error", "pass", "paced", "lost", "lat", "cores", "hwm", "load")
    out = write_result("scale", {"vehicles_live": best, "target": TARGET_N, "rate_hz": args.rate,
                                 "poll_ms": args.poll_ms, "p99_limit_ms": args.p99_limit,
                                 "trials": [{k: r[k] for k in keep if k in r} for r in results]},
                       "python bench/scale.py " + " ".join(argv or sys.argv[1:]), args.json)
    print(f"figures: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
