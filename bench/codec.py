"""The wire codec: msgspec (what services.common.schema uses) against msgpack-python, on the pipeline's own payloads.

    python bench/codec.py [--samples 2000] [--runs 5]

Runs the three stage runners in one process as `stage_path.py` does (vdse.pipeline.measure.Chain, cached serpentine log)
to collect the very payloads the services exchange (sensors, tire_force, state, mu), then times, per
topic and in the same process: decoding each payload with msgpack-python (``unpackb(raw=False,
strict_map_key=True)``, the codec before) and with msgspec (``services.common.schema``'s decoder), and re-encoding
the decoded maps with each (``packb(use_bin_type=True, use_single_float=False)`` against msgspec's
encoder). Also checks that both decoders give equal maps and both encoders the same bytes. Prints us per
message (median of ``--runs``) and the ratio msgpack / msgspec.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
import uuid
from pathlib import Path

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout, whichever is installed
from vdse.benchinfo import machine_line  # noqa: E402
from vdse.pipeline.measure import Chain, sensor_payloads, source_log  # noqa: E402

from services.common import schema  # noqa: E402

INPUT_OF = {"tire_force_rls": "sensors", "mu_sp": "state"}   # stage -> the topic of its stepping input


def payloads_by_topic(n: int) -> dict[str, list[bytes]]:
    cols = source_log("serpentine", 1000.0, 5.0)
    chain = Chain()
    sensors = sensor_payloads(cols, min(n, len(cols["t"])), f"bench-{uuid.uuid4().hex[:8]}")
    for p in sensors:
        chain.sample(p)
    out = {"sensors": sensors}
    out["tire_force"] = [o for _, o in chain.wire["tire_force_rls"] if o is not None]
    out["state"] = [o for _, o in chain.wire["state_ckf"] if o is not None]
    out["mu"] = [o for _, o in chain.wire["mu_sp"] if o is not None]
    return out


def per_msg(fn, items) -> float:
    t0 = time.process_time()
    for x in items:
        fn(x)
    return (time.process_time() - t0) / len(items) * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args(argv)
    print("== vdse bench: codec (msgpack-python vs msgspec on the pipeline's payloads)")
    print(f"{machine_line()}; msgpack {'.'.join(map(str, msgpack.version))}, msgspec {schema.msgspec.__version__}")
    topics = payloads_by_topic(a.samples)
    old_dec = lambda p: msgpack.unpackb(p, raw=False, strict_map_key=True)  # noqa: E731
    old_enc = lambda m: msgpack.packb(m, use_bin_type=True, use_single_float=False)  # noqa: E731
    print(f"{'topic':12s} {'n':>5s} {'bytes':>6s} {'decode msgpack':>15s} {'msgspec':>8s} {'ratio':>6s}"
          f" {'encode msgpack':>15s} {'msgspec':>8s} {'ratio':>6s}  same")
    for topic, items in topics.items():
        maps = [old_dec(p) for p in items]
        same = all(schema._DECODER.decode(p) == m for p, m in zip(items, maps)) and \
            all(schema._ENCODER.encode(m) == old_enc(m) for m in maps)
        r = [(per_msg(old_dec, items), per_msg(schema._DECODER.decode, items),
              per_msg(old_enc, maps), per_msg(schema._ENCODER.encode, maps)) for _ in range(a.runs)]
        d0, d1, e0, e1 = (statistics.median(x[j] for x in r) for j in range(4))
        size = statistics.median(len(p) for p in items)
        print(f"{topic:12s} {len(items):5d} {size:6.0f} {d0:15.2f} {d1:8.2f} {d0 / d1:6.2f}"
              f" {e0:15.2f} {e1:8.2f} {e0 / e1:6.2f}  {'yes' if same else 'NO'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
