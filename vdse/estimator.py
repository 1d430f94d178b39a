"""The estimator chain, RLS -> state filter -> friction, compiled once and used everywhere in one process
(`vdse replay`, `vdse evaluate`, `vdse calibrate`, the tests and benches).

It has the distributed pipeline's mu feedback: the state filter at sample k uses the mu published for
sample k-1 (none before the first). Each stage is its own kernel (the same one its stage process runs), so
a lockstep run of the pipeline equals a replay bit for bit.

* :func:`chain_step` - one sample through the three kernels (a kernel itself);
* :func:`replay_records` - a whole log in one kernel call;
* :class:`Estimator` - the chain for one vehicle with the stage cores' dict interface, and
  :meth:`Estimator.replay` for log columns.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np

from services.common.jit import njit
from services.common.layout import WireLayout, columns_to_records, new_record, records_to_columns, topic_layout
from services.common.logformat import ESTIMATES
from services.common.params import VehicleConfig, load_stage_config, load_vehicle
from services.mu_sp import core as mu_sp
from services.state_ckf import core as state_ckf
from services.tire_force_rls import core as rls

#: The chain's state: each stage's, the last mu fed back, and the messages between the stages of a step
#: (kernels allocate no record of their own: a record must live in an array its caller holds).
CHAIN_STATE = np.dtype([("rls", rls.STATE), ("ckf", state_ckf.STATE), ("mu", mu_sp.STATE),
                        ("has_mu", "f8"), ("last_mu", "f8", (4,)), ("last_mu_lo", "f8", (4,)),
                        ("last_mu_hi", "f8", (4,)),
                        ("force", rls.OUTPUTS.dtype), ("ckf_in", state_ckf.INPUTS.dtype),
                        ("state", state_ckf.OUTPUTS.dtype), ("mu_in", mu_sp.INPUTS.dtype),
                        ("mu_out", mu_sp.OUTPUTS.dtype)])

SENSORS = topic_layout("sensors")
#: A row of estimates.csv.
ESTIMATE_ROW = WireLayout.of_fields(ESTIMATES)



@njit
def estimate_row(state, mu, row):
    """One row of estimates.csv from a state message and the mu message of the same sample."""
    row.t = state.t
    row.vx = state.vx
    row.vy = state.vy
    row.yaw_rate = state.yaw_rate
    row.beta = state.beta
    row.vx_std = math.sqrt(max(state.cov[0], 0.0))
    row.vy_std = math.sqrt(max(state.cov[4], 0.0))
    row.yaw_rate_std = math.sqrt(max(state.cov[8], 0.0))
    row.cov_vx_vy = state.cov[1]
    row.cov_vx_yaw_rate = state.cov[2]
    row.cov_vy_yaw_rate = state.cov[5]
    row.nis = state.nis
    row.nis_dof = state.nis_dof
    row.yaw_rate_offset = state.yaw_rate_offset
    row.yaw_rate_offset_std = state.yaw_rate_offset_std
    row.ax_bias = state.ax_bias
    row.ax_bias_std = state.ax_bias_std
    row.low_speed = state.low_speed
    # 1.0 while the state or the friction estimate settles after an input gap (NaN: neither stage says)
    if state.recovering == 1.0 or mu.recovering == 1.0:
        row.recovering = 1.0
    elif math.isnan(state.recovering) and math.isnan(mu.recovering):
        row.recovering = math.nan
    else:
        row.recovering = 0.0
    for i in range(4):
        row.fx[i] = state.fx[i]
        row.fz[i] = state.fz[i]
        row.slip[i] = state.slip[i]
        row.alpha[i] = state.alpha[i]
        row.fy[i] = state.fy[i]
        row.mu[i] = mu.mu[i]
        row.mu_lo[i] = mu.mu_lo[i]
        row.mu_hi[i] = mu.mu_hi[i]
        row.mu_valid[i] = mu.mu_valid[i]
        row.fx_std[i] = state.fx_std[i]


@njit
def estimate_rows(states, mus, rows):
    """:func:`estimate_row` over arrays of state and mu messages (n,)."""
    for k in range(states.shape[0]):
        estimate_row(states[k], mus[k], rows[k])


def estimates_from_messages(states: list[Mapping], mus: list[Mapping]) -> dict[str, np.ndarray]:
    """The estimates.csv columns of state and mu messages of the same samples (what a pipeline run records).

    Parameters
    ----------
    states, mus : lists of mappings
        The ``state`` and ``mu`` messages, sample by sample.

    Returns
    -------
    dict of str to (n,) arrays
    """
    s_lay, m_lay = state_ckf.OUTPUTS, mu_sp.OUTPUTS
    nan = float("nan")          # an optional field that another implementation of a stage did not send
    s = columns_to_records(s_lay, {k: [m.get(k, nan) for m in states] for k in s_lay.names})
    m = columns_to_records(m_lay, {k: [x.get(k, nan) for x in mus] for k in m_lay.names})
    rows = new_record(ESTIMATE_ROW.dtype, len(states))
    estimate_rows(s, m, rows)
    return records_to_columns(ESTIMATE_ROW, rows)


@njit
def chain_step(rls_par, ckf_par, mu_par, cs, sensors, row):
    """One sample through RLS, state filter and friction, in place on the chain state ``cs``; the estimates
    into ``row``. The state filter takes the friction's mu of the previous sample."""
    force = cs.force
    rls.rls_step(rls_par, cs.rls, sensors, force)
    ckf_in = cs.ckf_in
    ckf_in.t = sensors.t
    ckf_in.ax = sensors.ax
    ckf_in.ay = sensors.ay
    ckf_in.yaw_rate = sensors.yaw_rate
    ckf_in.steer = sensors.steer
    for i in range(4):
        ckf_in.omega[i] = sensors.omega[i]
        ckf_in.fx[i] = force.fx[i]
        ckf_in.fx_std[i] = force.fx_std[i]
        ckf_in.mu[i] = cs.last_mu[i]
        ckf_in.mu_lo[i] = cs.last_mu_lo[i]
        ckf_in.mu_hi[i] = cs.last_mu_hi[i]
    ckf_in.recovering = force.recovering
    ckf_in.has_fx_std = 1.0
    ckf_in.has_recovering = 1.0
    ckf_in.has_mu = cs.has_mu
    ckf_in.has_mu_lo = cs.has_mu
    ckf_in.has_mu_hi = cs.has_mu
    state = cs.state
    state_ckf.filter_step(ckf_par, cs.ckf, ckf_in, state)
    mu_in = cs.mu_in
    mu_in.t = state.t
    mu_in.vx = state.vx
    mu_in.yaw_rate = state.yaw_rate
    mu_in.low_speed = state.low_speed
    mu_in.recovering = state.recovering
    mu_in.ay = state.ay
    for i in range(4):
        mu_in.fx[i] = state.fx[i]
        mu_in.fx_std[i] = state.fx_std[i]
        mu_in.fz[i] = state.fz[i]
        mu_in.slip[i] = state.slip[i]
        mu_in.alpha[i] = state.alpha[i]
    for j in range(9):
        mu_in.cov[j] = state.cov[j]
    mu_in.has_cov = 1.0
    mu_in.has_yaw_rate = 1.0
    mu_in.has_ay = 1.0
    mu_in.has_fx_std = 1.0
    mu_in.has_low_speed = 1.0
    mu_in.has_recovering = 1.0
    mu = cs.mu_out
    mu_sp.friction_step(mu_par, cs.mu, mu_in, mu)
    for i in range(4):
        cs.last_mu[i] = mu.mu[i]
        cs.last_mu_lo[i] = mu.mu_lo[i]
        cs.last_mu_hi[i] = mu.mu_hi[i]
    cs.has_mu = 1.0
    estimate_row(state, mu, row)


