"""The friction role: per wheel, the tire-road peak friction mu_max as a best estimate and a 90 % interval,
from the state filter's outputs.

Variants (same interface): :class:`SimilarityPrincipleFriction` (the partitioned similarity principle,
Eq. 37-50, the paper's method) and :class:`SlipSlopeFriction` (the paper's slip-slope baseline,
refs [22, 31]). Both keep, per wheel, a posterior over mu on a fixed grid (a grid Bayesian filter); they
differ only in the relation that ties a measured point to mu.

What the data says about mu, per sample (docs/decisions.md, "Friction as an interval"):

* **The road carries what the tire transmits**: mu >= sqrt(F_x^2 + F_y,min^2) / F_z, up to the uncertainty
  of the forces (F_x from the RLS with its ``fx_std`` and ``force_std``, F_z from the loads with
  ``load_std``). This lower bound
  is observable at every sample; the likelihood of a mu below it is the normal probability that the forces
  exceed it. F_y,min is what the wheel must carry at least of its axle's lateral force, m a_Y l_r / L on the
  front axle and m a_Y l_f / L on the rear (the measured a_Y; the yaw acceleration's share is left to
  ``lateral_force_std``), less what the other wheel of the axle can carry at most (its own mu_hi x F_z).
  The state filter's F_y is not used: its split between the wheels, and with the adaptive R even the
  axles' sum, follow the tire model at the mu fed back to it, not the measurement (with the prior's 1.2 on a
  wheel on ice it gives that wheel a side force the ice cannot carry, and the bound would then contradict
  the ice).
* **The similarity principle** (SP): a tire on a road of peak friction mu uses
  mu'_utilize = mu psi(lambda'/mu) of its load at the equivalent slip lambda' (Eq. 44-50, psi the
  partitioned baseline of Fig. 4, by default the baseline curve itself in every block:
  :func:`services.mu_sp.similarity.partitioned_baseline`), so the measured
  point (lambda' of Eq. 46, mu'_utilize of Eq. 47) has the likelihood
  N(mu'_meas; mu psi(lambda'/mu), sigma^2) with sigma^2 from the force and load uncertainties, the slip's
  (sigma_lambda = sqrt(P_vx + ``speed_std_floor``^2) / v_X, taken through the relation as the larger secant
  of the residual over +-sigma_lambda, through lambda' and through cos eta, :func:`slip_effect`: the
  filter's P_vx does not hold the systematic part of its v_X error, a few cm/s, which at small slip is most
  of the slip), and
  the relation's error (:func:`relation_error`) x mu'_utilize for what the estimator's tire model does not
  know of the real tire. Where the curves of all mu coincide
  (small slip, the linear region) this likelihood is flat and the interval stays as it was: nothing is
  claimed that the data does not show. Inverting the relation for one point is Eq. 48-50 exactly, so the
  grid's single-sample maximum is the paper's SP estimate.
* **The slip-slope baseline** (SS): mu'_utilize = mu K_0 |lambda| in the low-slip region
  ``ss_slip_min`` <= |lambda| <= ``ss_slip_max`` (K_0 the baseline's slope there; the SS premise that the
  initial slope scales with mu), with the same uncertainties.

Samples of one event are not independent: the errors of the tire model, of the load and of the slip (the
state filter's v_X error) stay for about ``information_time``. A sample's log-likelihood therefore counts
with the weight w = min(1, dt / ``information_time``): the samples within that time carry what one
observation does, and the interval narrows at the same rate per second at any sample rate. (Inflating
each sample's variance by 1/w instead would give the same mean but over-count the likelihood's
normalisation, which depends on mu through the slope of the curve: it pulled the posterior to the lowest
mu in the linear region.) For the same reason the slip's share of sigma^2 is taken at the previous
posterior median, not at each mu of the grid: the curve's slope differs across the grid by a factor of
up to 30 (the flat block III against the steep linear region), and the normalisation would otherwise prefer
the flat curves of the low mu whenever the slip is uncertain. The RLS force's own noise does average out within that time (it is independent
beyond ``force_noise_time``, the RLS memory): its variance enters x max(dt, force_noise_time) /
information_time, so that the window's observation carries the noise of the window's mean force.

The road changes with the distance travelled, not with time. Before each sample the posterior p is mixed
with the prior g by h = 1 - exp(-ds / ``road_length``) (ds = |v_X| dt): a held interval widens towards the
prior at that rate per metre. The mixture is also the change detector: when a sample contradicts the held
mu (a friction use that it cannot carry, a slip jump at a constant force), the prior's share explains it and
takes over, and the interval falls back to what the sample allows (down to the lower bound).

The track. A rear wheel runs over the road its front wheel saw L = l_f + l_r earlier (in distance; the
rear's off-tracking L^2 |kappa| / 2 in a turn of curvature kappa = r / v_X is allowed up to
``track_offset_max``, beyond which the front's evidence is not used). Each front wheel keeps, per
``track_bin`` of distance, its posterior's 5 %, 50 % and 95 % quantiles; the rear wheel on the same side,
on reaching that place, mixes towards a distribution with those quantiles at h_rear = max(h,
1 - exp(-ds / ``track_length``)). So what the front wheel learnt of a place is what the rear expects there
within a track_length of it, its own evidence still counting; split mu stays split (left follows left).

Gates (the relation does not hold, so the sample tells nothing of mu beyond the lower bound):
 1. the vehicle moves: v_X >= ``v_min`` (the state filter's ``low_speed`` flag is off);
 2. the wheel carries load: F_z >= ``fz_min``;
 3. SP only: the longitudinal force carries the information, cos(eta) = |lambda| / s >= ``cos_eta_min``
    (Eq. 47 divides |F_X| by cos eta);
 4. the force acts in the direction of the slip (driving force with driving slip);
 5. the force is settled: |dF_X/dt| <= ``max_force_rate`` x F_z per second (the RLS force lags a fast
    change, and a lagging force read against the current slip gives a wrong mu). An unsettled F_X is left
    out of the lower bound too, which then counts the axle's side force only: at the onset of hard
    braking the RLS forces of the rolling wheels lag by ~1 kN, and a wheel that locks meanwhile takes the
    body's force less theirs (tire_force_rls, "Locked wheels"), 2.8 times its own on split mu (SUV, seed 8:
    -2.1 kN against -0.75 kN), a bound above the road's 0.2 that held the interval above it for 1.5 s;
 6. optional, off by default (``transient_rate`` = 0): the vehicle is not in a longitudinal force
    transient: no sample within the last ``transient_hold`` s had |d(sum F_X)/dt| > ``transient_rate`` x
    sum F_z per second. It was made for the v_X error at brake onset (the state filter integrates v_X from
    RLS forces that lag); since the wheel-speed gate follows the slip the force explains, that error is small,
    and under ABS the hold kept every wheel's relation out for the whole stop: the interval could not see a
    drop 0.85 -> 0.2 within 0.3 s (docs/decisions.md);
 7. the inputs are not recovering from a gap (``recovering``).

Gaps. Every per-step factor is bounded for any step: the change mixture h = 1 - exp(-ds / road_length) in
[0, 1), the sample weight min(1, dt / information_time), the force-noise share min(1, ...); a step back in
time counts as dt = 0. A step longer than ``gap_time`` (0.25 s), or one of dt <= 0 (time went back or stood
still), is a gap. Then the gates' memories (the previous forces of gates 5 and 6, the transient hold) and
the front wheels' track memory are cleared: they belong to another time, and where the car went meanwhile
is not known. The posterior is kept: the road changes with the distance, and the change mixture takes the
gap's distance ds = |v_X| dt at the speed after it (after a long gap at speed h -> 1: the prior; a step back
travels nothing: the posterior is held, and the mixture detects a changed road from the next samples as it
always does). The outputs are flagged ``recovering`` for ``recovery_time`` (0.5 s), and while the state
filter flags its own (1 s after its restart) the relations are not used (gate 7): what the interval shows
then is the lower bound only, which is valid at once.

Errors that do not average. The tire model's error (``model_std``), the load's (``load_std``) and the
force's (``force_std``: the torque report's gain, a per-wheel calibration error) are largely systematic:
the same tire on the same road at the same load is misread the same way every time, so no number of
samples narrows the interval below them (on the SUV, whose tire is fitted, SP on the plant's
exact truth reads +2 %, its loads -1.3 % and its RLS forces +1.4 %: a 4-5 % bias of one sign, to which a
posterior of many samples had shrunk to +-3 %). So is the slip's error: the state filter's v_X error stays
for seconds (under ABS on four wheels 0.2 m/s for 2 s). How far such an error moves mu depends on where the
wheel works: per sample, at the previous posterior median, the sensitivity S = d ln mu' / d ln mu of the
relation (1 beyond the peak, towards 0 in the linear region) turns the relative errors into a shift of
ln mu, sigma_k = sqrt(e_r^2 + load_std^2 + force_std^2 + (d_slip / mu')^2) / S, d_slip the residual's
change for a slip error of one sigma_lambda (through lambda' and through cos eta: :func:`slip_effect`), e_r
the relation's error: ``model_std`` and, under combined slip, ``combined_slip_std`` times the size of Eq. 47's
correction 1 / cos(eta) - 1 (:func:`relation_error`: the paper's combined slip of Eq. 9 and a real tire's
differ by about that much; on the simulator's tire, with Pacejka's weighting functions, SP fed the plant's
exact truth under ABS on 0.2 at 0.9 deg of slip angle reads -2.9 %, and 0.0 % without them), and the sample's
Fisher information I_k = w (S mu')^2 / sigma^2 weights it (:func:`systematic_share`). A fully correlated
error moves every sample's reading alike, so the posterior is off by the information-weighted mean of the
sigma_k of the samples it holds: sum I_k sigma_k / sum I_k, both sums fading with the posterior's held share
(1 - the change probability) as the evidence does. The reported interval is the posterior's widened in log
mu by z = 1.645 times that (at least sigma_0 = sqrt(model_std^2 + load_std^2 + force_std^2):
:func:`systematic_floor`) in quadrature (:func:`systematic_interval`; never beyond the prior's range), its
lower end never below this sample's own lower bound (the force the tire transmits now, observable whatever
the relation's error). With the shipped 2 %, 2 % and 1.5 %, the half width is at least 5.27 %: wider than
the +-5 % of ``mu_valid``, which therefore stays 0 with these errors, however long the excitation. It
takes a tire, loads and torque report known to about 1 % each (analysis/mu_observability.py bounds what
any estimator could do with what accuracy).

Outputs per wheel: ``mu`` (the posterior median), ``mu_lo``/``mu_hi`` (its 5 % and 95 % quantiles widened by
the systematic errors: a 90 % interval), ``mu_valid`` (1 when (mu_hi - mu_lo) / 2 <= ``valid_width`` x mu). With no information the
interval is the configured prior [``prior_lo``, ``prior_hi``] and ``mu_valid`` is 0.

The lower end is the lower of the posterior's 5 % quantile and the lower end of its 90 % likelihood
interval (:func:`likelihood_lower_end`: the lowest mu whose likelihood, posterior / prior, is at least
exp(-chi2_1(0.90) / 2) = 0.258 of the best; Wilks), but not below ``prior_lo``. Where the similarity relation
tells mu the two agree (+-1.645 sd for a normal posterior). Where only the force bound informs, the
likelihood is flat above the bound and the 5 % quantile is where the log-uniform prior puts it, 10-14 %
above the bound at an ice road's 0.1. But a wheel that TCS or ABS holds at its peak sits on the bound, and
the road's mu with it: the prior's shape above the bound is not evidence, so the interval reaches down to
what the data allow (on ``tcs_ice_pull_away``, the SUV's worst seed covered 84.5 % of the samples, 100 %
now). The upper end stays the prior's 95 % quantile there: nothing holds a tire far below its peak on
purpose, and with no information the interval is the configured prior.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.jit import njit
from services.common.layout import (KernelStep, WireLayout, as_record, config_dtype, new_record, pack_config,
                                    topic_layout)
from services.common.logformat import per_wheel
from services.common.params import WHEELS, Z90, VehicleConfig, load_vehicle
from services.common.tire import TIRE, MagicFormulaTire, equivalent_utilization, sign, theoretical_slip

from .similarity import RayTable, SimilarityBaseline, derive_baseline, mu_from_point, partitioned_baseline

_W = WHEELS
_nonneg = {"lo": 0.0}
_pos = {"lo": 0.0, "lo_open": True}

#: Points of the grid over mu (log-spaced over the prior's support).
GRID_SIZE = 96
#: Distance bins of each front wheel's track memory.
TRACK_BINS = 16
#: The relative likelihood at the ends of a 90 % likelihood interval, exp(-chi2_1(0.90) / 2) (Wilks: the
#: mu whose log-likelihood is within 1.353 of the best; +-1.645 sigma for a normal one).
LIKELIHOOD_RATIO_90 = math.exp(-0.5 * 2.705543454095404)


@dataclass(frozen=True)
class FrictionConfig:
    """TOML section ``[friction]``; physical units (seconds, metres, newtons), the same at any sample rate.

    Parameters
    ----------
    prior_lo, prior_hi : float
        The 90 % interval with no information [-] (the prior is uniform in ln mu over the range whose 5 % and
        95 % quantiles these are: :func:`prior_grid`). 0.05 is wet ice near 0 degC, 1.2 a dry, grippy
        asphalt.
    valid_width : float
        ``mu_valid`` is 1 when the interval's half width is at most this share of the estimate [-].
    model_std : float
        Relative error of the similarity relation (the estimator's tire against the real one) [-].
    load_std : float
        Relative error of the vertical load of Eq. 8 [-].
    force_std : float
        Relative error of the RLS longitudinal force that does not average: the drive and brake torque
        report's gain error and the rolling radius' [-] (the shipped sensor model's torque gain is 1.5 %).
    combined_slip_std : float
        Relative error of the combined-slip correction 1/cos(eta) - 1 of Eq. 47 (Eq. 9's combined slip
        against the real tire's) [-]: 1, the correction is known to within its own size.
    lateral_force_std : float
        Relative error of the axle side force m a_Y l / L (the lower bound; the yaw acceleration's share) [-].
    speed_std_floor : float
        The systematic part of the state filter's v_X error [m/s], added to its P_vx for the slip's error.
    information_time : float
        Correlation time of the tire model's, the load's and the slip's errors [s].
    force_noise_time : float
        Correlation time of the RLS force's noise [s] (its memory).
    road_length : float
        A held posterior relaxes towards the prior with this e-folding distance [m].
    track_length : float
        A rear wheel takes its front wheel's posterior at the same place over this distance [m] (0: off).
    track_bin : float
        Distance resolution of the front wheels' track memory [m].
    track_offset_max : float
        The rear's off-tracking up to which the front's evidence is used [m].
    v_min : float
        Gate 1 [m/s].
    fz_min : float
        Gate 2 [N].
    cos_eta_min : float
        Gate 3 [-].
    max_force_rate : float
        Gate 5 [F_z per s].
    transient_rate : float
        Gate 6 [sum F_z per s] (0, the default: off).
    transient_hold : float
        Gate 6 [s].
    gap_time : float
        A longer step (or one back in time) restarts the gates' memories and the track memory and flags
        the outputs ``recovering`` for ``recovery_time`` [s] (module docstring, "Gaps").
    recovery_time : float
        [s].
    block2_rule : str
        "curve" (default: the baseline curve itself) or "paper" (Eq. 45's fitted line) between the peak
        point P and full sliding (similarity.py).
    block3_rule : str
        "curve" (default) or "paper" (Eq. 50's k_mu) beyond full sliding (similarity.py).
    ss_slip_min, ss_slip_max : float
        The slip-slope baseline's low-slip region [-].
    """

    prior_lo: float = field(default=0.05, metadata={"lo": 0.02, "hi": 1.0})
    prior_hi: float = field(default=1.2, metadata={"lo": 0.2, "hi": 2.0})
    valid_width: float = field(default=0.05, metadata=_pos)
    model_std: float = field(default=0.02, metadata=_nonneg)
    load_std: float = field(default=0.02, metadata=_nonneg)
    force_std: float = field(default=0.015, metadata=_nonneg)
    combined_slip_std: float = field(default=1.0, metadata=_nonneg)
    lateral_force_std: float = field(default=0.15, metadata=_nonneg)
    speed_std_floor: float = field(default=0.05, metadata=_nonneg)
    information_time: float = field(default=0.25, metadata=_pos)
    force_noise_time: float = field(default=0.02, metadata=_pos)
    road_length: float = field(default=30.0, metadata=_pos)
    track_length: float = field(default=2.0, metadata=_nonneg)
    track_bin: float = field(default=0.5, metadata=_pos)
    track_offset_max: float = field(default=0.2, metadata=_nonneg)
    v_min: float = field(default=3.0, metadata=_nonneg)
    fz_min: float = field(default=300.0, metadata=_nonneg)
    cos_eta_min: float = field(default=0.5, metadata={"lo": 0.0, "hi": 1.0})
    max_force_rate: float = field(default=1.0, metadata=_nonneg)
    transient_rate: float = field(default=0.0, metadata=_nonneg)
    transient_hold: float = field(default=0.3, metadata=_nonneg)
    gap_time: float = field(default=0.25, metadata=_pos)
    recovery_time: float = field(default=0.5, metadata=_nonneg)
    block2_rule: str = field(default="curve", metadata={"choices": ("curve", "paper")})
    block3_rule: str = field(default="curve", metadata={"choices": ("curve", "paper")})
    ss_slip_min: float = field(default=0.005, metadata=_nonneg)
    ss_slip_max: float = field(default=0.03, metadata=_nonneg)


#: Method codes in the parameter record.
METHOD_SP, METHOD_SS = 0.0, 1.0

#: The estimator's parameters: the config, the tire, the method, the baseline constants derived from the tire
#: and the grid.
PARAMS = config_dtype(FrictionConfig, extra=(
    ("tire", TIRE), "method", "k_lambda1", "k_lambda2", "initial_slope", "p_slip", "b_lambda", "k_lambda",
    "k_mu", "ss_k0", "wheelbase", "lf", "lr", "mass", ("grid", (GRID_SIZE,)), ("log_grid", (GRID_SIZE,)), ("prior", (GRID_SIZE,))))

#: Per wheel: the posterior over the grid; the gates' memories; each front wheel's track memory.
STATE = np.dtype([
    ("started", "f8"), ("t_prev", "f8"), ("recover_until", "f8"),
    ("odometer", "f8"),                     # distance travelled [m]
    ("posterior", "f8", (4, GRID_SIZE)),
    ("has_fx", "f8"), ("fx_prev", "f8", (4,)),
    ("hold_until", "f8"),                   # [s] gate 6: every wheel's relation unused until then
    ("change", "f8", (4,)),                 # this sample's probability that the road changed under the wheel
    ("mu_hi", "f8", (4,)),                  # the last upper bound (the axle's lateral lower bound)
    ("sys_info", "f8", (4,)),               # the held evidence's information on ln mu (systematic_share)
    ("sys_spread", "f8", (4,)),             # ... and its information-weighted systematic shift
    ("track_s", "f8", (2, TRACK_BINS)),     # front wheels: odometer of each bin (-inf: empty)
    ("track_post", "f8", (2, TRACK_BINS, 3)),  # ... the posterior's 5 %, 50 %, 95 % quantiles at its end
    ("track_head", "f8", (2,)),             # ... index of the newest bin
])

#: Inputs: the fields of the ``state`` topic that the friction uses (``cov``, ``fx_std``, ``fy``,
#: ``low_speed`` and ``recovering`` optional); outputs: the ``mu`` topic.
INPUTS = WireLayout.of_fields(("t", "vx", "yaw_rate", "ay", *per_wheel("slip"), *per_wheel("alpha"),
                               *per_wheel("fx"), *per_wheel("fz"), *per_wheel("fx_std"), "cov:9", "low_speed",
                               "recovering"),
                              optional={"yaw_rate": 0.0, "ay": 0.0, "fx_std": 0.0, "cov": 0.0, "low_speed": 0.0,
                                        "recovering": 0.0})
OUTPUTS = topic_layout("mu")
#: The record types of the inputs and outputs (kernel constants).
INPUT_RECORD, OUTPUT_RECORD = INPUTS.dtype, OUTPUTS.dtype



@njit
def normal_cdf(x):
    """Phi(x), the standard normal distribution function."""
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


# ---------------------------------------------------------------------------------------------- likelihoods
@njit
def lower_bound_loglik(par, mu, use, use_std):
    """log P(forces <= mu F_z): the road carries what the tire transmits (module docstring)."""
    x = (mu - use) / max(use_std, 1e-6)
    if x > 8.5:
        return 0.0
    return math.log(max(normal_cdf(x), 1e-300))


@njit
def gaussian_loglik(d, var):
    """log N(d; 0, var) up to a constant."""
    return -0.5 * d * d / var - 0.5 * math.log(var)


@njit
def similarity_prediction(par, mu, lam_eq):
    """The SP prediction mu psi(lambda'/mu) (module docstring)."""
    return mu * partitioned_baseline(par, lam_eq / mu)


@njit
def similarity_model(par, mu, lam_eq):
    """The SP prediction mu psi(lambda'/mu) (:func:`similarity_prediction`) and its slope d/d lambda'
    (module docstring)."""
    x = lam_eq / mu
    h = 1e-4
    lo = max(x - h, 0.0)
    slope = (partitioned_baseline(par, x + h) - partitioned_baseline(par, lo)) / (x + h - lo)
    return similarity_prediction(par, mu, lam_eq), slope


# ---------------------------------------------------------------------------------------------- posterior
@njit
def interval_quantiles(par, p):
    """The 5 %, 50 % and 95 % quantiles of the grid posterior p, in one pass: point j's mass spread uniformly
    in log mu over its cell, the cells bounded by the midpoints between the (log-spaced) points."""
    n = p.shape[0]
    d = par.log_grid[1] - par.log_grid[0]
    qs = (0.05, 0.5, 0.95)
    res = [math.exp(par.log_grid[n - 1] + 0.5 * d)] * 3
    k = 0
    acc = 0.0
    for j in range(n):
        nxt = acc + p[j]
        while k < 3 and nxt >= qs[k]:
            frac = (qs[k] - acc) / max(p[j], 1e-300)
            res[k] = math.exp(par.log_grid[j] - 0.5 * d + frac * d)
            k += 1
        if k == 3:
            break
        acc = nxt
    return res[0], res[1], res[2]


@njit
def likelihood_lower_end(par, p):
    """The lowest mu whose relative likelihood is at least :data:`LIKELIHOOD_RATIO_90`: the lower end of the
    posterior's 90 % likelihood interval (module docstring, "Outputs"). The likelihood is p / prior (per grid
    cell; the prior is uniform in ln mu), interpolated in ln between the cells around the crossing."""
    n = p.shape[0]
    d = par.log_grid[1] - par.log_grid[0]
    best = 0.0
    for j in range(n):
        best = max(best, p[j] / par.prior[j])
    thr = LIKELIHOOD_RATIO_90 * best
    for j in range(n):
        lj = p[j] / par.prior[j]
        if lj >= thr:
            if j == 0:
                return math.exp(par.log_grid[0] - 0.5 * d)
            a = math.log(max(p[j - 1] / par.prior[j - 1], 1e-300))
            b = math.log(lj)
            frac = (math.log(thr) - a) / (b - a) if b > a else 1.0
            return math.exp(par.log_grid[j - 1] + frac * d)
    return math.exp(par.log_grid[n - 1] + 0.5 * d)


@njit
def mix_towards(p, g, h):
    """p <- (1 - h) p + h g."""
    for j in range(p.shape[0]):
        p[j] = (1.0 - h) * p[j] + h * g[j]


@njit
def quantiles_on_grid(par, lo, med, hi, g):
    """A distribution on the grid with these 5 %, 50 % and 95 % quantiles (a posterior's summary: the track
    memory, a resume from a ``mu`` message): mass 5 %, 45 %, 45 %, 5 % spread uniformly in log mu below lo,
    between lo and med, between med and hi and above hi (within the grid's cells, :func:`interval_quantiles`)."""
    d = par.log_grid[1] - par.log_grid[0]
    a = par.log_grid[0] - 0.5 * d
    b = par.log_grid[GRID_SIZE - 1] + 0.5 * d
    cuts = np.array([a, min(max(math.log(lo), a), b), min(max(math.log(med), a), b), min(max(math.log(hi), a), b), b])
    mass = np.array([0.05, 0.45, 0.45, 0.05])
    tot = 0.0
    for j in range(GRID_SIZE):
        c0 = par.log_grid[j] - 0.5 * d
        c1 = c0 + d
        v = 0.0
        for s in range(4):
            width = cuts[s + 1] - cuts[s]
            if width <= 0.0:
                continue
            ov = min(c1, cuts[s + 1]) - max(c0, cuts[s])
            if ov > 0.0:
                v += mass[s] * ov / width
        g[j] = v + 1e-9 * par.prior[j]
        tot += g[j]
    for j in range(GRID_SIZE):
        g[j] /= tot


@njit
def update_posterior(p, loglik, g, h):
    """Bayes with the change mixture: p <- ((1 - h) p + h g) exp(loglik), normalised; returns the posterior
    probability that the road changed (the prior g's share of the evidence)."""
    mx = -math.inf
    for j in range(p.shape[0]):
        mx = max(mx, loglik[j])
    held = 0.0
    new = 0.0
    for j in range(p.shape[0]):
        d = loglik[j] - mx
        lj = 1.0 if d == 0.0 else math.exp(d)         # exp(0) is 1 exactly: the flat part skips exp
        held += (1.0 - h) * p[j] * lj
        new += h * g[j] * lj
        p[j] = ((1.0 - h) * p[j] + h * g[j]) * lj
    tot = held + new
    if not (tot > 0.0):               # nothing on the grid explains the sample: start from the prior
        for j in range(p.shape[0]):
            p[j] = g[j]
        return 1.0
    for j in range(p.shape[0]):
        p[j] /= tot
    return new / tot


@njit
def slip_effect(par, mu, slip, tan_alpha, fx, fz, slip_std, util, model):
    """How far a slip error of one ``slip_std`` moves the SP residual mu'_utilize - mu psi(lambda'/mu) at
    ``mu``: through lambda' (the curve) and through cos eta (Eq. 47's mu'_utilize, under combined slip); the
    larger of the two secants, the slip's magnitude that much larger or smaller (down to 0: where the error is
    as large as the slip, the point tells next to nothing). The measured point's ``util`` and ``model`` =
    mu psi at it are given."""
    dev = 0.0
    for step in (slip_std, -slip_std):
        mag = max(abs(slip) + step, 0.0)
        _, lam2, _, cos2, _ = theoretical_slip(par.tire.theta, mag if slip >= 0.0 else -mag, tan_alpha)
        d = (equivalent_utilization(cos2, fx, fz) - util) - (similarity_prediction(par, mu, lam2) - model)
        dev = max(dev, abs(d))
    return dev


@njit
def measurement_error(par):
    """Relative error of the measured friction use |F| / F_z that does not average: the load's
    (``load_std``) and the force's (``force_std``) in quadrature."""
    return math.hypot(par.load_std, par.force_std)


@njit
def relation_error(par, cos_eta):
    """Relative error of the relation's prediction mu': the tire model's (``model_std``) and, under combined
    slip, ``combined_slip_std`` times the size of Eq. 47's correction 1 / cos(eta) - 1, in quadrature."""
    return math.hypot(par.model_std, par.combined_slip_std * (1.0 / max(cos_eta, 1e-6) - 1.0))


@njit
def systematic_share(par, w, model, sens, util, noise_var, slip_dev, model_rel):
    """What one sample's relation tells of ln mu, and how far its errors that do not average move it
    (module docstring, "Errors that do not average"), at the previous posterior median.

    Parameters
    ----------
    w : float
        The sample's weight, min(1, dt / ``information_time``).
    model : float
        The relation's prediction mu' at the median.
    sens : float
        S = d ln mu' / d ln mu there, the relation's sensitivity to mu (1 - lambda' slope / mu' for SP).
    util : float
        The measured mu'_utilize.
    noise_var : float
        The sample's variance of mu'_utilize from the force noise and the slip.
    slip_dev : float
        The residual's change for a slip error of one standard deviation (:func:`slip_effect`): the v_X
        error behind it is correlated over seconds, so it is counted as not averaging.
    model_rel : float
        The relation's relative error at this point (:func:`relation_error`).

    Returns
    -------
    (float, float)
        The sample's Fisher information on ln mu, w (S mu')^2 / sigma^2, and its systematic shift of ln mu,
        sqrt(model_rel^2 + e_m^2 + (slip_dev / mu')^2) / S, e_m the measurement's (:func:`measurement_error`);
        (0, 0) where S <= 0.01 (the linear region: no information).
    """
    if not (model > 0.0) or not (sens > 0.01):
        return 0.0, 0.0
    meas = measurement_error(par)
    var = noise_var + (model_rel * model) ** 2 + (meas * util) ** 2
    info = w * (sens * model) ** 2 / var
    rel_slip = slip_dev / model
    return info, math.sqrt(model_rel ** 2 + meas ** 2 + rel_slip * rel_slip) / sens


@njit
def systematic_floor(par):
    """sigma_0 = sqrt(model_std^2 + e_m^2) (:func:`measurement_error`): the least systematic error of ln mu
    that any held evidence carries (module docstring, "Errors that do not average")."""
    return math.hypot(par.model_std, measurement_error(par))


@njit
def systematic_interval(par, lo, med, hi, spread_sum, info_sum, bound):
    """The 90 % interval with the errors that do not average: the posterior's (lo, med, hi) widened in log mu
    by z sigma_sys in quadrature (module docstring), sigma_sys = the information-weighted mean of the
    systematic shifts of the samples the posterior holds (``spread_sum`` / ``info_sum``, from
    :func:`systematic_share`), at least sigma_0 (:func:`systematic_floor`); never beyond the prior's
    range. The lower end does not fall below this sample's own lower bound ``bound`` (what the tire
    transmits now, less 1.645 of its uncertainty: observable whatever the relation's error), nor below the
    posterior's widened by sigma_0 where that is lower."""
    sigma0 = systematic_floor(par)
    sigma = max(sigma0, spread_sum / info_sum) if info_sum > 0.0 else sigma0
    sigma = min(sigma, math.log(par.prior_hi / par.prior_lo))     # beyond it the prior's range bounds it
    d_lo = math.log(med / lo)
    d_hi = math.log(hi / med)
    lo0 = med * math.exp(-math.sqrt(d_lo * d_lo + (Z90 * sigma0) ** 2))
    lo2 = max(med * math.exp(-math.sqrt(d_lo * d_lo + (Z90 * sigma) ** 2)), min(bound, lo0))
    hi2 = med * math.exp(math.sqrt(d_hi * d_hi + (Z90 * sigma) ** 2))
    return max(lo2, min(lo, par.prior_lo)), med, min(hi2, max(hi, par.prior_hi))


# ---------------------------------------------------------------------------------------------- track
@njit
def track_record(par, st, i, lo, med, hi):
    """Front wheel i (0, 1): note its posterior's quantiles (lo, med, hi) at the odometer."""
    b = int(st.track_head[i])
    if st.odometer - st.track_s[i, b] >= par.track_bin or st.track_s[i, b] == -math.inf:
        b = (b + 1) % TRACK_BINS
        st.track_head[i] = b
        st.track_s[i, b] = st.odometer
    st.track_post[i, b, 0] = lo
    st.track_post[i, b, 1] = med
    st.track_post[i, b, 2] = hi


@njit
def track_lookup(par, st, i, s):
    """Front wheel i's bin at odometer s: its index, or -1 when the memory has no bin there."""
    best = -1
    for b in range(TRACK_BINS):
        if st.track_s[i, b] <= s < st.track_s[i, b] + par.track_bin:
            best = b
    return best


# ---------------------------------------------------------------------------------------------- step
@njit
def friction_step(par, st, inp, out):
    """One sample, in place on the state record ``st``: per wheel, the change mixture (distance and track),
    the lower bound, the method's relation when its gates hold, the posterior's quantiles; the ``mu``
    message into ``out``."""
    t = inp.t
    vx = inp.vx
    dt = t - st.t_prev if st.started != 0.0 else 0.0
    if st.started != 0.0 and (dt <= 0.0 or dt > par.gap_time):
        st.recover_until = t + par.recovery_time
        st.has_fx = 0.0
        st.hold_until = -math.inf
        for i in range(2):              # where the car went meanwhile is not known: the track is lost
            for b in range(TRACK_BINS):
                st.track_s[i, b] = -math.inf
    dt = max(dt, 0.0)
    ds = abs(vx) * dt
    st.odometer += ds
    h = 1.0 - math.exp(-ds / par.road_length)
    w = min(1.0, dt / par.information_time)
    force_share = min(1.0, max(dt, par.force_noise_time) / par.information_time)
    if par.transient_rate > 0.0 and st.has_fx != 0.0 and dt > 0.0:      # gate 6
        dsum = 0.0
        fzsum = 0.0
        for i in range(4):
            dsum += inp.fx[i] - st.fx_prev[i]
            fzsum += inp.fz[i]
        if abs(dsum) > par.transient_rate * fzsum * dt:
            st.hold_until = t + par.transient_hold
    recovering = t < st.recover_until or inp.recovering != 0.0
    moving = vx >= par.v_min and inp.low_speed == 0.0 and not recovering
    held = t < st.hold_until
    var_vx = max(inp.cov[0], 0.0) if inp.has_cov != 0.0 else 0.0
    slip_std = math.sqrt(var_vx + par.speed_std_floor ** 2) / max(vx, par.v_min)
    curvature = abs(inp.yaw_rate) / max(abs(vx), par.v_min)
    track_ok = par.track_length > 0.0 and 0.5 * par.wheelbase * par.wheelbase * curvature <= par.track_offset_max
    h_track = 1.0 - math.exp(-ds / par.track_length) if par.track_length > 0.0 else 0.0
    loglik = np.empty(GRID_SIZE)
    g = np.empty(GRID_SIZE)
    for i in range(4):
        fx, fz, slip = inp.fx[i], inp.fz[i], inp.slip[i]
        # the change target and rate: the prior, or the front wheel's posterior where it saw a change
        hi_ = h
        for j in range(GRID_SIZE):
            g[j] = par.prior[j]
        if i >= 2 and track_ok and moving:
            b = track_lookup(par, st, i - 2, st.odometer - par.wheelbase)
            if b >= 0 and h_track > hi_:
                hi_ = h_track
                quantiles_on_grid(par, st.track_post[i - 2, b, 0], st.track_post[i - 2, b, 1],
                                  st.track_post[i - 2, b, 2], g)
        for j in range(GRID_SIZE):
            loglik[j] = 0.0
        info = 0.0
        spread = 0.0
        bound = 0.0
        if fz >= par.fz_min and moving:
            # gate 5: a force that changes fast lags (the RLS memory) and is not what the tire transmits now
            settled = not (par.max_force_rate >= 0.0 and st.has_fx != 0.0 and dt > 0.0
                           and abs(fx - st.fx_prev[i]) > par.max_force_rate * fz * dt)
            # the lower bound: the side force the axle needs, and F_x where it is settled
            fy = 0.0
            if inp.has_ay != 0.0:
                other = i ^ 1                        # the other wheel of the axle
                share = par.lr if i < 2 else par.lf
                axle = par.mass * abs(inp.ay) * share / par.wheelbase
                fy = max(0.0, axle - st.mu_hi[other] * inp.fz[other])
            fx_b = fx if settled else 0.0
            use = math.sqrt(fx_b * fx_b + fy * fy) / fz
            var_f = (inp.fx_std[i] ** 2 if settled else 0.0) + (par.lateral_force_std * fy) ** 2
            use_std = math.sqrt(var_f) / fz + measurement_error(par) * use
            bound = use - Z90 * use_std
            # the method's relation
            direction = sign(fx) == sign(slip) and fx != 0.0
            tan_alpha = math.tan(inp.alpha[i])
            s, lam_eq, _, cos_eta, _ = theoretical_slip(par.tire.theta, slip, tan_alpha)
            relation = settled and direction and not held
            if par.method == METHOD_SP:
                relation = relation and cos_eta >= par.cos_eta_min
                util = equivalent_utilization(cos_eta, fx, fz)
                force_var = (inp.fx_std[i] / (max(cos_eta, 1e-6) * fz)) ** 2
            else:
                relation = relation and par.ss_slip_min <= abs(slip) <= par.ss_slip_max
                util = abs(fx) / fz
                force_var = (inp.fx_std[i] / fz) ** 2
            slip_var = 0.0
            model_rel = relation_error(par, cos_eta)
            meas = measurement_error(par)
            if relation:                              # at the previous posterior median (docstring)
                med0 = interval_quantiles(par, st.posterior[i])[1]
                if par.method == METHOD_SP:
                    model0, slope = similarity_model(par, med0, lam_eq)
                    sens = 1.0 - lam_eq * slope / model0 if model0 > 0.0 else 0.0
                    slip_dev = slip_effect(par, med0, slip, tan_alpha, fx, fz, slip_std, util, model0)
                else:
                    model0 = med0 * par.ss_k0 * abs(slip)
                    sens = 1.0
                    slip_dev = med0 * par.ss_k0 * slip_std
                slip_var = slip_dev * slip_dev
                info, spread = systematic_share(par, w, model0, sens, util, force_share * force_var + slip_var,
                                                slip_dev, model_rel)
            for j in range(GRID_SIZE):
                mu = par.grid[j]
                ll = lower_bound_loglik(par, mu, use, use_std)
                if relation:
                    if par.method == METHOD_SP:
                        model = similarity_prediction(par, mu, lam_eq)
                    else:
                        model = mu * par.ss_k0 * abs(slip)
                    var = force_share * force_var + (model_rel * model) ** 2 + (meas * util) ** 2 + slip_var
                    ll += gaussian_loglik(util - model, var)
                loglik[j] = w * ll
        st.change[i] = update_posterior(st.posterior[i], loglik, g, hi_)
        keep = 1.0 - st.change[i]                 # the held share of the posterior: so of its evidence
        st.sys_info[i] *= keep
        st.sys_spread[i] *= keep
        if info > 0.0:
            st.sys_info[i] += info
            st.sys_spread[i] += info * spread
        q05, q50, q95 = interval_quantiles(par, st.posterior[i])
        q05 = min(q05, max(likelihood_lower_end(par, st.posterior[i]), par.prior_lo))   # module docstring
        if i < 2 and moving:
            track_record(par, st, i, q05, q50, q95)
        lo, med, hi = systematic_interval(par, q05, q50, q95, st.sys_spread[i], st.sys_info[i], bound)
        out.mu[i] = med
        out.mu_lo[i] = lo
        out.mu_hi[i] = hi
        st.mu_hi[i] = hi
        out.mu_valid[i] = 1.0 if 0.5 * (hi - lo) <= par.valid_width * med else 0.0
        st.fx_prev[i] = fx
    out.t = t
    out.recovering = 1.0 if recovering else 0.0
    st.started = 1.0
    st.t_prev = t
    st.has_fx = 1.0


@njit
def friction_step_on_buffers(par, st, inp, out):
    """:func:`friction_step` on the float64 buffers of its records (the stage core's call, :class:`KernelStep`)."""
    friction_step(as_record(par, PARAMS), as_record(st, STATE), as_record(inp, INPUT_RECORD), as_record(out, OUTPUT_RECORD))


# ---------------------------------------------------------------------------------------------- stage core
def prior_grid(lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """The grid over mu and the prior, uniform in ln mu, whose 5 % and 95 % quantiles are [lo, hi].

    The prior is uniform in ln mu on [a, b] = [lo / (hi/lo)^(1/18), hi (hi/lo)^(1/18)] (no preference for an
    order of magnitude: ice, snow, wet and dry asphalt alike); GRID_SIZE log-spaced points whose cells
    (bounded by the geometric midpoints) tile [a, b] carry equal masses. (Uniform in mu, as before, put 5 %
    below 0.1 only with a support down to 0.04, and the 5 % quantile of an interval relaxing towards it
    reached an ice road's 0.1 only in the limit.)

    Parameters
    ----------
    lo, hi : float
        The prior's 90 % interval.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        The grid points and the prior's masses (summing to 1).
    """
    pad = (hi / lo) ** (1.0 / 18.0)
    a, b = lo / pad, hi * pad
    r = (b / a) ** (1.0 / GRID_SIZE)                  # cell ratio: GRID_SIZE cells tile [a, b]
    edges = a * r ** np.arange(GRID_SIZE + 1)
    grid = np.sqrt(edges[1:] * edges[:-1])
    prior = np.full(GRID_SIZE, 1.0 / GRID_SIZE)
    return grid, prior


class SimilarityPrincipleFriction:
    """The friction role by the partitioned similarity principle, Eq. 46-50 (the paper's method), with a 90 %
    interval.

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car (its tire gives the baseline curve, its wheelbase the track delay).
    config : FrictionConfig, optional
        The ``[friction]`` settings.
    """

    name = "sp"
    method = METHOD_SP

    def __init__(self, vehicle: VehicleConfig | None = None, config: FrictionConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or FrictionConfig()
        c = self.config
        if not c.prior_lo < c.prior_hi:
            raise ValueError(f"friction prior [{c.prior_lo}, {c.prior_hi}] is empty")
        self.tire = MagicFormulaTire(self.vehicle.tire)
        self.baseline: SimilarityBaseline = derive_baseline(self.tire)
        self.rays = RayTable.of(self.tire)
        b = self.baseline
        u = np.linspace(0.0, c.ss_slip_max, 200)
        self.ss_k0 = float(np.dot(u, self.tire.mu_x0(u)) / np.dot(u, u))
        self.grid, self.prior = prior_grid(c.prior_lo, c.prior_hi)
        self.params = pack_config(PARAMS, c, tire=self.tire.record[0], method=self.method,
                                  k_lambda1=b.k_lambda1, k_lambda2=b.k_lambda2, initial_slope=b.initial_slope,
                                  p_slip=b.p_slip, b_lambda=b.b_lambda, k_lambda=b.k_lambda, k_mu=b.k_mu,
                                  ss_k0=self.ss_k0, wheelbase=self.vehicle.vehicle.wheelbase,
                                  lf=self.vehicle.vehicle.lf, lr=self.vehicle.vehicle.lr,
                                  mass=self.vehicle.vehicle.mass, grid=self.grid,
                                  log_grid=np.log(self.grid), prior=self.prior)
        self._kernel_step = KernelStep(friction_step_on_buffers, self.params, INPUTS, OUTPUTS)

    def mu_from_point(self, lam_eq, mu_util):
        """Eq. 48-50 for points (lambda', mu'_utilize) (floats or arrays): returns (mu_max, block), block 0
        (and mu nan) where the ray is steeper than the baseline's initial slope."""
        par, k, logu = self.params[0], self.rays.slopes, self.rays.log_slips
        mu, block = np.vectorize(lambda le, mu_u: mu_from_point(par, k, logu, le, mu_u),
                                 otypes=[float, int])(lam_eq, mu_util)
        return (float(mu), int(block)) if np.ndim(mu) == 0 else (mu, block)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> np.ndarray:
        """The state before the first sample (every wheel at the prior), or resumed from a ``mu`` message
        (each wheel's posterior one with its median and interval, less the least systematic widening
        sigma_0 that the message's interval holds and the next step adds again).

        Parameters
        ----------
        from_outputs : mapping, optional
            A ``mu`` message.

        Returns
        -------
        numpy.ndarray
            A :data:`STATE` record (shape (1,)).
        """
        st = new_record(STATE)
        s = st[0]
        s["posterior"] = self.prior
        s["hold_until"] = -np.inf
        s["recover_until"] = -np.inf
        s["track_s"] = -np.inf
        s["mu_hi"] = self.config.prior_hi
        keys = [f"mu_{w}" for w in _W] + [f"mu_lo_{w}" for w in _W] + [f"mu_hi_{w}" for w in _W]
        if from_outputs is not None and all(k in from_outputs for k in keys):
            g = np.empty(GRID_SIZE)
            par = self.params[0]
            z0 = Z90 * systematic_floor(par)
            for i, w in enumerate(_W):
                lo, med, hi = (float(from_outputs[f"{k}_{w}"]) for k in ("mu_lo", "mu", "mu_hi"))
                if not 0.0 < lo <= med <= hi < math.inf:        # not an interval: this wheel starts at the prior
                    continue
                d_lo = math.log(med / lo)
                d_hi = math.log(hi / med)
                lo = med * math.exp(-math.sqrt(max(d_lo * d_lo - z0 * z0, 0.0)))
                hi = med * math.exp(math.sqrt(max(d_hi * d_hi - z0 * z0, 0.0)))
                quantiles_on_grid(par, lo, med, hi, g)
                s["posterior"][i] = g
        return st

    def step(self, state: np.ndarray, inputs: Mapping[str, float]) -> tuple[np.ndarray, dict]:
        """One sample.

        Parameters
        ----------
        state : numpy.ndarray
            From :meth:`initial_state` or the previous step (not modified).
        inputs : mapping
            A ``state`` message (``cov``, ``fy_*``, ``fx_std_*``, ``low_speed``, ``recovering`` optional).

        Returns
        -------
        (numpy.ndarray, dict)
            The new state and the ``mu`` message fields.
        """
        return self._kernel_step(state, inputs)


class SlipSlopeFriction(SimilarityPrincipleFriction):
    """The slip-slope baseline (the paper's refs [22, 31]) with a 90 % interval: mu'_utilize = mu K_0 |lambda|
    in the low-slip region (module docstring); longitudinal only (the paper: "SS only considers the
    longitudinal slip"). The same lower bound, gates, track and change mixture as SP.

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car (its tire gives the baseline curve, its wheelbase the track delay).
    config : FrictionConfig, optional
        The ``[friction]`` settings.
    """

    name = "ss"
    method = METHOD_SS


FRICTION_ESTIMATORS = {"sp": SimilarityPrincipleFriction, "ss": SlipSlopeFriction}


def make_friction_estimator(kind: str = "sp", vehicle: VehicleConfig | None = None,
                            config: FrictionConfig | None = None) -> SimilarityPrincipleFriction:
    """The friction estimator ``kind`` ("sp" or "ss").

    Parameters
    ----------
    kind : str
    vehicle : VehicleConfig, optional
    config : FrictionConfig, optional

    Returns
    -------
    SimilarityPrincipleFriction
    """
    try:
        cls = FRICTION_ESTIMATORS[kind]
    except KeyError:
        raise ValueError(f"unknown friction method {kind!r} (choose from {', '.join(FRICTION_ESTIMATORS)})") from None
    return cls(vehicle, config)
