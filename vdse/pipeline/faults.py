"""Fault injection for the reliability tests: malformed messages, lossy/reordering send orders, slow cores.

* :func:`malformed` -- one message for a topic that the schema must reject (random bytes, wrong msgpack
  types, missing fields, NaN/inf, absurd values, bad version, truncated or trailing bytes), built from a
  valid message of that topic so that it carries a real seq and run id: if a stage accepted it, it would
  change the estimates.
* :func:`lossy_order` -- the order in which a lossy, reordering link delivers samples 0..n-1.
* :func:`slow_rls_core` -- ``--core vdse.pipeline.faults:slow_rls_core``: the real RLS core, sleeping
  ``VDSE_SLOW_CORE_S`` s (default 0.02) per step, to make a real-time stage fall behind.
* :func:`with_gap`, :func:`with_jump` -- a log with a gap in its samples, or with its clock stepped.
"""
from __future__ import annotations

import math
import os
import random
import time
from typing import Any, Mapping

import msgpack
import numpy as np

from services.common import schema

CATEGORIES = ("random_bytes", "not_a_map", "non_str_key", "missing_field", "wrong_type", "not_finite",
              "out_of_range", "bad_version", "truncated", "trailing")

_WRONG = ("fast", True, False, None, [1.0, 2.0], {"x": 1.0}, b"\x00\x01")


def _fields(topic: str):
    return list(schema.ENVELOPE_FIELDS) + list(schema.FIELDS[topic])


def _absurd(f, rng: random.Random) -> Any:
    if f.kind == "int":          # seq
        return -rng.randint(1, 10**6)
    if f.kind == "floats9":
        return [rng.choice([1e300 * 10, float("nan")])] * 9 if rng.random() < 0.5 else [0.0] * rng.choice([0, 3, 8, 10])
    lo, hi = f.lo, f.hi
    span = (hi - lo) if lo is not None and hi is not None else 1.0
    if hi is not None and (lo is None or rng.random() < 0.5):
        return hi + span * rng.choice([1e-6, 0.01, 0.5, 10.0, 1e6]) + 1e-9
    return lo - span * rng.choice([1e-6, 0.01, 0.5, 10.0, 1e6]) - 1e-9


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _one(topic: str, base: Mapping[str, Any], cat: str, rng: random.Random) -> bytes:
    msg = dict(base)
    flds = _fields(topic)
    if cat == "random_bytes":
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 80)))
    if cat == "not_a_map":
        return _pack(rng.choice([[1, 2, 3], 7, -1, "sensors", None, 3.5, b"abc", [msg.get("seq", 0), 1.0], True]))
    if cat == "non_str_key":
        return _pack({**{k: v for k, v in msg.items()}, rng.randint(0, 9): 1.0})
    if cat == "missing_field":
        req = [f.name for f in flds if f.required]
        del msg[rng.choice(req)]
        return _pack(msg)
    if cat == "wrong_type":
        f = rng.choice([f for f in flds if f.name != "schema"])
        if f.kind == "str":
            msg[f.name] = rng.choice([1, 2.5, None, [1], True])
        elif f.kind == "int":
            msg[f.name] = rng.choice([1.5, "3", None, True, [1]])
        elif f.kind == "floats9":
            msg[f.name] = rng.choice(["cov", 1.0, None, ["a"] * 9, [1.0] * 9 + [None]])
        else:
            msg[f.name] = rng.choice(_WRONG)
        return _pack(msg)
    if cat == "not_finite":
        f = rng.choice([f for f in flds if f.kind in ("float", "floats9")])
        bad = rng.choice([math.nan, math.inf, -math.inf])
        if f.kind == "floats9":
            cov = list(msg[f.name])
            cov[rng.randrange(9)] = bad
            msg[f.name] = cov
        else:
            msg[f.name] = bad
        return _pack(msg)
    if cat == "out_of_range":
        cand = [f for f in flds if (f.lo is not None or f.hi is not None) and f.kind in ("float", "int")]
        if topic == "sensors" and rng.random() < 0.5:     # the absurd values named in the issue
            cand = [f for f in flds if f.name in ("ax", "ay", "steer", "omega_fl", "omega_fr", "omega_rl", "omega_rr")]
        if topic == "state" and rng.random() < 0.2:
            cand = [f for f in flds if f.kind == "floats9"]
        f = rng.choice(cand)
        msg[f.name] = _absurd(f, rng)
        return _pack(msg)
    if cat == "bad_version":
        msg["schema"] = rng.choice([0, 2, 99, -1, "1", True, None])
        return _pack(msg)
    good = _pack(msg)
    if cat == "truncated":
        return good[:rng.randrange(len(good))]
    if cat == "trailing":
        return good + bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 8)))
    raise ValueError(cat)


