"""Partitioned similarity principle (Eq. 37-50) and the slip-slope baseline."""
import math

import numpy as np
import pytest

from services.mu_sp.core import FrictionConfig, SimilarityPrincipleFriction, SlipSlopeFriction
from services.common.params import load_vehicle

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
    """A state message of four equal wheels on a road of peak friction mu, by the estimator's own Eq. 9
    (so the similarity relation holds exactly), with a well-known v_X."""
    fx, _ = tire.combined_forces(np.full(4, lam), np.full(4, alpha), fz, mu)
    m = {"t": t, "vx": vx, "cov": [1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-8]}
    for i, w in enumerate(("fl", "fr", "rl", "rr")):
        m.update({f"slip_{w}": lam, f"alpha_{w}": alpha, f"fx_{w}": float(fx[i]), f"fz_{w}": fz,
                  f"fx_std_{w}": 10.0, f"fy_{w}": 0.0})
    return m


def _run(est, msgs, st=None):
    st = est.initial_state() if st is None else st
    out = None
    for m in msgs:
        st, out = est.step(st, m)
    return st, out


def test_no_information_gives_the_prior():
    """Before any informative sample the interval is the configured prior, and not valid."""
    sp = SimilarityPrincipleFriction(load_vehicle())
    _, out = sp.step(sp.initial_state(), _msg(sp.tire, 0.0, 0.0, 0.9, 0.0, vx=0.0))
    c = sp.config
    assert out["mu_lo_fl"] == pytest.approx(c.prior_lo, rel=0.02) and out["mu_hi_fl"] == pytest.approx(c.prior_hi, rel=0.02)
    assert out["mu_valid_fl"] == 0.0


@pytest.mark.parametrize("errors", ("shipped", "calibrated"))
@pytest.mark.parametrize("mu", (0.2, 0.5, 0.85))
def test_interval_narrows_where_the_curves_separate(mu, errors):
    """Beyond the linear region (slip 2.5 x mu: blocks II-III) the similarity relation tells mu: within three
    seconds (12 information times) the interval holds the true mu and its median is within 2 %; it narrows
    down to (within the grid's cell), and never below, the errors that do not average (1.645 sigma_0,
    sigma_0 = sqrt(model_std^2 + load_std^2 + force_std^2)). With the shipped errors (2 %, 2 %, 1.5 %) that floor is 5.3 %, wider than the
    +-5 % of ``mu_valid``: the flag stays 0 however long the excitation; with sensors and a tire known to 1 %
    (floor 2.8 %) it is 1."""
    cfg = FrictionConfig() if errors == "shipped" else FrictionConfig(model_std=0.01, load_std=0.01, force_std=0.01)
    sp = SimilarityPrincipleFriction(load_vehicle(), cfg)
    floor = 1.6448536 * math.sqrt(cfg.model_std ** 2 + cfg.load_std ** 2 + cfg.force_std ** 2)
    lam = min(0.9, 0.25 * mu)
    st = sp.initial_state()
    half = []
    for k in range(300):
        st, out = sp.step(st, _msg(sp.tire, lam, 0.0, mu, 0.01 * k))
        half.append(np.log(out["mu_hi_fl"] / out["mu_fl"]))
    assert out["mu_lo_fl"] <= mu <= out["mu_hi_fl"]
    assert abs(out["mu_fl"] / mu - 1.0) < 0.02
    assert min(half) >= floor - 1e-9
    cell = math.log(sp.grid[1] / sp.grid[0])       # a posterior in one cell spreads over it (interval_quantiles)
    assert half[-1] <= math.hypot(floor, cell)
    assert out["mu_valid_fl"] == (1.0 if floor < cfg.valid_width else 0.0)
    assert (errors == "shipped") == (floor > cfg.valid_width)


def test_linear_region_claims_only_the_lower_bound():
    """In the linear region (slip 0.4 %) every mu explains the point: the interval stays wide (not valid),
    holds the true mu, and its lower end rises to the friction the tire uses, less 1.645 of that use's
    uncertainty (the force's and the load's): the road carries what the tire transmits, whatever the
    similarity relation's error. The slip's own uncertainty there (the v_X floor of 5 cm/s at 15 m/s is 83 %
    of the slip) leaves the relation's one-sided hint (a low mu would put the point beyond the curve's
    linear part) below that bound."""
    sp = SimilarityPrincipleFriction(load_vehicle())
    _, out = _run(sp, [_msg(sp.tire, 0.004, 0.0, 0.9, 0.01 * k) for k in range(300)])
    m = _msg(sp.tire, 0.004, 0.0, 0.9, 0.0)
    use = m["fx_fl"] / 2100.0
    bound = use - 1.6448536 * (m["fx_std_fl"] / 2100.0 + math.hypot(sp.config.load_std, sp.config.force_std) * use)
    assert out["mu_valid_fl"] == 0.0 and out["mu_lo_fl"] <= 0.9 <= out["mu_hi_fl"]
    assert out["mu_lo_fl"] >= bound * (1 - 1e-6), (use, bound, out["mu_lo_fl"])   # the road carries what the tire uses
    assert out["mu_hi_fl"] > 1.1


