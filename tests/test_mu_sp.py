"""Partitioned similarity principle (Eq. 37-50) and the slip-slope baseline."""
import numpy as np
import pytest

from services.mu_sp.core import FrictionConfig, SimilarityPrincipleFriction, SlipSlopeFriction
from services.common.params import load_vehicle
from services.common.tire import MagicFormulaTire

MUS = (0.2, 0.5, 0.85, 1.0)


def _point(tire, lam, alpha, mu, fz=2100.0):
    fx, _ = tire.combined_forces(lam, alpha, fz, mu)
    return tire.equivalent_slip(lam, alpha), tire.equivalent_utilization(lam, alpha, fx, fz)


def _slip_in_block(sp, mu, block, alpha):
    """A slip ratio whose equivalent slip lambda' falls in the given block for road mu."""
    b = sp.baseline
    target = {1: 0.6 * b.p_slip * mu, 2: 0.5 * (b.p_slip * mu + min(1.0, mu)), 3: 1.6 * mu}[block]
    lam = np.linspace(1e-4, 0.99, 20001)
    le = sp.tire.equivalent_slip(lam, alpha)
    return float(lam[np.argmin(np.abs(le - target))])


@pytest.mark.parametrize("mu", MUS)
@pytest.mark.parametrize("block", (1, 2, 3))
@pytest.mark.parametrize("alpha", (0.0, 0.03))
def test_sp_recovers_mu_in_each_block(mu, block, alpha):
    sp = SimilarityPrincipleFriction(load_vehicle())
    lam = _slip_in_block(sp, mu, block, alpha)
    if block == 3 and mu >= 0.85:
        lam = 0.99      # block III is only reached near lock-up on a high-friction road
    le, mu_u = _point(sp.tire, lam, alpha, mu)
    est, got_block = sp.mu_from_point(le, mu_u)
    if block == 3 and mu >= 0.85:
        assert got_block in (2, 3)
    else:
        assert got_block == block
    assert abs(est - mu) / mu < 0.01, (est, mu, lam)


def test_paper_block3_rule_error_is_reported():
    """The paper's k_mu rule (Eq. 50, block III) on this tire, next to the curve rule."""
    veh = load_vehicle()
    paper = SimilarityPrincipleFriction(veh, FrictionConfig(block3_rule="paper"))
    curve = SimilarityPrincipleFriction(veh)
    errs = []
    for mu in MUS[:2]:
        le, mu_u = _point(curve.tire, 0.9, 0.0, mu)
        ep, bp = paper.mu_from_point(le, mu_u)
        ec, bc = curve.mu_from_point(le, mu_u)
        assert bp == 3 and bc == 3
        errs.append(abs(ep - mu) / mu)
        assert abs(ec - mu) / mu < 1e-6
    print(f"paper block-III rule relative error at mu=0.2, 0.5 (lambda=0.9): {errs}")
    assert max(errs) > 0.02      # the reason the curve rule is the default


def test_baseline_constants_next_to_papers():
    """Block constants of our tire beside the paper's, with stated tolerances.

    Tolerances: the peak slip and k_lambda1 within 15 %: the Table 1 curve evaluated at the 2 kN
    nominal load peaks at lambda = 0.158 (the notes find the same), while the paper's peak point sits at
    theta_X = 0.14; everything set by the curve's height (peak mu, line, l2 slope, k_mu) within 3 %.
    """
    b = SimilarityPrincipleFriction(load_vehicle()).baseline
    rows = [("peak point lambda", b.p_slip, 0.14, 0.15), ("peak point mu", b.p_mu, 0.9815, 0.03),
            ("block-II slope k_lambda", b.k_lambda, -0.1403, 0.03), ("block-II intercept b_lambda", b.b_lambda, 1.0011, 0.03),
            ("k_lambda1", b.k_lambda1, 7.0107, 0.15), ("k_lambda2", b.k_lambda2, 0.8608, 0.03), ("k_mu", b.k_mu, 1.1617, 0.03)]
    print(f"\n{'constant':<28}{'ours':>10}{'paper':>10}{'rel.diff':>10}{'tol':>7}")
    for name, ours, paper, tol in rows:
        rel = abs(ours - paper) / abs(paper)
        print(f"{name:<28}{ours:>10.4f}{paper:>10.4f}{rel:>10.2%}{tol:>7.0%}")
        assert rel <= tol, name
    # internal consistency, as in the paper
    assert b.k_lambda1 == pytest.approx(b.p_mu / b.p_slip)
    assert b.k_mu == pytest.approx(1.0 / b.k_lambda2)


