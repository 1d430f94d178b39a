"""N vehicles (or N calibration candidates) through the whole estimator at once: RLS -> state filter -> friction,
with the mu feedback of :class:`vdse.estimator.Estimator` (the state filter at sample k uses the mu of k-1),
in one numba kernel that loops over the vehicles.

Per vehicle the numerics are those of the single-vehicle numba kernels (services/*/fast.py), which match
the numpy reference cores up to rounding. Each vehicle has its own parameter rows, so the N entries may
differ in vehicle, RLSConfig, StateFilterConfig and FrictionConfig (calibration sweeps).

    be = BatchEstimator(1000, state_filter_config=[StateFilterConfig(c_r1=c) for c in grid])
    est = be.step({"t": t_arr, "steer": ..., "omega_fl": ..., ...})   # dict of (N,) arrays
    est["vx"]                                                           # (N,)

``parallel=True`` uses a numba ``prange`` kernel (threads over vehicles) instead of the serial loop.
:class:`FusedEstimator` is the single-vehicle case with the dict-of-floats interface of ``Estimator.step``.
"""
from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from services.mu_sp import fast as fmu
from services.mu_sp.core import FrictionConfig, make_friction_estimator
from services.state_ckf import fast as fckf
from services.state_ckf.core import StateFilterConfig, make_state_filter
from services.tire_force_rls import fast as frls
from services.tire_force_rls.core import RLSConfig, TireForceRLS

from services.common.logformat import ESTIMATES, MEASURED
from services.common.params import VehicleConfig, load_stage_config, load_vehicle

try:
    import numba as _numba
    from numba import prange
except ImportError:  # pragma: no cover
    _numba = None
    prange = range

# numba's on-disk cache is keyed on this file only, but these kernels compile in the stage kernels they call:
# a hash of those sources in the kernels' names makes an edit there recompile here instead of loading stale code.
_DEPS = hashlib.sha1(b"".join(Path(m.__file__).read_bytes() for m in (fckf, fmu, frls, sys.modules[__name__]))
                     ).hexdigest()[:12]


def njit(fn=None, **kw):
    if fn is None:
        return lambda f: njit(f, **kw)
    if _numba is None:  # pragma: no cover
        return fn
    fn.__qualname__ = f"{fn.__name__}_{_DEPS}"
    return _numba.njit(cache=True, fastmath=False, error_model="numpy", **kw)(fn)

NMEAS = len(MEASURED)
NEST = len(ESTIMATES)
_M = {k: i for i, k in enumerate(MEASURED)}
M_T, M_STEER, M_AX, M_AY, M_R = _M["t"], _M["steer"], _M["ax"], _M["ay"], _M["yaw_rate"]
M_OMEGA = _M["omega_fl"]
M_TORQUE = _M["torque_fl"]
assert MEASURED[M_OMEGA:M_OMEGA + 4] == ("omega_fl", "omega_fr", "omega_rl", "omega_rr")
assert MEASURED[M_TORQUE:M_TORQUE + 4] == ("torque_fl", "torque_fr", "torque_rl", "torque_rr")
assert ESTIMATES == ("t", "vx", "vy", "yaw_rate", "beta", *(f"{q}_{w}" for q in ("fx", "fz", "slip", "alpha", "mu", "mu_valid",
                                                                                "fy")
                                                          for w in ("fl", "fr", "rl", "rr")))


O_RIN = 0
O_RNEW = O_RIN + frls.NIN
O_ROUT = O_RNEW + frls.NSTATE
O_CIN = O_ROUT + frls.NOUT
O_CNEW = O_CIN + fckf.NIN
O_COUT = O_CNEW + fckf.NSTATE
O_FIN = O_COUT + fckf.NOUT
O_FNEW = O_FIN + fmu.NIN
O_FOUT = O_FNEW + fmu.NSTATE
O_CWK = O_FOUT + fmu.NOUT
NSCRATCH = O_CWK + fckf.NWORK