def test_standstill_tells_nothing_and_distance_widens_a_held_interval():
    sp = SimilarityPrincipleFriction(load_vehicle())
    st, out = _run(sp, [_msg(sp.tire, 0.125, 0.0, 0.5, 0.01 * k) for k in range(100)])
    narrow = out["mu_hi_fl"] - out["mu_lo_fl"]
    # 10 s at rest: nothing changes
    st, out = _run(sp, [_msg(sp.tire, 0.0, 0.0, 0.5, 1.0 + 0.01 * k, vx=0.0) for k in range(1000)], st)
    assert out["mu_hi_fl"] - out["mu_lo_fl"] == pytest.approx(narrow, rel=1e-6)
    # then 150 m of uninformative rolling (10 s at 15 m/s): the interval widens towards the prior
    st, out = _run(sp, [_msg(sp.tire, 0.0, 0.0, 0.5, 11.0 + 0.01 * k) for k in range(1000)], st)
    assert out["mu_hi_fl"] - out["mu_lo_fl"] > 4 * narrow and out["mu_lo_fl"] <= 0.5 <= out["mu_hi_fl"]


def test_a_drop_is_detected_within_0_3_s():
    """0.85 -> 0.2 under a wheel that then uses more than half of the new mu: the interval excludes 0.85
    within 0.3 s."""
    sp = SimilarityPrincipleFriction(load_vehicle())
    st, out = _run(sp, [_msg(sp.tire, 0.2, 0.0, 0.85, 0.01 * k) for k in range(100)])
    assert out["mu_hi_fl"] < 0.95
    k_hit = None
    for k in range(100):
        st, out = sp.step(st, _msg(sp.tire, 0.2, 0.0, 0.2, 1.0 + 0.01 * k))
        if out["mu_hi_fl"] < 0.85:
            k_hit = k
            break
    assert k_hit is not None and k_hit * 0.01 <= 0.3, k_hit


def test_same_answer_at_100_hz_and_1_khz():
    """The interval narrows per second, not per sample."""
    sp = SimilarityPrincipleFriction(load_vehicle())
    outs = {}
    for rate in (100, 1000):
        _, outs[rate] = _run(sp, [_msg(sp.tire, 0.06, 0.0, 0.5, k / rate) for k in range(int(0.5 * rate))])
    for q in ("mu_lo_fl", "mu_fl", "mu_hi_fl"):
        assert outs[1000][q] == pytest.approx(outs[100][q], rel=0.03), q


def test_slip_slope_baseline_in_linear_region():
    ss = SlipSlopeFriction(load_vehicle())
    _, out = _run(ss, [_msg(ss.tire, 0.02, 0.0, 1.0, 0.01 * k) for k in range(200)])
    assert out["mu_lo_fl"] <= 1.0 <= out["mu_hi_fl"]
    assert 0.8 < out["mu_fl"] < 1.2


def test_force_transient_keeps_the_relation_out():
    """Gate 6: after a jump of the total F_X (brake onset) no wheel's relation counts for transient_hold s,
    also the wheel whose own force is steady (its slip carries the state filter's v_X lag); with the gate
    off, that wheel follows its new data at once. (The new data say 0.3: the lower bound, which counts
    throughout, does not move a posterior at 0.5 down.)"""
    import dataclasses
    from services.mu_sp.core import make_friction_estimator
    veh = load_vehicle()
    med = {}
    for rate in (1.0, 0.0):
        cfg = dataclasses.replace(FrictionConfig(), transient_rate=rate, transient_hold=0.3)
        sp = make_friction_estimator("sp", veh, cfg)
        st, _ = _run(sp, [_msg(sp.tire, 0.125, 0.0, 0.5, 0.01 * k) for k in range(100)])
        seen = []
        for k in range(25):                           # 0.25 s: within the hold
            m = _msg(sp.tire, 0.125, 0.0, 0.3, 1.0 + 0.01 * k)      # the data now say 0.3 ...
            if k == 0:
                m["fx_fl"] -= 2100.0 * 2.0            # ... and fl's force jumps (one sample: 200 F_z/s)
            st, out = sp.step(st, m)
            seen.append(out["mu_rr"])
        med[rate] = seen
    assert max(abs(v - 0.5) for v in med[1.0]) < 0.05     # held: rr's relation is out
    assert med[0.0][-1] < 0.4                             # gate off: rr moved towards 0.3


