"""End-to-end latency, loss, CPU and memory of the distributed pipeline in real time, vs. a bare Zenoh relay.

    python bench/pipeline_latency.py [--rate 1000] [--duration 60] [--scenario serpentine]
                                                   [--drain-timeout 10] [--filter asrckf] [--method sp]
                                                   [--no-relay] [--relay-handoff MODE] [--no-cache]
                                                   [--json FILE] [--stage-arg 'state_ckf:--core MODULE:CALLABLE' ...]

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
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout, whichever is installed
from services.common import schema  # noqa: E402
from vdse.benchinfo import machine, machine_line, write_result  # noqa: E402
from services.common.transport import data_publisher  # noqa: E402
from vdse.pipeline.measure import (STAGES, Arrivals, ProcWatch, add_stage_arg_option, cpu_times,  # noqa: E402
                                   drain, first_arrival, fmt_lat, loadavg, machine_share,
                                   paced_publish, parse_stage_args, pct_ms, relay_seq, sensor_payloads,
                                   source_log, start_relay, start_stages, vdse_seq, verdict, wait_tokens)

TARGETS = {"p50_ms": 1.0, "p99_ms": 3.0, "ratio": 1.5, "cores": 1.0}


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
    ap.add_argument("--json", metavar="FILE", default=None,
                    help="write the figures here (default bench/results/pipeline_latency.json)")
    args = ap.parse_args(argv)
    extra = parse_stage_args(args.stage_arg)

    import zenoh
    from vdse.pipeline import supervisor
    from vdse.pipeline.status import collect
    from vdse.pipeline.testing import Mesh

    print("== vdse bench: pipeline_latency (real time, 3 stage processes + this source, loopback Zenoh)")
    info = machine()
    print(machine_line(info))
    print(f"ZENOH_RUNTIME={os.environ.get('ZENOH_RUNTIME') or '(unset: vdse sets services.common.zconfig.EDGE_RUNTIME)'}")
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
    if args.stage_arg:
        print(f"stage flags: {extra}")
    procs = start_stages(mesh, vid, logs, extra)
    relays = []
    watches: list[ProcWatch] = [ProcWatch(p.name, p.popen.pid) for p in procs]
    me = ProcWatch("bench (source)", os.getpid())
    try:
        with zenoh.open(mesh.config("bench")) as session:
            pub = data_publisher(session, schema.key(vid, "sensors"), realtime=True)
            mu = Arrivals()
            sub_mu = session.declare_subscriber(schema.key(vid, "mu"), mu)
            sizes: dict[str, list[int]] = {"tire_force": [], "state": [], "mu": []}

            def size_cb(topic):
                return lambda s: sizes[topic].append(len(s.payload.to_bytes()))
            size_subs = [session.declare_subscriber(schema.key(vid, t), size_cb(t)) for t in ("tire_force", "state")]
            wait_tokens(session, f"vdse/{vid}/alive/*", STAGES, 60.0, procs)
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
                wait_tokens(session, f"bench/{vid}/alive/*", [r.name for r in relays], 30.0, relays)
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
    fig = {"rate_hz": rate, "duration_s": args.duration, "scenario": args.scenario, "filter": args.filter,
           "method": args.method, "published": n, "lost": lost, "latency_ms": lp}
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
        fig.update(relay_latency_ms=rl, relay_lost=rlost, ratio_p50=r50, ratio_p99=r99)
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
        fig.setdefault("processes", {})[w.name] = {"cores_publishing": c_pub / pub_wall, "cpu_s_with_drain": c_all,
                                                   "processed": processed, "vmhwm_mib": w.hwm_mib}
        if w.name in STAGES:
            tot_pub += c_pub
            tot_all += c_all
    print(f"{'services total':<16}{'':>8}{tot_pub:>11.2f}{tot_pub / pub_wall:>11.3f}{tot_all:>14.2f}"
          f"   [target <= {TARGETS['cores']} core during publishing: {verdict(tot_pub / pub_wall <= TARGETS['cores'])}]")
    print(f"  (CPU s pub = utime+stime during the {pub_wall:.1f} s of publishing; +drain adds the "
          f"{waited:.1f} s drain)")
    print(machine_share(ct0, ct1, run_wall))
    print(f"load average (1/5/15 min) at start {load_before}, at end {load_after}; logs: {logs}")
    fig.update(services_cores=tot_pub / pub_wall, load_before=load_before, load_after=load_after)
    out = write_result("pipeline_latency", fig, "python bench/pipeline_latency.py " + " ".join(argv or sys.argv[1:]),
                       args.json)
    print(f"figures: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