@njit
def vehicle_step(i, rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu, has_mu,
                 sens, est, sc):
    """The whole estimator for vehicle i: sens[:, i] (MEASURED order) -> est[:, i] (ESTIMATES order);
    ``sc``: scratch of NSCRATCH floats."""
    # ---- RLS
    rin = sc[O_RIN:O_RIN + frls.NIN]
    rin[frls.I_T] = sens[M_T, i]
    rin[frls.I_AX] = sens[M_AX, i]
    rin[frls.I_AY] = sens[M_AY, i]
    for w in range(4):
        rin[frls.I_OMEGA + w] = sens[M_OMEGA + w, i]
        rin[frls.I_TORQUE + w] = sens[M_TORQUE + w, i]
    rnew = sc[O_RNEW:O_RNEW + frls.NSTATE]
    rout = sc[O_ROUT:O_ROUT + frls.NOUT]
    frls.rls_step(rls_par[i], rls_st[i], rin, rnew, rout)
    rls_st[i, :] = rnew
    # ---- state filter (mu of the previous sample)
    cin = sc[O_CIN:O_CIN + fckf.NIN]
    cin[fckf.I_T] = sens[M_T, i]
    cin[fckf.I_AX] = sens[M_AX, i]
    cin[fckf.I_AY] = sens[M_AY, i]
    cin[fckf.I_R] = sens[M_R, i]
    cin[fckf.I_STEER] = sens[M_STEER, i]
    for w in range(4):
        cin[fckf.I_OMEGA + w] = sens[M_OMEGA + w, i]
        cin[fckf.I_FX + w] = rout[1 + w]
        cin[fckf.I_MU + w] = last_mu[i, w]
    cin[fckf.I_HASMU] = has_mu[i]
    cnew = sc[O_CNEW:O_CNEW + fckf.NSTATE]
    cout = sc[O_COUT:O_COUT + fckf.NOUT]
    fckf.ckf_step_wk(ckf_par[i], ckf_st[i], cin, cnew, cout, sc[O_CWK:O_CWK + fckf.NWORK])
    ckf_st[i, :] = cnew
    # ---- friction
    fin = sc[O_FIN:O_FIN + fmu.NIN]
    fin[fmu.I_T] = cout[0]
    fin[fmu.I_VX] = cout[1]
    for w in range(4):
        o = 5 + 5 * w
        fin[fmu.I_SLIP + w] = cout[o + 3]
        fin[fmu.I_ALPHA + w] = cout[o + 4]
        fin[fmu.I_FX + w] = cout[o]
        fin[fmu.I_FZ + w] = cout[o + 2]
    fin[fmu.I_VARVX] = max(cout[25], 0.0)          # P_vx of the state filter (cov[0])
    fnew = sc[O_FNEW:O_FNEW + fmu.NSTATE]
    fout = sc[O_FOUT:O_FOUT + fmu.NOUT]
    j = tab_idx[i]
    fmu.friction_step(fr_par[i], tabs_k[j], tabs_l[j], fr_st[i], fin, fnew, fout)
    fr_st[i, :] = fnew
    has_mu[i] = 1.0
    # ---- estimate row
    est[0, i] = fout[0]
    for q in range(4):
        est[1 + q, i] = cout[1 + q]
    for w in range(4):
        o = 5 + 5 * w
        est[5 + w, i] = cout[o]            # fx
        est[9 + w, i] = cout[o + 2]        # fz
        est[13 + w, i] = cout[o + 3]       # slip
        est[17 + w, i] = cout[o + 4]       # alpha
        last_mu[i, w] = fout[1 + 2 * w]
        est[21 + w, i] = fout[1 + 2 * w]   # mu
        est[25 + w, i] = fout[2 + 2 * w]   # mu_valid
        est[29 + w, i] = cout[o + 1]       # fy


@njit
def batch_step(rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu, has_mu, sens, est):
    sc = np.empty(NSCRATCH)
    for i in range(sens.shape[1]):
        vehicle_step(i, rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu, has_mu,
                     sens, est, sc)


if _numba is not None:
    @njit(parallel=True)
    def batch_step_parallel(rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu,
                            has_mu, sens, est):
        for i in prange(sens.shape[1]):
            vehicle_step(i, rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu,
                         has_mu, sens, est, np.empty(NSCRATCH))
else:  # pragma: no cover
    batch_step_parallel = batch_step


@njit
def batch_run(rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu, has_mu, sens, est):
    """T samples of N vehicles in one call: sens (T, NMEAS, N) -> est (T, NEST, N); vehicle-major loop."""
    sc = np.empty(NSCRATCH)
    for i in range(sens.shape[2]):
        for t in range(sens.shape[0]):
            vehicle_step(i, rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu,
                         has_mu, sens[t], est[t], sc)