def test_rear_wheel_takes_the_front_wheels_change_at_the_same_place():
    """Split mu stays split, and a rear wheel that is not excited itself expects the change its front wheel
    detected, where the front saw it (the wheelbase later); with the track off it keeps the old road."""
    import dataclasses
    veh = load_vehicle()
    L = veh.vehicle.wheelbase
    res = {}
    for length in (2.0, 0.0):
        sp = SimilarityPrincipleFriction(veh, dataclasses.replace(FrictionConfig(), track_length=length))
        st, _ = _run(sp, [_msg(sp.tire, 0.2, 0.0, 0.85, 0.01 * k, vx=10.0) for k in range(100)])
        out = None
        for k in range(200):                          # 2 s at 10 m/s
            t = 1.0 + 0.01 * k
            m = _msg(sp.tire, 0.2, 0.0, 0.85, t, vx=10.0)
            front_on_patch = k >= 10                  # the front left reaches the 0.2 patch at 0.1 s ...
            if front_on_patch:
                f, _ = sp.tire.combined_forces(0.2, 0.0, 2100.0, 0.2)
                m["fx_fl"] = float(f)
            for w in ("rl", "rr"):                    # ... the rear wheels roll freely: no evidence of their own
                m[f"slip_{w}"], m[f"fx_{w}"] = 0.0005, 20.0
            st, out = sp.step(st, m)
        res[length] = out
    # the front left knew the patch within ~0.5 s of reaching it; the rear left reached those places the
    # wheelbase later, well within the 2 s; the rear right's road did not change
    assert res[2.0]["mu_fl"] == pytest.approx(0.2, rel=0.1)
    assert res[2.0]["mu_hi_rl"] < 0.5 and res[2.0]["mu_lo_rl"] <= 0.2 + 0.05
    assert res[2.0]["mu_hi_rr"] > 0.8
    assert res[0.0]["mu_hi_rl"] > 0.8
    assert L / 10.0 < 1.0


def test_resume_from_a_mu_message_keeps_its_interval():
    """A restarted friction stage seeded from its last message reports that message's interval again, to
    within the grid's cell (3.7 %: the summary does not say where in its cell each quantile's mass lies)."""
    sp = SimilarityPrincipleFriction(load_vehicle())
    st, out = _run(sp, [_msg(sp.tire, 0.08, 0.0, 0.6, 0.01 * k) for k in range(60)])
    st2 = sp.initial_state(from_outputs=out)
    _, again = sp.step(st2, _msg(sp.tire, 0.0, 0.0, 0.6, 0.61, vx=0.0))     # at rest: nothing new
    for q in ("mu_lo_fl", "mu_fl", "mu_hi_fl"):
        assert again[q] == pytest.approx(out[q], rel=0.04), q


def test_ray_tables_are_shared_per_tire_and_bounded():
    """RayTable.of builds a tire's table once (the same object for equal parameters, read-only) and keeps at most
    RAY_TABLES_MAX of them: a process that meets more tires rebuilds the oldest instead of growing."""
    import dataclasses
    from services.common.params import TireParams
    from services.common.tire import MagicFormulaTire
    from services.mu_sp import similarity

    tires = [MagicFormulaTire(dataclasses.replace(TireParams(), theta_y=0.15 + 0.001 * i))
             for i in range(similarity.RAY_TABLES_MAX + 1)]
    first = similarity.RayTable.of(tires[0])
    assert similarity.RayTable.of(MagicFormulaTire(tires[0].params)) is first
    assert not first.slopes.flags.writeable
    for t in tires[1:]:
        similarity.RayTable.of(t)
    assert len(similarity._RAY_TABLES) <= similarity.RAY_TABLES_MAX
    assert tires[0].params not in similarity._RAY_TABLES             # the oldest went
    again = similarity.RayTable.of(tires[0])
    assert again is not first and np.array_equal(again.slopes, first.slopes)


