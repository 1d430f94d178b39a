"""`vdse-sensor-sim`: publish a simulated scenario (or a CSV log) on vdse/<id>/sensors and vdse/<id>/truth.

Lockstep (default): sample k+1 is published only after ``vdse/<id>/mu`` with seq k has arrived; if it does
not arrive within ``--resend-timeout`` s, sensors(k) is re-published (running stages answer a re-sent
sample by re-publishing their cached output, so a newly started stage picks up the pending sample).
Real time (``--realtime``): samples are paced by the wall clock at ``--rate`` Hz and never wait; the mu
messages that came back are counted.
"""
from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
import uuid
from collections import Counter

import msgpack
import numpy as np
import zenoh

from services.common.runner import data_publisher, install_stop_handlers
from services.common.zconfig import add_config_arguments, get_config_from_args, use_edge_runtime
from services.common import schema
from services.common.logformat import MEASURED, TRUTH, has_truth

STAGE = "sensor_sim"


def load_source(args: argparse.Namespace) -> dict[str, np.ndarray]:
    """The log to publish: ``--log FILE`` or ``--scenario NAME`` simulated at ``--rate`` (on ``--car``)."""
    if args.log:
        from services.common.logformat import read_log
        log = read_log(args.log)
    else:
        from services.sensor_sim import core as sim
        from services.common.params import load_vehicle
        if getattr(args, "car", None):       # the car is the plant; --vehicle is the estimator stages' file
            log = sim.simulate(sim.load_scenario(args.scenario), rate_hz=args.rate, seed=args.seed,
                               clean_sensors=args.clean_sensors, car=args.car)
        else:
            veh = load_vehicle(args.vehicle)
            log = sim.simulate(sim.load_scenario(args.scenario), rate_hz=args.rate, seed=args.seed,
                               clean_sensors=args.clean_sensors, vehicle=veh)
    if args.max_samples is not None:
        log = {k: np.asarray(v)[: args.max_samples] for k, v in log.items()}
    return log


def wait_for_stages(session: zenoh.Session, vehicle_id: str, stages: list[str], timeout: float,
                    stop: threading.Event) -> bool:
    """Poll liveliness until ``vdse/<id>/alive/<stage>`` exists for every stage (or timeout)."""
    deadline = time.monotonic() + timeout
    want = set(stages)
    while not stop.is_set() and time.monotonic() < deadline:
        seen = set()
        for r in session.liveliness().get(f"vdse/{vehicle_id}/alive/*", timeout=0.5):
            if r.ok is not None:
                seen.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
        if want <= seen:
            return True
        time.sleep(0.1)
    return False


