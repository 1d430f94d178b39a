"""The numba kernels (services/*/fast.py, vdse/batch.py) against the numpy reference cores: every output within
1e-9 (absolute below 1, relative above) over simulated logs, validity flags identical."""
import dataclasses

import numpy as np
import pytest

pytest.importorskip("numba")

from services.mu_sp.core import FrictionConfig  # noqa: E402
from services.mu_sp.fast import NUMBA_FRICTION_ESTIMATORS, interp  # noqa: E402
from services.sensor_sim.core import load_scenario, simulate  # noqa: E402
from services.state_ckf import srckf  # noqa: E402
from services.state_ckf.core import StateFilterConfig  # noqa: E402
from services.state_ckf.fast import NUMBA_STATE_FILTERS, numba_available, tria  # noqa: E402
from services.tire_force_rls.fast import NumbaTireForceRLS  # noqa: E402
from vdse.batch import BatchEstimator, FusedEstimator  # noqa: E402
from vdse.estimator import MU_KEYS, Estimator  # noqa: E402
from services.common.logformat import ESTIMATES, MEASURED  # noqa: E402

TOL = 1e-9
_LOGS: dict = {}
_REFS: dict = {}


def log_rows(scenario: str, n: int):
    if scenario not in _LOGS:
        log = simulate(load_scenario(scenario), rate_hz=100, seed=0)
        _LOGS[scenario] = {k: np.asarray(log[k], dtype=float) for k in MEASURED}
    cols = _LOGS[scenario]
    n = min(n, len(cols["t"]))
    return [{k: float(cols[k][i]) for k in MEASURED} for i in range(n)]


def make_estimator(sf, mm, sf_cfg=None, fr_cfg=None):
    est = Estimator(state_filter=sf, mu_method=mm)
    if sf_cfg is not None:
        est.ckf = type(est.ckf)(est.vehicle, sf_cfg)
    if fr_cfg is not None:
        est.friction = type(est.friction)(est.vehicle, fr_cfg)
    est.reset()
    return est


# (state filter, friction, scenario, samples, StateFilterConfig overrides, FrictionConfig overrides)
CASES = {
    "asrckf-sp-serpentine": ("asrckf", "sp", "serpentine", 1000, {}, {}),
    "asrckf-sp-split": ("asrckf", "sp", "split_accel_brake", 1201, {}, {}),   # wheel lock-up at samples 301-382
    # the paper's fixed Q/R with the relaxed tire diverge on split_accel_brake (docs/evaluation.md), and a
    # diverging filter amplifies rounding (numba vs numpy 2.5e-8 by sample 867): this case uses the paper's model
    "srckf-ss-split": ("srckf", "ss", "split_accel_brake", 1201, {"lateral_relaxation": 0.0}, {}),
    "srckf-ss-serpentine": ("srckf", "ss", "serpentine", 600, {}, {}),
    "asrckf-nowheel-paper-split": ("asrckf", "sp", "split_accel_brake", 600,
                                   {"wheel_speed_measurement": False}, {"block3_rule": "paper"}),
    "asrckf-norelax-serpentine": ("asrckf", "sp", "serpentine", 600, {"lateral_relaxation": 0.0}, {}),
    "srckf-relax-serpentine": ("srckf", "sp", "serpentine", 600, {"lateral_relaxation": 0.45}, {}),
}