if _numba is not None:
    @njit(parallel=True)
    def batch_run_parallel(rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu,
                           has_mu, sens, est):
        """batch_run with the vehicles spread over threads (each thread runs its vehicles through all T samples:
        no synchronisation per sample)."""
        for i in prange(sens.shape[2]):
            sc = np.empty(NSCRATCH)
            for t in range(sens.shape[0]):
                vehicle_step(i, rls_par, ckf_par, fr_par, tabs_k, tabs_l, tab_idx, rls_st, ckf_st, fr_st, last_mu,
                             has_mu, sens[t], est[t], sc)
else:  # pragma: no cover
    batch_run_parallel = batch_run


def _per_vehicle(value, n: int, name: str) -> list:
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"{name}: {len(value)} entries for {n} vehicles")
        return list(value)
    return [value] * n


class BatchEstimator:
    """RLS -> state filter -> friction for N vehicles per call (``step(dict of (N,) arrays) -> dict of (N,)``).

    ``vehicle_cfg``, ``rls_config``, ``state_filter_config``, ``friction_config``: one value for all vehicles
    or a sequence of N (per-vehicle constants). Defaults as :class:`vdse.estimator.Estimator` (stage configs
    from ``vehicle_file`` when given). The parameter rows are the public arrays ``rls_par``, ``ckf_par``,
    ``fr_par`` (N, NPAR) of the kernels' layouts (services/*/fast.py ``pack_params``).
    """

    def __init__(self, n_vehicles: int, vehicle_cfg: VehicleConfig | Sequence[VehicleConfig] | None = None,
                 state_filter: str = "asrckf", mu_method: str = "sp", *,
                 rls_config: RLSConfig | Sequence[RLSConfig] | None = None,
                 state_filter_config: StateFilterConfig | Sequence[StateFilterConfig] | None = None,
                 friction_config: FrictionConfig | Sequence[FrictionConfig] | None = None,
                 vehicle_file: str | Path | None = None, parallel: bool = False):
        n = int(n_vehicles)
        if n < 1:
            raise ValueError("n_vehicles must be >= 1")
        self.n = n
        vehs = _per_vehicle(vehicle_cfg if vehicle_cfg is not None else load_vehicle(vehicle_file), n, "vehicle_cfg")
        rcs = _per_vehicle(rls_config if rls_config is not None
                           else load_stage_config(RLSConfig, "rls", vehicle_file), n, "rls_config")
        scs = _per_vehicle(state_filter_config if state_filter_config is not None
                           else load_stage_config(StateFilterConfig, "state_filter", vehicle_file), n,
                           "state_filter_config")
        fcs = _per_vehicle(friction_config if friction_config is not None
                           else load_stage_config(FrictionConfig, "friction", vehicle_file), n, "friction_config")
        self.state_filter, self.mu_method = state_filter, mu_method
        self.parallel = parallel
        # reference objects only to derive constants (deduplicated: the friction stage tabulates its rays)
        rls_cache, ckf_cache, fr_cache, tabs = {}, {}, {}, {}
        self.rls_par = np.empty((n, frls.NPAR))
        self.ckf_par = np.empty((n, fckf.NPAR))
        self.fr_par = np.empty((n, fmu.NPAR))
        self.tab_idx = np.empty(n, dtype=np.int64)
        self._rls0 = np.empty((n, frls.NSTATE))
        self._ckf0 = np.empty((n, fckf.NSTATE))
        self._fr0 = np.empty((n, fmu.NSTATE))
        tk_list, tl_list = [], []
        for i in range(n):
            key = (vehs[i], rcs[i])
            if key not in rls_cache:
                r = TireForceRLS(vehs[i], rcs[i])
                rls_cache[key] = (frls.pack_params(r), frls.state_buffer_from(r))
            self.rls_par[i], self._rls0[i] = rls_cache[key]
            key = (vehs[i], scs[i])
            if key not in ckf_cache:
                c = make_state_filter(state_filter, vehs[i], scs[i])
                adaptive = state_filter == "asrckf" and c.config.adaptive
                ckf_cache[key] = (fckf.pack_params(c.vehicle, c.config, adaptive, c.slip_stiffness),
                                  fckf.state_buffer_from(c, None))
            self.ckf_par[i], self._ckf0[i] = ckf_cache[key]
            key = (vehs[i], fcs[i])
            if key not in fr_cache:
                f = make_friction_estimator(mu_method, vehs[i], fcs[i])
                tkey = vehs[i].tire
                if tkey not in tabs:
                    tk, tl = fmu.ray_table_arrays(f)
                    tabs[tkey] = len(tk_list)
                    tk_list.append(tk)
                    tl_list.append(tl)
                fr_cache[key] = (fmu.pack_params(f), fmu.state_buffer_from(f), tabs[tkey])
            self.fr_par[i], self._fr0[i], self.tab_idx[i] = fr_cache[key]
        self.tabs_k = np.ascontiguousarray(np.stack(tk_list))
        self.tabs_l = np.ascontiguousarray(np.stack(tl_list))
        self.reset()

    def reset(self):
        self.rls_st = self._rls0.copy()
        self.ckf_st = self._ckf0.copy()
        self.fr_st = self._fr0.copy()
        self.last_mu = np.zeros((self.n, 4))
        self.has_mu = np.zeros(self.n)

    def step_array(self, sens: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """sens (len(MEASURED), N) in MEASURED order -> estimates (len(ESTIMATES), N) in ESTIMATES order."""
        sens = np.ascontiguousarray(sens, dtype=float)
        if sens.shape != (NMEAS, self.n):
            raise ValueError(f"sensor array must have shape {(NMEAS, self.n)}, got {sens.shape}")
        if out is None:
            out = np.empty((NEST, self.n))
        kern = batch_step_parallel if self.parallel else batch_step
        kern(self.rls_par, self.ckf_par, self.fr_par, self.tabs_k, self.tabs_l, self.tab_idx, self.rls_st,
             self.ckf_st, self.fr_st, self.last_mu, self.has_mu, sens, out)
        return out

    def step(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One sample of every vehicle: {MEASURED name: (N,) array} -> {ESTIMATES name: (N,) array}."""
        sens = np.empty((NMEAS, self.n))
        for j, k in enumerate(MEASURED):
            sens[j] = inputs[k]
        out = self.step_array(sens)
        return {k: out[j] for j, k in enumerate(ESTIMATES)}

    def run_array(self, sens: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """T samples at once: sens (T, len(MEASURED), N) -> estimates (T, len(ESTIMATES), N), in one kernel call
        (with ``parallel``, each thread takes whole vehicles through all T samples). Same results as T calls of
        :meth:`step_array`; the state continues from (and is left at) the last sample."""
        sens = np.ascontiguousarray(sens, dtype=float)
        if sens.ndim != 3 or sens.shape[1:] != (NMEAS, self.n):
            raise ValueError(f"sensor array must have shape (T, {NMEAS}, {self.n}), got {sens.shape}")
        if out is None:
            out = np.empty((sens.shape[0], NEST, self.n))
        kern = batch_run_parallel if self.parallel else batch_run
        kern(self.rls_par, self.ckf_par, self.fr_par, self.tabs_k, self.tabs_l, self.tab_idx, self.rls_st,
             self.ckf_st, self.fr_st, self.last_mu, self.has_mu, sens, out)
        return out

    def run(self, logs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A whole log per vehicle: {MEASURED name: (T, N) or (T,) array} -> {ESTIMATES name: (T, N)}."""
        T = len(np.asarray(logs["t"]))
        sens = np.empty((T, NMEAS, self.n))
        for j, k in enumerate(MEASURED):
            a = np.asarray(logs[k], dtype=float)
            sens[:, j, :] = a if a.ndim == 2 else a[:, None]
        out = self.run_array(sens)
        return {k: out[:, j, :] for j, k in enumerate(ESTIMATES)}


class FusedEstimator:
    """Drop-in for :class:`vdse.estimator.Estimator` (``step(sensors) -> estimate row``, ``reset()``): the
    three stages in one compiled call per sample (a :class:`BatchEstimator` of one vehicle)."""

    def __init__(self, vehicle: VehicleConfig | None = None, state_filter: str = "asrckf", mu_method: str = "sp",
                 vehicle_file: str | Path | None = None):
        self.batch = BatchEstimator(1, vehicle, state_filter, mu_method, vehicle_file=vehicle_file)
        self._sens = np.empty((NMEAS, 1))
        self._out = np.empty((NEST, 1))
        b = self.batch
        self._args = None
        self.reset()

    def reset(self):
        b = self.batch
        b.reset()
        self._args = (b.rls_par, b.ckf_par, b.fr_par, b.tabs_k, b.tabs_l, b.tab_idx, b.rls_st, b.ckf_st, b.fr_st,
                      b.last_mu, b.has_mu)

    def step(self, sensors: Mapping[str, float]) -> dict:
        sens = np.array([sensors[k] for k in MEASURED], dtype=float).reshape(NMEAS, 1)
        out = self._out
        batch_step(*self._args, sens, out)
        return dict(zip(ESTIMATES, out[:, 0].tolist()))
