"""The three stage cores chained in one process, with the same mu feedback as the distributed pipeline:
the state filter at sample k uses the mu published for sample k-1 (none before the first)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from services.mu_sp.core import FrictionConfig, make_friction_estimator
from services.state_ckf.core import StateFilterConfig, make_state_filter
from services.tire_force_rls.core import RLSConfig, make_tire_force_estimator

from services.common.logformat import ESTIMATES
from services.common.params import WHEELS, VehicleConfig, load_stage_config, load_vehicle

MU_KEYS = tuple(f"mu_{w}" for w in WHEELS)


def estimate_row(state_out: Mapping, mu_out: Mapping) -> dict:
    """One row of estimates.csv from a state message and the mu message of the same sample."""
    row = {**state_out, **mu_out}
    return {c: float(row[c]) for c in ESTIMATES}


class Estimator:
    """RLS -> state filter -> friction, sample by sample (``step(sensors) -> estimate row``)."""

    def __init__(self, vehicle: VehicleConfig | None = None, state_filter: str = "asrckf", mu_method: str = "sp",
                 vehicle_file: str | Path | None = None, backend: str = "numpy"):
        self.vehicle = vehicle or load_vehicle(vehicle_file)
        self.rls = make_tire_force_estimator(self.vehicle, load_stage_config(RLSConfig, "rls", vehicle_file), backend)
        self.ckf = make_state_filter(state_filter, self.vehicle,
                                     load_stage_config(StateFilterConfig, "state_filter", vehicle_file), backend)
        self.friction = make_friction_estimator(mu_method, self.vehicle,
                                                load_stage_config(FrictionConfig, "friction", vehicle_file), backend)
        self.reset()

    def reset(self):
        self.rls_state = self.rls.initial_state()
        self.ckf_state = self.ckf.initial_state()
        self.mu_state = self.friction.initial_state()
        self.last_mu: dict | None = None

    def step(self, sensors: Mapping[str, float]) -> dict:
        self.rls_state, force = self.rls.step(self.rls_state, sensors)
        ckf_in = {**sensors, **force}
        if self.last_mu is not None:
            ckf_in.update({k: self.last_mu[k] for k in MU_KEYS})
        self.ckf_state, state = self.ckf.step(self.ckf_state, ckf_in)
        self.mu_state, mu = self.friction.step(self.mu_state, state)
        self.last_mu = mu
        return estimate_row(state, mu)
