"""services/common/sequencer.py without Zenoh: seq ordering, joins, feedback, duplicates, realtime counts."""
from services.common.sequencer import CACHE, VehicleSequencer


class EchoCore:
    """Fake core: the output is the inputs plus a step counter."""

    def initial_state(self, from_outputs=None):
        return 0

    def step(self, state, inputs):
        return state + 1, {**inputs, "n": state + 1}


def m(seq, run="r", **f):
    return {"seq": seq, "schema": 1, "stage": "x", "run": run, "t": seq * 0.01, **f}


def test_single_input_in_order_with_buffering():
    s = VehicleSequencer(EchoCore, ("sensors",))
    assert [o[0] for o in s.feed("sensors", m(5))] == [5]          # first seen is the start
    assert s.feed("sensors", m(7)) == []                            # buffered
    outs = s.feed("sensors", m(6))
    assert [o[0] for o in outs] == [6, 7] and [o[1]["n"] for o in outs] == [2, 3]
    assert s.feed("sensors", m(4)) == [] and s.counters["stale"] == 1


def test_duplicate_republishes_cached_output():
    s = VehicleSequencer(EchoCore, ("sensors",))
    s.feed("sensors", m(0))
    (seq, out, env, rep), = s.feed("sensors", m(0))
    assert seq == 0 and rep and out["n"] == 1 and env["run"] == "r"
    assert s.counters["processed"] == 1 and s.counters["duplicates"] == 1


def test_join_and_feedback_lockstep():
    s = VehicleSequencer(EchoCore, ("sensors", "tire_force"), feedback="mu", feedback_fields=("mu_fl",))
    s.feed("sensors", m(0, a=1.0))
    (o,) = s.feed("tire_force", m(0, fx=2.0))
    assert o[1]["a"] == 1.0 and o[1]["fx"] == 2.0 and "mu_fl" not in o[1]      # start: no mu yet
    s.feed("sensors", m(1))
    assert s.feed("tire_force", m(1)) == []                                    # waits for mu(0)
    (o,) = s.feed("mu", m(0, mu_fl=0.7, mu_valid_fl=1.0))
    assert o[0] == 1 and o[1]["mu_fl"] == 0.7 and "mu_valid_fl" not in o[1]
    assert o[1]["t"] == 0.01                                                   # t of the sample, not of mu


def test_new_run_resets():
    s = VehicleSequencer(EchoCore, ("sensors",))
    s.feed("sensors", m(0, run="a"))
    s.feed("sensors", m(1, run="a"))
    (o,) = s.feed("sensors", m(0, run="b"))
    assert o[1]["n"] == 1 and s.counters["resets"] == 1


def test_realtime_counts_lost_and_late_and_uses_latest_feedback():
    s = VehicleSequencer(EchoCore, ("sensors",), feedback="state", realtime=True)
    s.feed("sensors", m(0))
    s.feed("state", m(0, mu=0.3))
    s.feed("state", m(1, mu=0.4))
    (o,) = s.feed("sensors", m(3))
    assert o[1]["mu"] == 0.4 and s.counters["lost"] == 2
    assert s.feed("sensors", m(2)) == [] and s.counters["late"] == 1


def test_realtime_held_backlog_is_skipped_by_the_next_fresh_sample():
    """Inputs the runner holds (they waited too long) are buffered, not stepped; the next input fed
    without hold that completes a sample steps it, the held samples are counted lost, later arrivals of
    them late."""
    s = VehicleSequencer(EchoCore, ("sensors", "tire_force"), realtime=True)
    s.feed("sensors", m(0))
    assert [o[0] for o in s.feed("tire_force", m(0))] == [0]
    s.hold = True
    for k in range(1, 6):
        assert s.feed("sensors", m(k)) == []
        if k < 5:
            assert s.feed("tire_force", m(k)) == []       # samples 1-4 complete but held, 5 incomplete
    s.hold = False
    (o,) = s.feed("tire_force", m(5))
    assert o[0] == 5 and o[1]["n"] == 2                   # one step, on the fresh sample
    assert s.counters["lost"] == 4 and s.counters["processed"] == 2
    assert all(not b for b in s.buf.values())
    assert s.feed("sensors", m(3)) == [] and s.counters["late"] == 1

