"""The friction role: per-wheel tire-road peak friction mu_max from the state filter's outputs.

Variants (same interface): :class:`SimilarityPrincipleFriction` (partitioned SP, Eq. 37-50, the paper's
method) and :class:`SlipSlopeFriction` (the paper's slip-slope baseline, refs [22, 31]).

Validity and hold (the paper is silent; our rule). A wheel's sample is *valid* when
 1. the vehicle moves: v_X >= ``v_min``;
 2. the wheel carries load: F_z >= ``fz_min``;
 3. the longitudinal force carries the information: cos(eta) = |lambda| / s >= ``cos_eta_min``
    (Eq. 47 divides |F_X| by cos eta; at small cos eta noise in F_X is amplified);
 4. the excitation leaves the linear region, where the similarity curves of all mu coincide and mu is
    unobservable: the ray slope k = mu'/lambda' must be <= the slope of the baseline's secant at
    ``excitation`` x lambda'_P (block I), mu'_utilize >= ``util_min`` and lambda' >= ``slip_min`` (well
    above the slip error that a v_X error of a few cm/s makes);
 5. the raw estimate lies in [mu_lo, mu_hi];
 6. the force is settled: |dF_X/dt| <= ``max_force_rate`` x F_z per second (the RLS force lags a fast
    change, and a lagging force read against the current slip gives a wrong mu);
 7. the slip is well above its own uncertainty: |lambda| >= ``slip_sigma_factor`` x sigma_lambda, with
    sigma_lambda = sqrt(P_vx)/v_X from the state filter's covariance (``cov`` in the state message). During
    hard braking the filter's v_X is least certain, and a v_X error of 0.1 m/s at 10 m/s is a fake slip of 1 %;
 8. conditions 1-7 have held for ``persist`` consecutive samples (force and slip transients are shorter);
 9. the vehicle is not in a longitudinal force transient: no sample within the last ``transient_hold`` s
    had |d(sum F_X)/dt| > ``transient_rate`` x sum F_z per second (0: off). The state filter integrates
    v_X from the RLS forces, which lag a fast change of the total force (brake onset); until the wheel
    speeds have pulled v_X back, every wheel's slip carries that v_X error, which rule 7 cannot see (the
    filter's P_vx does not know the lag). On split_accel_brake the rear right, on 0.85, read 0.21-0.28 at
    brake onset (v_X 0.14 m/s high, 1.9 % of fake slip against 0.7 % true). The RLS noise in sum F_X is
    0.03-0.06 sum F_z/s (median), that brake onset 5.
A valid raw estimate enters a first-order low-pass filter (time constant ``tau``; the first valid sample
of a wheel initialises it). When a sample is not valid, the wheel's last good value is held and its
flag is 0. Until a wheel has had a valid sample it reports ``initial_mu`` with flag 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.jit import njit
from services.common.layout import WireLayout, as_kernel_arg, config_dtype, new_record, pack_config, topic_layout
from services.common.logformat import per_wheel
from services.common.params import WHEELS, VehicleConfig, load_vehicle
from services.common.tire import TIRE, MagicFormulaTire, equivalent_utilization, sign, theoretical_slip

from .similarity import RayTable, SimilarityBaseline, derive_baseline, mu_from_point

_W = WHEELS


@dataclass(frozen=True)
class FrictionConfig:
    """TOML section ``[friction]``."""

    v_min: float = field(default=3.0, metadata={"lo": 0.0})
    fz_min: float = field(default=300.0, metadata={"lo": 0.0})
    cos_eta_min: float = field(default=0.5, metadata={"lo": 0.0, "hi": 1.0})
    excitation: float = field(default=0.5, metadata={"lo": 0.0, "hi": 1.0})
    util_min: float = field(default=0.05, metadata={"lo": 0.0})
    slip_min: float = field(default=0.01, metadata={"lo": 0.0})
    mu_lo: float = field(default=0.05, metadata={"lo": 0.0})
    mu_hi: float = field(default=1.5, metadata={"lo": 0.0})
    tau: float = field(default=0.05, metadata={"lo": 0.0})
    max_force_rate: float = field(default=1.0, metadata={"lo": 0.0})     # [F_z per s]
    slip_sigma_factor: float = field(default=3.0, metadata={"lo": 0.0})
    persist: float = field(default=5.0, metadata={"lo": 1.0, "hi": 1000.0})
    initial_mu: float = field(default=1.0, metadata={"lo": 0.05, "hi": 1.5})
    transient_rate: float = field(default=1.0, metadata={"lo": 0.0})    # [sum F_z per s]; 0: off
    transient_hold: float = field(default=0.3, metadata={"lo": 0.0})    # [s]
    block3_rule: str = field(default="curve", metadata={"choices": ("curve", "paper")})
    # slip-slope baseline
    ss_forgetting: float = field(default=0.98, metadata={"lo": 0.5, "hi": 1.0})
    ss_slip_min: float = field(default=0.005, metadata={"lo": 0.0})
    ss_slip_max: float = field(default=0.03, metadata={"lo": 0.0})


#: Method codes in the parameter record.
METHOD_SP, METHOD_SS = 0.0, 1.0

#: The estimator's parameters: the config, the tire, the method and the baseline constants derived from it.
PARAMS = config_dtype(FrictionConfig, extra=(
    ("tire", TIRE), "method", "k_lambda1", "k_lambda2", "initial_slope", "p_slip", "b_lambda", "k_lambda",
    "k_mu", "k_excitation", "ss_k0"))

#: Per wheel: the output mu, whether it has had a valid sample, the persistence counter and the last force;
#: the slip-slope RLS (K, P); the vehicle force-transient hold.
STATE = np.dtype([
    ("started", "f8"), ("t_prev", "f8"),
    ("mu", "f8", (4,)), ("seen", "f8", (4,)), ("run", "f8", (4,)),
    ("has_fx", "f8"), ("fx_prev", "f8", (4,)),
    ("ss_K", "f8", (4,)), ("ss_P", "f8", (4,)),
    ("hold_until", "f8"),          # [s] rule 9: every wheel invalid until then
])

#: Inputs: the fields of the ``state`` topic that the friction uses (its covariance optional); outputs: the
#: ``mu`` topic.
INPUTS = WireLayout.of_fields(("t", "vx", *per_wheel("slip"), *per_wheel("alpha"), *per_wheel("fx"),
                               *per_wheel("fz"), "cov:9"), optional={"cov": 0.0})
OUTPUTS = topic_layout("mu")


@njit
def sp_estimate(par, slopes, log_slips, slip, alpha, fx, fz):
    """The partitioned similarity principle for one wheel (Eq. 46-50) and its own validity rules 3 and 4
    (module docstring): returns (raw mu, rules met)."""
    s, lam_eq, _, cos_eta, _ = theoretical_slip(par.tire.theta, slip, math.tan(alpha))   # Eq. 46
    mu_util = equivalent_utilization(cos_eta, fx, fz)                                    # Eq. 47
    mu, block = mu_from_point(par, slopes, log_slips, lam_eq, mu_util)                   # Eq. 48-50
    k = mu_util / max(lam_eq, 1e-9)
    ok = (cos_eta >= par.cos_eta_min and k <= par.k_excitation and mu_util >= par.util_min
          and lam_eq >= par.slip_min and block > 0)
    return mu, ok and sign(fx) == sign(slip)       # the force acts in the direction of the slip


@njit
def ss_estimate(par, st, i, slip, fx, fz):
    """The slip-slope baseline for wheel i: one RLS step of K in mu'_utilize = K lambda over
    ``ss_slip_min`` <= |lambda| <= ``ss_slip_max``; returns (raw mu = K / K_0, excited)."""
    lam = abs(slip)
    util = abs(fx) / max(fz, 1.0)                  # Eq. 37
    excited = par.ss_slip_min <= lam <= par.ss_slip_max
    if excited:
        lf = par.ss_forgetting
        K, P = st.ss_K[i], st.ss_P[i]
        gain = P * lam / (lf + lam * P * lam)
        st.ss_K[i] = K + gain * (util - lam * K)
        st.ss_P[i] = (1.0 - gain * lam) * P / lf
    return st.ss_K[i] / par.ss_k0, excited


@njit
def friction_step(par, slopes, log_slips, st, inp, out):
    """One sample, in place on the state record ``st``: each wheel's raw estimate, the validity rules 1-9
    (module docstring), the low-pass filter of valid samples and the hold of invalid ones; the ``mu``
    message into ``out``."""
    t = inp.t
    vx = inp.vx
    dt = 0.0 if st.started == 0.0 else max(t - st.t_prev, 0.0)
    a = dt / (par.tau + dt) if par.tau > 0 else 1.0
    if par.transient_rate > 0.0 and st.has_fx != 0.0 and dt > 0.0:      # rule 9
        dsum = 0.0
        fzsum = 0.0
        for i in range(4):
            dsum += inp.fx[i] - st.fx_prev[i]
            fzsum += inp.fz[i]
        if abs(dsum) > par.transient_rate * fzsum * dt:
            st.hold_until = t + par.transient_hold
    held = t < st.hold_until
    var_vx = max(inp.cov[0], 0.0) if inp.has_cov != 0.0 else -1.0
    out.t = t
    for i in range(4):
        slip, fx, fz = inp.slip[i], inp.fx[i], inp.fz[i]
        if par.method == METHOD_SS:
            raw, valid = ss_estimate(par, st, i, slip, fx, fz)
        else:
            raw, valid = sp_estimate(par, slopes, log_slips, slip, inp.alpha[i], fx, fz)
        valid = valid and vx >= par.v_min and fz >= par.fz_min                       # rules 1, 2
        valid = valid and math.isfinite(raw) and par.mu_lo <= raw <= par.mu_hi        # rule 5
        if par.max_force_rate >= 0.0 and st.has_fx != 0.0 and dt > 0.0:              # rule 6
            valid = valid and abs(fx - st.fx_prev[i]) <= par.max_force_rate * fz * dt
        if var_vx >= 0.0:                                                            # rule 7
            valid = valid and abs(slip) >= par.slip_sigma_factor * (math.sqrt(var_vx) / max(vx, par.v_min, 1e-3))
        valid = valid and not held                                                   # rule 9
        st.run[i] = st.run[i] + 1.0 if valid else 0.0                                # rule 8
        valid = valid and st.run[i] >= par.persist
        st.fx_prev[i] = fx
        if valid:
            st.mu[i] = st.mu[i] + a * (raw - st.mu[i]) if st.seen[i] != 0.0 else raw
            st.seen[i] = 1.0
        out.mu[i] = st.mu[i]
        out.mu_valid[i] = 1.0 if valid else 0.0
    st.started = 1.0
    st.t_prev = t
    st.has_fx = 1.0


class SimilarityPrincipleFriction:
    """The friction role by the partitioned similarity principle, Eq. 46-50 (the paper's method).

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car (its tire gives the baseline curve).
    config : FrictionConfig, optional
        The ``[friction]`` settings.
    """

    name = "sp"
    method = METHOD_SP

    def __init__(self, vehicle: VehicleConfig | None = None, config: FrictionConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or FrictionConfig()
        self.tire = MagicFormulaTire(self.vehicle.tire)
        self.baseline: SimilarityBaseline = derive_baseline(self.tire)
        self.rays = RayTable(self.tire)
        b = self.baseline
        u_exc = self.config.excitation * b.p_slip
        k_excitation = float(self.tire.mu_x0(u_exc)) / u_exc if u_exc > 0 else np.inf
        u = np.linspace(0.0, self.config.ss_slip_max, 200)
        self.ss_k0 = float(np.dot(u, self.tire.mu_x0(u)) / np.dot(u, u))
        self.params = pack_config(PARAMS, self.config, tire=self.tire.record[0], method=self.method,
                                  k_lambda1=b.k_lambda1, k_lambda2=b.k_lambda2, initial_slope=b.initial_slope,
                                  p_slip=b.p_slip, b_lambda=b.b_lambda, k_lambda=b.k_lambda, k_mu=b.k_mu,
                                  k_excitation=k_excitation, ss_k0=self.ss_k0)

    def mu_from_point(self, lam_eq, mu_util):
        """Eq. 48-50 for points (lambda', mu'_utilize) (floats or arrays): returns (mu_max, block), block 0
        (and mu nan) where the ray is steeper than the baseline's initial slope."""
        par, k, logu = self.params[0], self.rays.slopes, self.rays.log_slips
        mu, block = np.vectorize(lambda le, mu_u: mu_from_point(par, k, logu, le, mu_u),
                                 otypes=[float, int])(lam_eq, mu_util)
        return (float(mu), int(block)) if np.ndim(mu) == 0 else (mu, block)

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> np.ndarray:
        """The state before the first sample (every wheel at ``initial_mu``, not yet seen), or with the mu
        of a ``mu`` message to resume from (seen).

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
        s["mu"] = self.config.initial_mu
        s["ss_K"] = self.ss_k0 * self.config.initial_mu
        s["ss_P"] = 1e3
        s["hold_until"] = -np.inf
        if from_outputs is not None and all(f"mu_{w}" in from_outputs for w in _W):
            s["mu"] = [float(from_outputs[f"mu_{w}"]) for w in _W]
            s["seen"] = 1.0
        return st

    def step(self, state: np.ndarray, inputs: Mapping[str, float]) -> tuple[np.ndarray, dict]:
        """One sample.

        Parameters
        ----------
        state : numpy.ndarray
            From :meth:`initial_state` or the previous step (not modified).
        inputs : mapping
            A ``state`` message (``cov`` optional).

        Returns
        -------
        (numpy.ndarray, dict)
            The new state and the ``mu`` message fields.
        """
        st = state.copy()
        out = OUTPUTS.new()
        friction_step(self.params[0], self.rays.slopes, self.rays.log_slips, as_kernel_arg(st)[0],
                      INPUTS.pack(inputs)[0], out[0])
        return st, OUTPUTS.unpack(out)


class SlipSlopeFriction(SimilarityPrincipleFriction):
    """The slip-slope baseline (the paper's refs [22, 31]): mu'_utilize = K lambda in the low-slip region,
    mu_max = K / K_0, with K by a per-wheel RLS (forgetting ``ss_forgetting``) over samples with
    ``ss_slip_min`` <= |lambda| <= ``ss_slip_max`` and K_0 the baseline curve's slope fitted on
    [0, ss_slip_max]. Longitudinal only (the paper: "SS only considers the longitudinal slip"). The same
    validity rules 1, 2 and 5-9 as SP."""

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