def test_block2_rule_curve_follows_a_tire_whose_peak_is_not_a_line():
    """Block II (between the peak point P and full sliding): the paper's Eq. 45 line is a fit of the baseline
    curve. On the paper car's tire it is within 0.2 % of the curve; on the SUV's fitted tire (a rounder
    peak) it is off by up to 6.6 %, and a point of that very tire read with the line gives a mu off by up to
    2.9 % (Eq. 48-50's ray meets the line elsewhere than the curve). The default ``block2_rule = "curve"`` inverts on the curve itself: exact for every block-II
    point."""
    from vdse.evaluation import shipped_cars

    veh = load_vehicle(shipped_cars()["suv"])
    curve = SimilarityPrincipleFriction(veh)
    line = SimilarityPrincipleFriction(veh, FrictionConfig(block2_rule="paper"))
    errs = []
    for mu in (0.2, 0.5, 0.85):
        for frac in (0.2, 0.5, 0.8):
            b = curve.baseline
            target = b.p_slip * mu + frac * (min(1.0, mu) - b.p_slip * mu)
            lam = np.linspace(1e-4, 0.99, 20001)
            lam = float(lam[np.argmin(np.abs(curve.tire.equivalent_slip(lam, 0.0) - target))])
            le, mu_u = _point(curve.tire, lam, 0.0, mu)
            ec, bc = curve.mu_from_point(le, mu_u)
            el, bl = line.mu_from_point(le, mu_u)
            assert bc == 2 and bl == 2
            assert abs(ec - mu) / mu < 1e-6, (mu, frac, ec)
            errs.append(abs(el - mu) / mu)
    print(f"SUV tire, block II, Eq. 45 line: worst relative error {max(errs):.3f}")
    assert max(errs) > 0.02


def _held_interval(cov_vx, seconds, mu=0.5, lam=0.03, rate=20.0):
    """The interval after ``seconds`` of one steady point at ``rate`` (the stage weighs by dt: any rate)."""
    sp = SimilarityPrincipleFriction(load_vehicle())
    st = sp.initial_state()
    out = None
    for k in range(int(seconds * rate)):
        m = _msg(sp.tire, lam, 0.0, mu, k / rate)
        m["cov"] = [cov_vx] + m["cov"][1:]
        st, out = sp.step(st, m)
    return out["mu_lo_fl"], out["mu_fl"], out["mu_hi_fl"]


def test_a_slip_error_that_does_not_average_keeps_the_interval_wide():
    """On the curve's rising part (slip 3 % on mu 0.5) the point tells mu through the slip. With the state
    filter's v_X known to 0.1 m/s at 15 m/s (a slip error of 0.67 %, a fifth of the slip, correlated over
    seconds: counted as not averaging) the interval stays about as wide after 30 s as after 3 s, and holds
    the true mu; with v_X well known it is half as wide. (Counted as noise, the same slip error let the
    half width shrink from 0.084 to 0.055 in ln mu: 0.65 of it, and to 1.1 x the well-known one.)"""
    lo3, med3, hi3 = _held_interval(0.01, 3.0)
    lo30, med30, hi30 = _held_interval(0.01, 30.0)
    klo, kmed, khi = _held_interval(1e-6, 30.0)
    half3, half30, known = (np.log(h / m) for h, m in ((hi3, med3), (hi30, med30), (khi, kmed)))
    print(f"half width in ln mu: 3 s {half3:.3f}, 30 s {half30:.3f}; v_X known: {known:.3f}")
    assert lo30 <= 0.5 <= hi30
    assert half30 >= 0.8 * half3
    assert half30 > 2.0 * known


def test_lower_end_is_the_likelihood_intervals_where_only_a_bound_informs():
    """A posterior that only a lower bound shaped (flat above it, as the road carries what the tire transmits
    and nothing tells more) has its 5 % quantile well above the bound, where the log-uniform prior puts it;
    the likelihood interval's lower end (relative likelihood exp(-chi2_1(0.90)/2) = 0.258) is at the bound.
    A normal posterior in ln mu gives the 5 % quantile's median x exp(-1.645 sd) either way."""
    from services.mu_sp.core import (LIKELIHOOD_RATIO_90, interval_quantiles, likelihood_lower_end)
    sp = SimilarityPrincipleFriction(load_vehicle())
    par = sp.params[0]
    lg = np.log(sp.grid)
    cell = lg[1] - lg[0]
    assert LIKELIHOOD_RATIO_90 == pytest.approx(0.2585, abs=1e-4)
    j0 = 30                                            # the bound: zero likelihood below grid[j0]
    p = np.where(np.arange(sp.grid.size) >= j0, 1.0, 0.0)
    p /= p.sum()
    q05 = interval_quantiles(par, p)[0]
    lo = likelihood_lower_end(par, p)
    assert sp.grid[j0 - 1] <= lo <= sp.grid[j0] and q05 > lo * math.exp(2.5 * cell), (lo, q05)   # 5 % of the 66 cells above
    sd = 0.15
    p = np.exp(-0.5 * ((lg - math.log(0.4)) / sd) ** 2)
    p /= p.sum()
    lo, q05 = likelihood_lower_end(par, p), interval_quantiles(par, p)[0]
    assert lo == pytest.approx(0.4 * math.exp(-1.6449 * sd), rel=cell)
    assert lo == pytest.approx(q05, rel=cell)