def main(conf: zenoh.Config, log: dict[str, np.ndarray], vehicle_id: str = "ego", realtime: bool = False,
         rate: float = 100.0, resend_timeout: float = 0.3, wait_for: list[str] | None = None,
         wait_timeout: float = 60.0, stop: threading.Event | None = None, quiet: bool = False) -> int:
    stop = stop or threading.Event()
    n = len(log["t"])
    truth = has_truth(log) and all(c in log for c in TRUTH)
    rows = []
    for k in range(n):   # validate everything before publishing: a bad row would stall lockstep
        s = {c: float(log[c][k]) for c in MEASURED}
        msg = schema.make_message("sensors", s, seq=k, stage=STAGE)
        try:
            schema.validate("sensors", msg)
        except schema.SchemaError as e:
            print(f"{STAGE}: error: sample {k} does not fit the schema: {e}", file=sys.stderr)
            return 3
        rows.append(s)
    run_id = uuid.uuid4().hex[:12]
    impl = f"{STAGE}:{'realtime' if realtime else 'lockstep'}"
    src = schema.new_src()           # tells this source from another one on the same vehicle id
    counters: Counter[str] = Counter()
    rejected: Counter[str] = Counter()
    mu_q: queue.Queue = queue.Queue()
    mu_seen: set[int] = set()

    def on_query(query: zenoh.Query):
        d = {"vehicle": vehicle_id, "stage": STAGE, "impl": impl, "samples": n, "run": run_id,
             "published": counters["published"], "processed": counters["published"],
             "received": {"mu": counters["mu"]}, "rejected": dict(rejected), "counters": dict(counters)}
        query.reply(schema.stats_key(vehicle_id, STAGE), msgpack.packb(d, use_bin_type=True))

    with zenoh.open(conf) as session:
        pub_s = data_publisher(session, schema.key(vehicle_id, "sensors"), realtime)
        pub_t = data_publisher(session, schema.key(vehicle_id, "truth"), realtime)
        sub = session.declare_subscriber(schema.key(vehicle_id, "mu"), lambda s: mu_q.put(s.payload.to_bytes()))
        qbl = session.declare_queryable(schema.stats_key(vehicle_id, STAGE), on_query)
        token = session.liveliness().declare_token(schema.alive_key(vehicle_id, STAGE))
        rc = 0
        try:
            if wait_for and not wait_for_stages(session, vehicle_id, wait_for, wait_timeout, stop):
                if not stop.is_set():
                    print(f"{STAGE}: error: stages not alive after {wait_timeout} s: {wait_for}", file=sys.stderr)
                    rc = 4
                return rc

            def drain(block_s: float):
                try:
                    data = mu_q.get(timeout=block_s) if block_s > 0 else mu_q.get_nowait()
                except queue.Empty:
                    return None
                try:
                    m = schema.decode("mu", data)
                except schema.SchemaError as e:
                    rejected[e.reason] += 1
                    return None
                if m.get("run") not in (None, run_id):
                    counters["stale"] += 1
                    return None
                counters["mu"] += 1
                mu_seen.add(int(m["seq"]))
                return int(m["seq"])

            def publish(k: int):
                if truth:
                    pub_t.put(schema.encode("truth", {c: float(log[c][k]) for c in ("t",) + TRUTH},
                                            seq=k, stage=STAGE, run=run_id, impl=impl, src=src))
                pub_s.put(schema.encode("sensors", rows[k], seq=k, stage=STAGE, run=run_id, impl=impl, src=src))
                counters["published"] += 1

            t0 = time.monotonic()
            for k in range(n):
                if stop.is_set():
                    rc = 130
                    break
                if realtime:
                    delay = t0 + k / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    publish(k)
                    while drain(0) is not None:
                        pass
                    continue
                publish(k)
                deadline = time.monotonic() + resend_timeout
                while k not in mu_seen:
                    if stop.is_set():
                        break
                    drain(0.05)
                    if k not in mu_seen and time.monotonic() > deadline:
                        pub_s.put(schema.encode("sensors", rows[k], seq=k, stage=STAGE, run=run_id, impl=impl, src=src))
                        counters["resent"] += 1
                        deadline = time.monotonic() + resend_timeout
            if realtime and rc == 0:   # give the last samples a moment to come back
                end = time.monotonic() + 1.0
                while len(mu_seen) < n and time.monotonic() < end:
                    drain(0.05)
                lost = n - len(mu_seen)
                if not quiet:
                    print(f"{STAGE}: published {n} samples in real time at {rate} Hz, mu back for "
                          f"{len(mu_seen)} within 1 s of the end ({lost} not (yet) back)", file=sys.stderr)
            elif rc == 0 and not quiet:
                print(f"{STAGE}: published {n} samples in lockstep ({counters['resent']} re-sent)",
                      file=sys.stderr)
        finally:
            for obj in (token, sub, qbl, pub_s, pub_t):
                try:
                    obj.undeclare()
                except Exception:  # noqa: BLE001
                    pass
    return rc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--vehicle-id", default="ego", help="vehicle id in the keys vdse/<id>/... (default: ego)")
    parser.add_argument("--vehicle", metavar="FILE", default=None,
                        help="vehicle TOML file (without --car: the plant's vehicle data; with --car: not used here)")
    parser.add_argument("--car", metavar="NAME|FILE", default=None,
                        help="simulated car (services/sensor_sim/cars: paper_car, suv; or a car file)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--scenario", default="serpentine", help="scenario name or TOML path (default: serpentine)")
    src.add_argument("--log", metavar="FILE", default=None, help="publish this CSV log instead of simulating")
    parser.add_argument("--rate", type=float, default=100.0, help="sample rate [Hz] (and pacing in --realtime)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    parser.add_argument("--clean-sensors", action="store_true", help="simulate without sensor noise")
    parser.add_argument("--max-samples", type=int, default=None, help="publish only the first N samples")
    parser.add_argument("--realtime", action="store_true", help="pace by the wall clock; do not wait for mu")
    parser.add_argument("--resend-timeout", type=float, default=0.3,
                        help="lockstep: re-publish the pending sample after this many seconds without its mu")
    parser.add_argument("--wait-for", default="", metavar="STAGE,...",
                        help="wait until these stages are alive (liveliness) before the first sample")
    parser.add_argument("--wait-timeout", type=float, default=60.0, metavar="S",
                        help="give up (exit 4) when the --wait-for stages are not alive after S s; a stage is alive once "
                             "warmed up, ~24 s on a cold compile cache (default 60)")


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vdse-sensor-sim", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    from services.common.logformat import LogError
    from services.common.params import ConfigError
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        log = load_source(args)
        conf = get_config_from_args(args)
    except (ConfigError, LogError) as e:
        print(f"vdse-sensor-sim: error: {e}", file=sys.stderr)
        return 2
    use_edge_runtime()
    zenoh.init_log_from_env_or("error")
    wait_for = [s for s in args.wait_for.split(",") if s]
    return main(conf, log, args.vehicle_id, args.realtime, args.rate, args.resend_timeout, wait_for,
                args.wait_timeout, stop)