def reference(case):
    """One pass of the reference chain, recording each stage's inputs and outputs."""
    if case in _REFS:
        return _REFS[case]
    sf, mm, scen, n, sfo, fro = CASES[case]
    sf_cfg = dataclasses.replace(StateFilterConfig(), **sfo)
    fr_cfg = dataclasses.replace(FrictionConfig(), **fro)
    est = make_estimator(sf, mm, sf_cfg, fr_cfg)
    rows = log_rows(scen, n)
    rec = {"rows": rows, "rls": [], "ckf": [], "mu": [], "est": [], "sf_cfg": sf_cfg, "fr_cfg": fr_cfg, "est_obj": est}
    for s in rows:
        est.rls_state, force = est.rls.step(est.rls_state, s)
        ckf_in = {**s, **force}
        if est.last_mu is not None:
            ckf_in.update({k: est.last_mu[k] for k in MU_KEYS})
        est.ckf_state, state = est.ckf.step(est.ckf_state, ckf_in)
        est.mu_state, mu = est.friction.step(est.mu_state, state)
        est.last_mu = mu
        rec["rls"].append((s, force))
        rec["ckf"].append((ckf_in, state))
        rec["mu"].append((state, mu))
        rec["est"].append([float({**state, **mu}[c]) for c in ESTIMATES])
    rec["est"] = np.array(rec["est"])
    _REFS[case] = rec
    return rec


def assert_close(a, b, what):
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    assert a.shape == b.shape, what
    err = np.abs(a - b) / np.maximum(1.0, np.abs(b))
    bad = ~(err <= TOL) & ~(np.isnan(a) & np.isnan(b))
    assert not bad.any(), f"{what}: max err {np.nanmax(err):.3g} at {np.argwhere(bad)[:3].tolist()}"


def assert_outputs_close(fast_outs, ref_outs, stage):
    assert list(fast_outs[0].keys()) == list(ref_outs[0].keys()), stage
    for k in ref_outs[0]:
        ref = np.array([o[k] for o in ref_outs], dtype=float)
        got = np.array([o[k] for o in fast_outs], dtype=float)
        if k.startswith("mu_valid"):
            np.testing.assert_array_equal(got, ref, err_msg=f"{stage} {k}")
        else:
            assert_close(got, ref, f"{stage} {k}")


def test_numba_is_used():
    assert numba_available()


def test_tria_kernel_is_the_unique_lower_factor():
    rng = np.random.default_rng(3)
    for n, k in ((3, 9), (4, 10), (3, 10), (4, 9)):
        for scale in (1.0, 1e-4):
            A = rng.normal(size=(n, k)) * scale * np.array([1.0, 10.0, 1e-3, 1.0])[:n, None]
            L = np.full((n, n), np.nan)
            tria(A.copy(), n, k, L)
            ref = srckf.tria(A)
            assert np.all(np.triu(L, 1) == 0.0) and np.all(np.diag(L) >= 0.0)
            np.testing.assert_allclose(L, ref, rtol=1e-12, atol=1e-14 * scale)
    A = np.zeros((3, 9))                      # rank-deficient (the factor is not unique then): finite, L L^T = A A^T
    A[0, 0], A[2, 1] = 2.0, -3.0
    L = np.empty((3, 3))
    tria(A.copy(), 3, 9, L)
    assert np.all(np.isfinite(L)) and np.all(np.triu(L, 1) == 0.0) and np.all(np.diag(L) >= 0.0)
    np.testing.assert_allclose(L @ L.T, A @ A.T)


def test_interp_kernel_is_np_interp():
    xp = np.cumsum(np.random.default_rng(0).uniform(0.1, 1.0, 50))
    fp = np.log(xp) * 3.0
    xs = np.concatenate([np.linspace(xp[0] - 1, xp[-1] + 1, 997), xp, [np.nan]])
    got = np.array([interp(x, xp, fp) for x in xs])
    ref = np.interp(xs, xp, fp)
    np.testing.assert_allclose(got, ref, rtol=1e-15, atol=0)
    assert np.isnan(got[-1])


@pytest.mark.parametrize("case", list(CASES))
def test_stages_match_reference(case):
    rec = reference(case)
    sf, mm = CASES[case][:2]
    est = rec["est_obj"]
    rls = NumbaTireForceRLS(est.vehicle, est.rls.config)
    ckf = NUMBA_STATE_FILTERS[sf](est.vehicle, rec["sf_cfg"])
    fr = NUMBA_FRICTION_ESTIMATORS[mm](est.vehicle, rec["fr_cfg"])
    for stage, obj in (("rls", rls), ("ckf", ckf), ("mu", fr)):
        st = obj.initial_state()
        outs = []
        for inp, _ in rec[stage]:
            st, o = obj.step(st, inp)
            outs.append(o)
        assert_outputs_close(outs, [o for _, o in rec[stage]], f"{case} {stage}")


