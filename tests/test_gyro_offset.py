"""The gyro's offset as a state of the state filter (services/state_ckf/core.py, "Gyro offset"): at rest the
gyro reads its offset alone (the z_6 row), the paper's filter (``yaw_rate_offset_std = 0``) takes the gyro for
r, a gap keeps what was learned, so does a filter resumed from its own last ``state`` message (which
carries the offset), and a car that pivots at the end of a split-mu stop does not teach it a wrong one
(z_6's gate)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from services.common.logformat import MEASURED
from services.common.params import WHEELS, load_vehicle
from services.state_ckf import core as ckf
from services.state_ckf.model import GYRO_OFFSET
from vdse import evaluation as ev
from vdse.estimator import Estimator

OFFSET = math.radians(0.5)          # [rad/s], 2.5 x the simulated gyro's 1-sigma
NOISE = math.radians(0.3)           # the simulated gyro's white noise [rad/s]


def _at_rest(n=500, dt=0.01, seed=4, gap_at=None, gap=0.0):
    """Sensor rows of a car standing still: wheels and accelerometers at 0, the gyro at OFFSET + noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n):
        t = k * dt + (gap if gap_at is not None and k * dt >= gap_at else 0.0)
        row = {"t": t, "ax": 0.0, "ay": 0.0, "steer": 0.0, "yaw_rate": OFFSET + rng.normal(0.0, NOISE)}
        for w in WHEELS:
            row[f"omega_{w}"] = 0.0
            row[f"fx_{w}"] = 0.0
        rows.append(row)
    return rows


def _run(rows, config=None, seed=None):
    """The offset state and the yaw rate output per row (``seed``: resumed from that ``state`` message),
    and the last output message."""
    filt = ckf.make_state_filter("asrckf", load_vehicle(), config)
    st = filt.initial_state(seed)
    offsets, yaw, out = [], [], None
    for row in rows:
        st, out = filt.step(st, row)
        offsets.append(float(st[0]["x"][GYRO_OFFSET]))
        yaw.append(out["yaw_rate"])
    _run.last = out
    return np.array(offsets), np.array(yaw)


def test_at_rest_the_gyro_reads_its_offset():
    b, r = _run(_at_rest())
    # 5 s at 100 Hz: the running mean of the readings, pulled toward 0 by the prior (0.3 deg/s against the
    # per-sample R of the gyro row) by under 15 %; without z_6 nothing observes b at rest
    assert abs(b[-1] - OFFSET) < 0.15 * OFFSET, math.degrees(b[-1])
    assert abs(np.mean(r[-100:])) < math.radians(0.1), math.degrees(np.mean(r[-100:]))


def test_without_the_offset_state_the_gyro_is_taken_for_the_yaw_rate():
    b, r = _run(_at_rest(), dataclasses.replace(ckf.StateFilterConfig(), yaw_rate_offset_std=0.0))
    assert np.all(b == 0.0)
    assert _run.last["yaw_rate_offset"] == 0.0 and _run.last["yaw_rate_offset_std"] == 0.0
    assert abs(np.mean(r[-100:]) - OFFSET) < math.radians(0.1), math.degrees(np.mean(r[-100:]))


def test_a_gap_keeps_the_offset_learned():
    b, _ = _run(_at_rest(n=600, gap_at=5.0, gap=1.0))      # the step at 5 s is a gap (1 s > gap_time)
    k = 500                                                  # the first sample after the gap
    assert abs(b[k] - b[k - 1]) < 0.02 * OFFSET, (math.degrees(b[k - 1]), math.degrees(b[k]))


def test_the_state_message_carries_the_offset_and_a_resume_keeps_it():
    rows = _at_rest(n=800)
    b, _ = _run(rows[:500])
    msg = dict(_run.last)
    assert msg["yaw_rate_offset"] == b[-1]
    assert 0.0 < msg["yaw_rate_offset_std"] < 0.5 * ckf.StateFilterConfig().yaw_rate_offset_std   # learned
    # resumed 2 s later (a restarted stage): the offset it had, its std grown by the random walk over the 2 s
    later = [dict(r, t=r["t"] + 2.0) for r in rows[500:]]
    filt = ckf.make_state_filter("asrckf", load_vehicle())
    st, out = filt.step(filt.initial_state(msg), later[0])
    drift = ckf.StateFilterConfig().yaw_rate_offset_drift
    assert abs(out["yaw_rate_offset"] - msg["yaw_rate_offset"]) < 0.02 * OFFSET
    grown = math.hypot(msg["yaw_rate_offset_std"], drift * math.sqrt(2.01))
    assert out["yaw_rate_offset_std"] <= grown + 1e-12
    assert out["yaw_rate_offset_std"] > 0.8 * grown      # one update at rest narrows it a little
    # a seed without the fields (another implementation of the stage) starts at 0 again
    no_offset = {k: v for k, v in msg.items() if not k.startswith("yaw_rate_offset")}
    b2, _ = _run(later[:1], seed=no_offset)
    assert abs(b2[0]) < 0.2 * OFFSET


def test_a_seed_with_an_implausible_offset_is_refused():
    b, _ = _run(_at_rest(n=200))
    filt = ckf.make_state_filter("asrckf", load_vehicle())
    live = dict(_at_rest(n=1)[0], t=5.0)
    assert filt.seed_consistent(_run.last, live) is None
    forged = dict(_run.last, yaw_rate_offset=0.2, yaw_rate_offset_std=1e-6)      # 11.5 deg/s
    assert "gyro offset" in filt.seed_consistent(forged, live)


def test_a_car_pivoting_at_a_split_mu_stop_stays_out_of_the_offset():
    """abs_split_mu_brake's car pivots about its locked wheels below 1 m/s at the stop (up to ~28 deg/s);
    without z_6's gate the row took the pivot for the offset (yaw-rate RMSE 4.4 deg/s)."""
    log = ev.simulate_cached("abs_split_mu_brake", 0, 100.0, None, None, "paper_car")
    true_offset = float(np.mean(log["yaw_rate"] - log["true_yaw_rate"]))
    est = Estimator()
    yaw = []
    for k in range(len(log["t"])):
        yaw.append(est.step({c: float(log[c][k]) for c in MEASURED})["yaw_rate"])
    rmse = float(np.sqrt(np.mean((np.array(yaw) - log["true_yaw_rate"]) ** 2)))
    b = float(est.state[0]["ckf"]["x"][GYRO_OFFSET])
    assert rmse < math.radians(1.0), math.degrees(rmse)
    assert abs(b - true_offset) < math.radians(0.3), (math.degrees(b), math.degrees(true_offset))
