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

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.params import WHEELS, VehicleConfig, load_vehicle
from services.common.tire import MagicFormulaTire

from .similarity import (RayTable, SimilarityBaseline, block3_curve_mu, derive_baseline, ray_intersection_block1,
                         ray_intersection_block2)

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


@dataclass(frozen=True)
class FrictionState:
    mu: np.ndarray         # (4,) current output
    seen: np.ndarray       # (4,) bool: had a valid sample
    t_prev: float | None
    aux: tuple = ()        # variant-specific (slip-slope RLS state)
    run: np.ndarray | None = None   # (4,) consecutive samples meeting the conditions
    fx_prev: np.ndarray | None = None
    hold_until: float = -np.inf


def _wheel(msg: Mapping[str, float], prefix: str) -> np.ndarray:
    return np.array([float(msg[f"{prefix}_{w}"]) for w in _W])


class _FrictionEstimator:
    name = "friction"

    def __init__(self, vehicle: VehicleConfig | None = None, config: FrictionConfig | None = None):
        self.vehicle = vehicle or load_vehicle()
        self.config = config or FrictionConfig()
        self.tire = MagicFormulaTire(self.vehicle.tire)
        self.baseline: SimilarityBaseline = derive_baseline(self.tire)
        self.rays = RayTable(self.tire)
        b = self.baseline
        u_exc = self.config.excitation * b.p_slip
        self.k_excitation = float(self.tire.mu_x0(u_exc)) / u_exc if u_exc > 0 else np.inf

    def initial_state(self, from_outputs: Mapping[str, float] | None = None) -> FrictionState:
        mu = np.full(4, self.config.initial_mu)
        seen = np.zeros(4, dtype=bool)
        if from_outputs is not None and all(f"mu_{w}" in from_outputs for w in _W):
            mu = _wheel(from_outputs, "mu")
            seen = np.ones(4, dtype=bool)
        return FrictionState(mu=mu, seen=seen, t_prev=None, aux=self._initial_aux())

    def _initial_aux(self):
        return ()

    def raw_estimate(self, state, msg) -> tuple[np.ndarray, dict[str, np.ndarray], tuple]:
        """(raw mu per wheel, the variant's own rules as named (4,) masks, True = met, aux)."""
        raise NotImplementedError

    def rules(self, state: FrictionState, msg: Mapping[str, float]):
        """The raw estimate and every validity rule but persistence (rules 1-7 and 9 of the module docstring)
        as named (4,) masks, True = met: ``(raw, masks, aux, hold_until)``. A sample is valid when all masks
        hold and they have held for ``persist`` samples (:meth:`step`); ``bench/mu_validity.py`` reads the
        masks one by one."""
        c = self.config
        t = float(msg["t"])
        vx = float(msg["vx"])
        fx, fz = _wheel(msg, "fx"), _wheel(msg, "fz")
        raw, masks, aux = self.raw_estimate(state, msg)
        ok = np.ones(4, dtype=bool)
        masks["1 speed"] = ok & (vx >= c.v_min)
        masks["2 load"] = fz >= c.fz_min
        masks["5 range"] = np.isfinite(raw) & (raw >= c.mu_lo) & (raw <= c.mu_hi)
        cov = msg.get("cov")
        masks["7 slip sigma"] = ok
        if cov is not None and len(cov) == 9:
            sigma_slip = np.sqrt(max(float(cov[0]), 0.0)) / max(vx, c.v_min, 1e-3)
            masks["7 slip sigma"] = np.abs(_wheel(msg, "slip")) >= c.slip_sigma_factor * sigma_slip
        dt = 0.0 if state.t_prev is None else max(t - state.t_prev, 0.0)
        masks["6 force rate"] = ok
        hold_until = state.hold_until
        if state.fx_prev is not None and dt > 0.0:
            dfx = fx - state.fx_prev
            masks["6 force rate"] = np.abs(dfx) <= c.max_force_rate * fz * dt
            if c.transient_rate > 0.0 and abs(float(np.sum(dfx))) > c.transient_rate * float(np.sum(fz)) * dt:
                hold_until = t + c.transient_hold
        masks["9 transient"] = ok & (t >= hold_until)
        return raw, masks, aux, hold_until

    def step(self, state: FrictionState, msg: Mapping[str, float]) -> tuple[FrictionState, dict]:
        c = self.config
        t = float(msg["t"])
        raw, masks, aux, hold_until = self.rules(state, msg)
        valid = np.logical_and.reduce(list(masks.values()))
        fx = _wheel(msg, "fx")
        dt = 0.0 if state.t_prev is None else max(t - state.t_prev, 0.0)
        run = np.where(valid, (state.run if state.run is not None else np.zeros(4)) + 1.0, 0.0)
        valid &= run >= c.persist
        a = dt / (c.tau + dt) if c.tau > 0 else 1.0
        filtered = np.where(state.seen, state.mu + a * (np.where(valid, raw, state.mu) - state.mu), raw)
        mu = np.where(valid, filtered, state.mu)
        new = FrictionState(mu=mu, seen=state.seen | valid, t_prev=t, aux=aux, run=run, fx_prev=fx,
                            hold_until=hold_until)
        out = {"t": t}
        for i, w in enumerate(_W):
            out[f"mu_{w}"] = float(mu[i])
            out[f"mu_valid_{w}"] = 1.0 if valid[i] else 0.0
        return new, out