@pytest.mark.parametrize("case", ["asrckf-sp-split", "srckf-ss-serpentine"])     # default configs
def test_fused_chain_matches_reference(case):
    rec = reference(case)
    sf, mm = CASES[case][:2]
    fe = FusedEstimator(state_filter=sf, mu_method=mm)
    got = np.array([[r[c] for c in ESTIMATES] for r in (fe.step(s) for s in rec["rows"])])
    assert_close(got, rec["est"], f"{case} fused")


def test_reinitialised_from_outputs():
    rec = reference("asrckf-sp-split")
    est = rec["est_obj"]
    ref = type(est.ckf)(est.vehicle, est.ckf.config)
    fast = NUMBA_STATE_FILTERS["asrckf"](est.vehicle, est.ckf.config)
    k0 = 290
    snap = rec["ckf"][k0][1]
    s_ref, s_fast = ref.initial_state(snap), fast.initial_state(snap)
    outs_ref, outs_fast = [], []
    for inp, _ in rec["ckf"][k0 + 1:k0 + 120]:
        s_ref, o = ref.step(s_ref, inp)
        outs_ref.append(o)
        s_fast, o = fast.step(s_fast, inp)
        outs_fast.append(o)
    assert_outputs_close(outs_fast, outs_ref, "ckf from outputs")


def test_batch_of_copies_and_of_different_logs_and_configs():
    names = ["asrckf-sp-serpentine", "asrckf-sp-split", "asrckf-nowheel-paper-split", "asrckf-sp-serpentine"]
    recs = [reference(c) for c in names]
    T = 600
    cols = {k: np.array([[r["rows"][t][k] for r in recs] for t in range(T)]) for k in MEASURED}
    be = BatchEstimator(len(names), state_filter="asrckf", mu_method="sp",
                        state_filter_config=[r["sf_cfg"] for r in recs], friction_config=[r["fr_cfg"] for r in recs])
    out = be.run(cols)
    for j, r in enumerate(recs):
        got = np.stack([out[c][:, j] for c in ESTIMATES], axis=1)
        assert_close(got, r["est"][:T], f"batch vehicle {j} ({names[j]})")
    # N copies of one log: every vehicle equals the single-vehicle reference
    rec = reference("asrckf-sp-split")
    n, T = 7, 400
    be = BatchEstimator(n)
    for t in range(T):
        o = be.step({k: np.full(n, rec["rows"][t][k]) for k in MEASURED})
        for j, c in enumerate(ESTIMATES):
            assert_close(o[c], np.full(n, rec["est"][t, j]), f"copies t={t} {c}")


def test_parallel_and_whole_log_kernels_equal_per_sample_serial():
    rec = reference("asrckf-sp-split")
    n, T = 5, 350
    rng = np.random.default_rng(0)
    sens = np.array([[[rec["rows"][t][k]] * n for k in MEASURED] for t in range(T)])
    sens[:, MEASURED.index("steer"), :] += rng.normal(scale=1e-3, size=(T, n))      # the vehicles differ
    ser = BatchEstimator(n)
    a = np.array([ser.step_array(sens[t]) for t in range(T)])                      # per sample, serial
    for parallel in (False, True):
        np.testing.assert_array_equal(BatchEstimator(n, parallel=parallel).run_array(sens), a)   # whole log
    par = BatchEstimator(n, parallel=True)
    b = np.array([par.step_array(sens[t]) for t in range(20)])                     # per sample, prange
    np.testing.assert_array_equal(b, a[:20])