def test_realtime_feedback_buffer_stays_small_and_still_counts_duplicates():
    """Real time keeps only the newest feedback messages (it steps with the latest one): a long run must not
    grow a buffer that every message then searches."""
    s = VehicleSequencer(EchoCore, ("sensors",), feedback="mu", realtime=True)
    for k in range(3 * CACHE):
        s.feed("sensors", m(k))
        s.feed("mu", m(k, mu=0.01 * (k % 50)))
    assert len(s.fb) == CACHE and min(s.fb) == 2 * CACHE
    s.feed("mu", m(3 * CACHE - 1, mu=0.9))
    assert s.counters["duplicates"] == 1
    (o,) = s.feed("sensors", m(3 * CACHE))
    assert o[0] == 3 * CACHE and s.counters["lost"] == 0 and s.counters["processed"] == 3 * CACHE + 1


class SeedCore:
    """Fake core that resumes from its last output (state = that output's ``n``) and checks a seed's ``n``."""

    def initial_state(self, from_outputs=None):
        return int(from_outputs["n"]) if from_outputs is not None else 0

    def step(self, state, inputs):
        return state + 1, {**inputs, "n": state + 1}

    def seed_consistent(self, from_outputs, inputs):
        return None if from_outputs["n"] < 10_000 else "n too large"


def _seeded(**seed_fields):
    seed = {"state": m(99, n=41, **seed_fields)}
    return VehicleSequencer(SeedCore, ("sensors",), output="state", seed=seed)


def test_a_plausible_resume_seed_is_taken():
    s = _seeded()
    (o,) = s.feed("sensors", m(100))
    assert o[1]["n"] == 42 and s.resumed_from == {"state": 99} and s.counters["seed_rejected"] == 0


def test_a_resume_seed_that_claims_a_future_or_wrong_physics_is_dropped():
    cases = {"seq": {"seq": 100 + 5000}, "t": {"t": 100 * 0.01 + 5.0}, "core": {"n": 50_000}}
    for name, over in cases.items():
        seed = {"state": {**m(99, n=41), **over}}
        s = VehicleSequencer(SeedCore, ("sensors",), output="state", seed=seed)
        (o,) = s.feed("sensors", m(100))
        assert o[1]["n"] == 1, name                     # started fresh, not from the seed
        assert s.resumed_from == {} and s.counters["seed_rejected"] == 1, name
        kind, text = s.events[-1]
        assert kind == "seed_rejected" and "dropped" in text, name


def test_a_re_sent_sample_just_before_the_seed_keeps_it():
    s = _seeded()
    (o,) = s.feed("sensors", m(98))                     # the source re-sent an older sample after a crash
    assert o[1]["n"] == 42 and s.counters["seed_rejected"] == 0


def test_a_forged_feedback_seed_is_not_used():
    seed = {"mu": m(10**12, mu_fl=0.1)}
    s = VehicleSequencer(EchoCore, ("sensors",), feedback="mu", feedback_fields=("mu_fl",), seed=seed)
    (o,) = s.feed("sensors", m(0))
    assert "mu_fl" not in o[1] and s.counters["seed_rejected"] == 1
    s.feed("sensors", m(1))
    (o,) = s.feed("mu", m(0, mu_fl=0.7))
    assert o[1]["mu_fl"] == 0.7


def test_the_state_filter_checks_a_seed_against_the_wheel_speeds_and_the_gyro():
    from services.state_ckf.core import make_state_filter
    f = make_state_filter("asrckf")
    R = f.vehicle.vehicle.wheel_radius
    live = {"yaw_rate": 0.1, **{f"omega_{w}": 20.0 / R for w in ("fl", "fr", "rl", "rr")}}
    assert f.seed_consistent({"vx": 20.5, "yaw_rate": 0.12}, live) is None
    assert "wheel speeds" in f.seed_consistent({"vx": 60.0, "yaw_rate": 0.1}, live)
    assert "gyro" in f.seed_consistent({"vx": 20.0, "yaw_rate": 1.5}, live)
    braking = {**live, "omega_fl": 2.0 / R, "omega_rl": 2.0 / R}     # ABS holds two wheels far below v_X
    assert f.seed_consistent({"vx": 20.0, "yaw_rate": 0.1}, braking) is None
