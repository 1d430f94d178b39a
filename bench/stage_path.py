"""The stages' own per-message Python path, without Zenoh: decode, sequence, core step, encode.

    python bench/stage_path.py [--samples 2000] [--runs 5] [--profile STAGE]

Runs the three stage runners (``services/common/runner.py``, real-time mode, as the live services)
in one process, chained by hand: the sensors payloads of the cached serpentine log go to
``tire_force_rls``; what it publishes, with the sensors, to ``state_ckf``; its state to ``mu_sp``; and
mu back to ``state_ckf`` as feedback -- the very bytes the services would exchange. The transport is a
``FakeTransport`` (services/common/transport.py) whose publishers only record what they put, so the
figures are the stage's own CPU per sample (``time.process_time``, median of ``--runs``), split into the core's ``step`` and the rest
(``StageRunner.feed``: schema decode and validation, the sequencer, schema encode). ``codec`` is the part
of the rest that bare decoding/encoding of the same payloads with the shipped codec (msgspec) costs (timed separately, same process): with
``core.step`` it is the floor of any Python stage on this wire format. What a live
process adds on top is the Zenoh receive/put and the thread hand-off (``bench/zenoh_relay.py``).
``--profile STAGE`` prints a cProfile of that stage's calls instead (cProfile roughly doubles them).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import statistics
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout, whichever is installed
from services.common import schema  # noqa: E402
from vdse.benchinfo import machine_line  # noqa: E402
from vdse.pipeline.measure import STAGES, Chain, sensor_payloads, source_log  # noqa: E402


def codec_cost(wire: list) -> float:
    """CPU seconds to decode every input payload and re-encode every output of one stage with the shipped
    codec (services.common.schema's msgspec decoder and encoder): what any stage in Python on this wire format pays
    per message, before validation, sequencing and its core."""
    dec, enc = schema._DECODER.decode, schema._ENCODER.encode
    outs = [dec(o) for _, o in wire if o is not None]
    t0 = time.process_time()
    for p, _ in wire:
        dec(p)
    for m in outs:
        enc(m)
    return time.process_time() - t0


def core_share(chain: Chain) -> dict[str, float]:
    """CPU seconds spent in each stage's core.step (wrapped timer)."""
    acc = dict.fromkeys(STAGES, 0.0)
    for n, r in chain.runners.items():
        make = r.spec.make_core

        def wrapped(vid, make=make, n=n):
            core = make(vid)
            step = core.step

            def timed_step(state, inputs):
                t0 = time.process_time()
                try:
                    return step(state, inputs)
                finally:
                    acc[n] += time.process_time() - t0
            core.step = timed_step
            return core
        r.spec.make_core = wrapped
    return acc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--profile", choices=STAGES, default=None)
    args = ap.parse_args(argv)
    print("== vdse bench: stage_path (the stage runners' per-message path, no Zenoh)")
    print(machine_line())
    cols = source_log("serpentine", 1000.0, 5.0)
    n = min(args.samples, len(cols["t"]))
    runs = []
    for r in range(args.runs + 1):              # run 0: warm-up (numba compile/load, first-vehicle setup)
        payloads = sensor_payloads(cols, n, f"bench-{uuid.uuid4().hex[:8]}")
        chain = Chain()
        acc = core_share(chain)
        if args.profile and r == args.runs:
            import cProfile
            import pstats
            chain.sample(payloads[0])
            prof = cProfile.Profile()
            chain.profile = (args.profile, prof)
            for p in payloads[1:]:
                chain.sample(p)
            pstats.Stats(prof).sort_stats("tottime").print_stats(25)
            return 0
        for p in payloads:
            chain.sample(p)
        if r:
            runs.append({s: (chain.cpu[s] / n * 1e6, acc[s] / n * 1e6, codec_cost(chain.wire[s]) / n * 1e6)
                         for s in STAGES})
    print(f"{n} samples per run, median of {args.runs} runs (us CPU per sample)")
    print(f"{'stage':16s} {'path':>9s} {'core.step':>10s} {'rest':>9s} {'of it codec':>12s}")
    tot = [0.0, 0.0, 0.0]
    for s in STAGES:
        path, core, codec = (statistics.median(r[s][j] for r in runs) for j in range(3))
        tot[0] += path
        tot[1] += core
        tot[2] += codec
        print(f"{s:16s} {path:9.1f} {core:10.1f} {path - core:9.1f} {codec:12.1f}")
    print(f"{'total':16s} {tot[0]:9.1f} {tot[1]:10.1f} {tot[0] - tot[1]:9.1f} {tot[2]:12.1f}")
    print(f"floor of any Python stage on this wire (codec + core.step): {tot[1] + tot[2]:.1f} us per sample")
    return 0


if __name__ == "__main__":
    sys.exit(main())