class SimilarityPrincipleFriction(_FrictionEstimator):
    """Partitioned similarity principle, Eq. 46-50."""

    name = "sp"

    def mu_from_point(self, lam_eq, mu_util):
        """Eq. 48-50: mu_max of a point (lambda', mu'_utilize); returns (mu, block) with block in {1,2,3},
        and 0 where the ray is steeper than the baseline's initial slope (no intersection)."""
        b = self.baseline
        lam_eq = np.asarray(lam_eq, dtype=float)
        mu_util = np.asarray(mu_util, dtype=float)
        k = mu_util / np.maximum(lam_eq, 1e-9)                                    # Eq. 48
        block = np.where(k >= b.k_lambda1, 1, np.where(k > b.k_lambda2, 2, 3))
        block = np.where(k >= b.initial_slope, 0, block)
        _, mu_a = ray_intersection_block1(self.tire, b, np.clip(k, b.k_lambda1, b.initial_slope), self.rays)
        _, mu_b = ray_intersection_block2(b, np.clip(k, b.k_lambda2, b.k_lambda1))
        if self.config.block3_rule == "paper":
            mu_c = b.k_mu * mu_util
        else:
            mu_c = block3_curve_mu(self.tire, k, mu_util, self.rays)
        mu = np.where(block == 1, mu_util / mu_a, np.where(block == 2, mu_util / mu_b, mu_c))   # Eq. 50
        return np.where(block == 0, np.nan, mu), block

    def raw_estimate(self, state, msg):
        c = self.config
        lam = _wheel(msg, "slip")
        alpha = _wheel(msg, "alpha")
        fx = _wheel(msg, "fx")
        fz = _wheel(msg, "fz")
        s, lam_eq, _, cos_eta, _ = self.tire.theoretical_slip(lam, alpha)          # Eq. 46
        mu_util = np.abs(fx) / (np.maximum(cos_eta, 1e-6) * np.maximum(fz, 1.0))  # Eq. 47
        mu, block = self.mu_from_point(lam_eq, mu_util)
        k = mu_util / np.maximum(lam_eq, 1e-9)
        masks = {"3 cos_eta": cos_eta >= c.cos_eta_min, "4 excitation": k <= self.k_excitation,
                 "4 util_min": mu_util >= c.util_min, "4 slip_min": lam_eq >= c.slip_min,
                 "4 on the curve": block > 0,
                 # the force must act in the direction of the slip (driving force with driving slip)
                 "4 force with slip": np.sign(fx) == np.sign(lam)}
        return mu, masks, ()


class SlipSlopeFriction(_FrictionEstimator):
    """Slip-slope baseline: mu'_utilize = K lambda in the low-slip region, mu_max = K / K_0, with K by a
    per-wheel RLS (forgetting ``ss_forgetting``) over samples with ``ss_slip_min`` <= |lambda| <=
    ``ss_slip_max`` and K_0 the baseline curve's slope fitted on [0, ss_slip_max]. Longitudinal only (the paper: "SS only considers the longitudinal slip")."""

    name = "ss"

    def __init__(self, vehicle=None, config=None):
        super().__init__(vehicle, config)
        u = np.linspace(0.0, self.config.ss_slip_max, 200)
        self.k0 = float(np.dot(u, self.tire.mu_x0(u)) / np.dot(u, u))

    def _initial_aux(self):
        return (np.full(4, self.k0 * self.config.initial_mu), np.full(4, 1e3))

    def raw_estimate(self, state, msg):
        c = self.config
        lam = np.abs(_wheel(msg, "slip"))
        util = np.abs(_wheel(msg, "fx")) / np.maximum(_wheel(msg, "fz"), 1.0)       # Eq. 37
        K, P = state.aux
        excited = (lam >= c.ss_slip_min) & (lam <= c.ss_slip_max)
        lf = c.ss_forgetting
        gain = P * lam / (lf + lam * P * lam)
        K_new = np.where(excited, K + gain * (util - lam * K), K)
        P_new = np.where(excited, (1.0 - gain * lam) * P / lf, P)
        return K_new / self.k0, {"ss excited": excited}, (K_new, P_new)


FRICTION_ESTIMATORS = {"sp": SimilarityPrincipleFriction, "ss": SlipSlopeFriction}


def make_friction_estimator(kind: str = "sp", vehicle: VehicleConfig | None = None,
                            config: FrictionConfig | None = None, backend: str = "numpy") -> _FrictionEstimator:
    from services.state_ckf.core import _check_backend
    _check_backend(backend)
    try:
        cls = FRICTION_ESTIMATORS[kind]
        if backend == "numba":
            from .fast import NUMBA_FRICTION_ESTIMATORS
            cls = NUMBA_FRICTION_ESTIMATORS[kind]
    except KeyError:
        raise ValueError(f"unknown friction method {kind!r} (choose from {', '.join(FRICTION_ESTIMATORS)})") from None
    return cls(vehicle, config)