def test_other_tire_gives_other_constants():
    import dataclasses
    veh = load_vehicle()
    tire2 = dataclasses.replace(veh.tire, a=(1.5,) + veh.tire.a[1:])
    b1 = SimilarityPrincipleFriction(veh).baseline
    b2 = SimilarityPrincipleFriction(dataclasses.replace(veh, tire=tire2)).baseline
    assert abs(b1.k_lambda1 - b2.k_lambda1) > 0.1 and abs(b1.k_lambda2 - b2.k_lambda2) > 0.005


def _msg(tire, lam, alpha, mu, t, vx=15.0, fz=2100.0):
    fx, _ = tire.combined_forces(np.full(4, lam), np.full(4, alpha), fz, mu)
    m = {"t": t, "vx": vx}
    for i, w in enumerate(("fl", "fr", "rl", "rr")):
        m.update({f"slip_{w}": lam, f"alpha_{w}": alpha, f"fx_{w}": float(fx[i]), f"fz_{w}": fz})
    return m


def test_validity_flag_and_hold():
    sp = SimilarityPrincipleFriction(load_vehicle())
    st = sp.initial_state()
    out = {}
    persist = int(sp.config.persist)
    for k in range(persist):
        assert k == 0 or out["mu_valid_fl"] == 0.0     # not valid before `persist` samples in a row
        st, out = sp.step(st, _msg(sp.tire, 0.10, 0.0, 0.5, 0.01 * k))
    assert out["mu_valid_fl"] == 1.0 and abs(out["mu_fl"] - 0.5) < 0.005
    # linear region (tiny slip): unobservable -> flag 0, value held
    st, out = sp.step(st, _msg(sp.tire, 0.002, 0.0, 0.9, 0.1))
    assert out["mu_valid_fl"] == 0.0 and out["mu_fl"] == pytest.approx(0.5, abs=0.005)
    # standstill: not valid
    st, out = sp.step(st, _msg(sp.tire, 0.10, 0.0, 0.9, 0.2, vx=0.5))
    assert out["mu_valid_fl"] == 0.0


def test_slip_slope_baseline_in_linear_region():
    ss = SlipSlopeFriction(load_vehicle())
    st = ss.initial_state()
    for k in range(200):
        st, out = ss.step(st, _msg(ss.tire, 0.02, 0.0, 1.0, 0.01 * k))
    assert out["mu_valid_fl"] == 1.0
    assert 0.8 < out["mu_fl"] < 1.2


def test_force_transient_holds_every_wheel():
    """Rule 9: a jump of the total F_X (brake onset) makes every wheel invalid for transient_hold s, also
    the wheel whose own force is steady (its slip carries the state filter's v_X lag); with the rule
    off, that wheel stays valid."""
    import dataclasses
    from services.mu_sp.core import make_friction_estimator
    veh = load_vehicle()
    flags = {}
    for rate in (1.0, 0.0):
        cfg = dataclasses.replace(FrictionConfig(), transient_rate=rate, transient_hold=0.3)
        sp = make_friction_estimator("sp", veh, cfg)
        st = sp.initial_state()
        seen = []
        for k in range(100):
            t = 0.01 * k
            m = _msg(sp.tire, 0.10, 0.0, 0.5, t)
            if k >= 20:
                m["fx_fl"] = m["fx_fl"] - 2100.0 * 2.0      # fl's force jumps (one sample: 200 F_z/s)
            st, out = sp.step(st, m)
            seen.append((t, out["mu_valid_rr"], out["mu_valid_fl"]))
        flags[rate] = seen
    on = {round(t, 2): v for t, v, _ in flags[1.0]}
    off = {round(t, 2): v for t, v, _ in flags[0.0]}
    assert on[0.19] == 1.0 and off[0.19] == 1.0           # rr valid before the jump
    assert all(on[round(0.2 + 0.01 * k, 2)] == 0.0 for k in range(30))   # held for 0.3 s
    assert on[0.6] == 1.0                                  # valid again (after the hold and `persist`)
    assert all(off[round(0.2 + 0.01 * k, 2)] == 1.0 for k in range(30))  # rule off: rr never held