@njit
def replay_records(rls_par, ckf_par, mu_par, cs, sensors, rows):
    """:func:`chain_step` over every sample of ``sensors`` (n,), the estimates into ``rows`` (n,)."""
    for k in range(sensors.shape[0]):
        chain_step(rls_par, ckf_par, mu_par, cs, sensors[k], rows[k])


@njit
def replay_records_given_mu(rls_par, ckf_par, mu_par, cs, sensors, rows, mu):
    """:func:`replay_records` with the state filter fed ``mu`` (n, 4) of the same sample instead of the
    friction stage's (an evaluation method: the true mu as feedback)."""
    for k in range(sensors.shape[0]):
        for i in range(4):
            cs.last_mu[i] = mu[k, i]
            cs.last_mu_lo[i] = mu[k, i]
            cs.last_mu_hi[i] = mu[k, i]
        cs.has_mu = 1.0
        chain_step(rls_par, ckf_par, mu_par, cs, sensors[k], rows[k])


class Estimator:
    """RLS -> state filter -> friction for one vehicle.

    Parameters
    ----------
    vehicle : VehicleConfig, optional
        The car; default: ``vehicle_file`` or the paper car.
    state_filter : str
        "asrckf" or "srckf".
    mu_method : str
        "sp" or "ss".
    vehicle_file : str or Path, optional
        A vehicle TOML; its [rls], [state_filter] and [friction] sections configure the stages.
    mu_feedback : str, optional
        Overrides the state filter's ``mu_feedback`` ("upper", "estimate" or "off").
    state_filter_overrides : mapping, optional
        Further ``StateFilterConfig`` fields to override (e.g. ``{"yaw_rate_offset_std": 0.0}``).
    rls_overrides : mapping, optional
        ``RLSConfig`` fields to override (e.g. ``{"brake_hold_speed": 0.0}``).
    """

    def __init__(self, vehicle: VehicleConfig | None = None, state_filter: str = "asrckf", mu_method: str = "sp",
                 vehicle_file: str | Path | None = None, mu_feedback: str | None = None,
                 state_filter_overrides: Mapping[str, object] | None = None,
                 rls_overrides: Mapping[str, object] | None = None):
        import dataclasses
        self.vehicle = vehicle or load_vehicle(vehicle_file)
        rls_cfg = load_stage_config(rls.RLSConfig, "rls", vehicle_file)
        if rls_overrides:
            rls_cfg = dataclasses.replace(rls_cfg, **rls_overrides)
        self.rls = rls.make_tire_force_estimator(self.vehicle, rls_cfg)
        ckf_cfg = load_stage_config(state_ckf.StateFilterConfig, "state_filter", vehicle_file)
        overrides = dict(state_filter_overrides or {})
        if mu_feedback is not None:
            overrides["mu_feedback"] = mu_feedback
        if overrides:
            ckf_cfg = dataclasses.replace(ckf_cfg, **overrides)
        self.ckf = state_ckf.make_state_filter(state_filter, self.vehicle, ckf_cfg)
        self.friction = mu_sp.make_friction_estimator(
            mu_method, self.vehicle, load_stage_config(mu_sp.FrictionConfig, "friction", vehicle_file))
        self.reset()

    def reset(self) -> None:
        """Back to the state before the first sample."""
        cs = new_record(CHAIN_STATE)
        cs[0]["rls"] = self.rls.initial_state()[0]
        cs[0]["ckf"] = self.ckf.initial_state()[0]
        cs[0]["mu"] = self.friction.initial_state()[0]
        self.state = cs

    def _args(self):
        return self.rls.params[0], self.ckf.params[0], self.friction.params[0], self.state[0]

    def step(self, sensors: Mapping[str, float]) -> dict:
        """One sample of sensor fields -> one row of estimates.

        Parameters
        ----------
        sensors : mapping
            The ``sensors`` fields (the log's measured columns).

        Returns
        -------
        dict
            The estimates.csv columns of this sample.
        """
        row = ESTIMATE_ROW.new()
        chain_step(*self._args(), SENSORS.pack(sensors)[0], row[0])
        return ESTIMATE_ROW.unpack(row)

    def self_checks(self) -> dict:
        """The state filter's self-checks of the vehicle file over the samples so far (see
        services/state_ckf/selfcheck.py)."""
        return self.ckf.self_checks(np.asarray(self.state)["ckf"])

    def replay(self, log: Mapping[str, np.ndarray], given_mu: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every sample of a log (columns), continuing from the current state.

        Parameters
        ----------
        log : mapping of str to (n,) arrays
            At least the measured columns.
        given_mu : (n, 4) array, optional
            Feed the state filter this mu per sample and wheel (fl, fr, rl, rr) instead of the friction
            stage's (e.g. the log's true mu, to see what perfect friction feedback would give).

        Returns
        -------
        dict of str to (n,) arrays
            The estimates.csv columns.
        """
        sensors = columns_to_records(SENSORS, log)
        rows = new_record(ESTIMATE_ROW.dtype, len(sensors))
        if given_mu is None:
            replay_records(*self._args(), sensors, rows)
        else:
            mu = np.ascontiguousarray(given_mu, dtype=float)
            if mu.shape != (len(sensors), 4):
                raise ValueError(f"given_mu must have shape ({len(sensors)}, 4), got {mu.shape}")
            replay_records_given_mu(*self._args(), sensors, rows, mu)
        return records_to_columns(ESTIMATE_ROW, rows)