def malformed(topic: str, base: Mapping[str, Any], rng: random.Random) -> tuple[bytes, str]:
    """A payload for ``topic`` that :func:`services.common.schema.decode` rejects, and its category."""
    while True:
        cat = rng.choice(CATEGORIES)
        data = _one(topic, base, cat, rng)
        try:
            schema.decode(topic, data)
        except schema.SchemaError:
            return data, cat
        # (extremely rare: e.g. random bytes that happen to be a valid message) -- draw again


def lossy_order(n: int, drop: float, reorder: float, rng: random.Random) -> tuple[list[int], set[int], set[int]]:
    """Delivery order of samples 0..n-1 over a link that drops each sample with probability ``drop`` and
    swaps a kept sample with the next kept one with probability ``reorder`` (no sample is moved twice).
    Returns (order, dropped, delayed) where ``delayed`` are the samples delivered after their successor."""
    kept = [k for k in range(n) if not (0 < k < n - 1 and rng.random() < drop)]
    dropped = set(range(n)) - set(kept)
    order, delayed, i = [], set(), 0
    while i < len(kept):
        if i + 1 < len(kept) and i > 0 and rng.random() < reorder:
            order += [kept[i + 1], kept[i]]
            delayed.add(kept[i])
            i += 2
        else:
            order.append(kept[i])
            i += 1
    return order, dropped, delayed


class SlowCore:
    def __init__(self, core, delay: float):
        self.core, self.delay = core, delay

    def initial_state(self, from_outputs=None):
        return self.core.initial_state(from_outputs=from_outputs)

    def step(self, state, inputs):
        time.sleep(self.delay)
        return self.core.step(state, inputs)


def slow_rls_core(vehicle_cfg, args):
    from services.tire_force_rls.core import TireForceRLS
    return SlowCore(TireForceRLS(vehicle_cfg), float(os.environ.get("VDSE_SLOW_CORE_S", "0.02")))


def with_gap(log: Mapping[str, Any], t0: float, gap: float, dropped_max: float = 2.0):
    """The log with a gap of ``gap`` s after ``t0``: the samples in (t0, t0 + min(gap, dropped_max)] are
    dropped and t after them moves on by the rest, gap - min(gap, dropped_max) (the stages see only t: a gap
    of ``gap`` s after which the car is where the log has it).

    Parameters
    ----------
    log : mapping of str to arrays
        Columns of equal length, ``t`` among them [s].
    t0 : float
        Last sample before the gap [s].
    gap : float
        The gap's length [s].
    dropped_max : float
        The most samples dropped, in seconds of the log.

    Returns
    -------
    (dict, numpy.ndarray)
        The log with the gap, and the index of each of its samples in the original.
    """
    dropped = min(gap, dropped_max)
    t = np.asarray(log["t"])
    keep = np.flatnonzero((t <= t0) | (t > t0 + dropped))
    out = {k: np.asarray(v)[keep] for k, v in log.items()}
    out["t"] = np.where(out["t"] > t0, out["t"] + (gap - dropped), out["t"])
    return out, keep


def with_jump(log: Mapping[str, Any], t0: float, jump: float) -> dict:
    """The log with t moved by ``jump`` s after ``t0`` (a clock step, or a source restarted with another
    clock); nothing dropped.

    Parameters
    ----------
    log : mapping of str to arrays
    t0 : float
        [s]
    jump : float
        [s], either sign.

    Returns
    -------
    dict
    """
    t = np.asarray(log["t"]).copy()
    t[t > t0] += jump
    return dict(log, t=t)
