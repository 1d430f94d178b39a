"""Core API of the sensor simulator (used by the CLI, the Zenoh service and the evaluation).

* :func:`load_scenario` (shipped name or file path) -> :class:`~services.sensor_sim.scenario.Scenario`
* :func:`list_scenarios` -> the shipped scenarios (``.name``, ``.set``, ``.description``, ``.duration``)
* :func:`simulate` -> ``dict[str, np.ndarray]`` with every column of ``MEASURED`` and ``TRUTH`` plus ``seq``
* :func:`run_plant` -> :class:`SimResult` with the log *and* plant internals (actual torque, applied
  torque, rolling resistance, aero force, pose, roll/pitch) for invariant checks.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from services.common.logformat import MEASURED, TRUTH
from services.common.vehicle import slip_angle_of, slip_ratio_of
from services.common.params import WHEELS, ConfigError, VehicleConfig, VehicleParams, load_vehicle

from .driver import Driver, ReferencePath
from .plant import ODO, OMEGA, TORQUE, Plant
from .scenario import Scenario, read_scenario
from .sensors import SensorParams, measure
from .tire import PlantTire


def scenario_dir() -> Path:
    return Path(str(resources.files("services.sensor_sim") / "scenarios"))


def list_scenarios() -> list[Scenario]:
    """All shipped scenarios, sorted by (set, name)."""
    out = [read_scenario(p) for p in sorted(scenario_dir().glob("*.toml"))]
    return sorted(out, key=lambda s: (s.set, s.name))


def load_scenario(name_or_path) -> Scenario:
    """A shipped scenario by name, or a scenario file by path. Raises ConfigError if neither."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    s = str(name_or_path)
    p = Path(s)
    if p.suffix == ".toml" or p.exists() or "/" in s:
        return read_scenario(p)
    cand = scenario_dir() / f"{s}.toml"
    if cand.exists():
        return read_scenario(cand)
    names = ", ".join(sc.stem for sc in sorted(scenario_dir().glob("*.toml")))
    raise ConfigError(f"{s}: no such scenario file or shipped scenario (shipped: {names})")


def _vehicle_config(vehicle) -> VehicleConfig:
    if vehicle is None:
        return load_vehicle()
    if isinstance(vehicle, VehicleConfig):
        return vehicle
    if isinstance(vehicle, VehicleParams):
        return VehicleConfig(vehicle=vehicle, tire=load_vehicle().tire)
    return load_vehicle(vehicle)


@dataclass
class SimResult:
    log: dict[str, np.ndarray]          # MEASURED + TRUTH (+ seq)
    internals: dict[str, np.ndarray]    # plant internals at the same instants
    scenario: Scenario
    config: VehicleConfig


def run_plant(scenario, rate_hz: float = 100.0, seed: int = 0, clean_sensors: bool = False, vehicle=None,
              substep_hz: float | None = None, sensors: SensorParams | None = None) -> SimResult:
    """Simulate ``scenario``; output every 1/rate_hz s from t = 0, plant sub-stepped at >= substep_hz."""
    sc = load_scenario(scenario)
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 1.0 <= rate_hz <= 10000.0):
        raise ConfigError(f"rate {rate_hz!r} Hz is out of range [1, 10000]")
    cfg = _vehicle_config(vehicle)
    veh = cfg.vehicle
    pp = sc.plant
    tire = PlantTire(cfg.tire, sc.plant_tire)
    plant = Plant(veh, tire, pp)
    path = ReferencePath(sc.path)
    driver = Driver(sc, veh, pp, path)
    dt = 1.0 / rate_hz
    # sub-step: the requested rate, refined if the friction-brake stiction term would make RK4 unstable
    # (its eigenvalue is T_brake / (I_w omega_b); keep |lambda h| <= 2, RK4's real-axis limit is 2.78)
    t_brake = max([sc.driver.max_brake_torque] + [abs(min(0.0, *o.torque)) for o in sc.overrides])
    h_max = min(1.0 / (substep_hz or pp.substep_hz), 2.0 * veh.wheel_inertia * pp.brake_omega / max(t_brake, 1e-9))
    nsub = max(1, int(math.ceil(dt / h_max - 1e-9)))
    h = dt / nsub
    n = int(math.floor(sc.duration * rate_hz + 1e-9)) + 1
    v0 = sc.initial_speed
    tq0 = np.full(4, driver._resistance(v0) * veh.wheel_radius / 4.0) if v0 > 0.5 else np.zeros(4)
    ov0, w0 = sc.override_torque(0.0)
    if ov0 is not None:
        tq0 = (1.0 - w0) * tq0 + w0 * ov0
    x = plant.initial_state(v0, tq0)
    hint = np.zeros(4, dtype=int)

    rec = {k: np.empty(n) for k in ("vx", "vy", "r", "steer", "ax", "ay", "X", "Y", "psi", "phi", "theta", "odo")}
    rec4 = {k: np.empty((n, 4)) for k in ("omega", "torque", "tcmd", "fx", "fy", "fz", "slip", "alpha", "mu",
                                          "t_applied", "frr", "omega_dot", "s", "d")}
    R = veh.wheel_radius

    road = sc.road
    edges = road._edges.tolist()
    left, right, split = road._left.tolist(), road._right.tolist(), road.split_offset
    xi, yi = plant._xi, plant._yi
    frame = [None]

    def reproject(x):
        """Full projection of the four patches on the path (at each output instant)."""
        nonlocal hint
        wx, wy = plant.wheel_positions(x)
        s, d, hint = path.project(wx, wy, hint)
        frame[0] = [(float(path.x[i]), float(path.y[i]), math.cos(path.heading[i]), math.sin(path.heading[i]),
                     float(path.s[i])) for i in hint.tolist()]

    def road_mu(x):
        """mu under each patch; between output instants (s, d) come from the local path tangent at the last
        projection (error O(ds^2 kappa) < 1 mm for the shipped paths)."""
        X, Y, psi = float(x[0]), float(x[1]), float(x[2])
        cp, sp = math.cos(psi), math.sin(psi)
        mus, ss, ds = [], [], []
        for i in range(4):
            px = X + cp * xi[i] - sp * yi[i]
            py = Y + sp * xi[i] + cp * yi[i]
            x0, y0, c, s_, s0 = frame[0][i]
            ex, ey = px - x0, py - y0
            sw = s0 + c * ex + s_ * ey
            dw = -s_ * ex + c * ey
            k = bisect_right(edges, sw)
            mus.append(left[k] if dw > split else right[k])
            ss.append(sw); ds.append(dw)
        return np.array(mus), ss, ds

    reproject(x)
    mu, s_w, d_w = road_mu(x)
    tcmd = np.zeros(4)
    for k in range(n):
        t = k * dt
        # driver (zero-order hold over the output interval)
        swa = driver.steering_wheel(t, x[0], x[1], x[2], x[3], dt)
        delta = swa / veh.steering_ratio
        tcmd = driver.torques(t, x[3], x[ODO], dt, slip=rec4["slip"][k - 1] if k else None)
        plant.set_steer(delta)
        # truth at this instant
        aux = {}
        plant.deriv(x, tcmd, mu, out=aux)
        if k == 0:
            plant.ax_hold, plant.ay_hold = aux["ax"], aux["ay"]
        rec["vx"][k], rec["vy"][k], rec["r"][k] = x[3], x[4], x[5]
        rec["X"][k], rec["Y"][k], rec["psi"][k] = x[0], x[1], x[2]
        rec["phi"][k], rec["theta"][k], rec["odo"][k] = x[6], x[8], x[ODO]
        rec["steer"][k] = delta
        rec["ax"][k], rec["ay"][k] = aux["ax"], aux["ay"]
        om = x[OMEGA]
        rec4["omega"][k] = om
        rec4["torque"][k] = x[TORQUE]
        rec4["tcmd"][k] = tcmd
        rec4["fx"][k], rec4["fy"][k], rec4["fz"][k] = aux["fx"], aux["fy"], aux["fz"]
        vxw, vyw = aux["vxw"], aux["vyw"]
        rec4["slip"][k] = slip_ratio_of(om, vxw, R)       # project convention (services/common/vehicle.py)
        rec4["alpha"][k] = slip_angle_of(vxw, vyw)
        rec4["mu"][k] = mu
        rec4["t_applied"][k] = aux["t_applied"]
        rec4["frr"][k] = aux["frr"]
        rec4["omega_dot"][k] = aux["omega_dot"]
        rec4["s"][k], rec4["d"][k] = s_w, d_w
        if k == n - 1:
            break
        for j in range(nsub):
            x = plant.step(x, tcmd, mu, h)
            if j == nsub - 1 or j % 10 == 9:      # exact projection at each output and every 10 sub-steps
                reproject(x)
            mu, s_w, d_w = road_mu(x)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"plant state not finite at t = {t + dt:.3f} s in scenario {sc.name}")

    t = np.arange(n) * dt
    truth_meas = {"steer": rec["steer"], "ax": rec["ax"], "ay": rec["ay"], "yaw_rate": rec["r"]}
    for i, w in enumerate(WHEELS):
        truth_meas[f"omega_{w}"] = rec4["omega"][:, i]
        truth_meas[f"torque_{w}"] = rec4["torque"][:, i]
    meas = measure(truth_meas, veh.steering_ratio, seed=seed, clean=clean_sensors, params=sensors)
    log: dict[str, np.ndarray] = {"t": t}
    log.update(meas)
    log["true_vx"] = rec["vx"].copy()
    log["true_vy"] = rec["vy"].copy()
    log["true_yaw_rate"] = rec["r"].copy()
    log["true_beta"] = np.arctan2(rec["vy"], np.maximum(np.abs(rec["vx"]), 1e-3))
    for name, key in (("true_fx", "fx"), ("true_fy", "fy"), ("true_fz", "fz"), ("true_slip", "slip"),
                      ("true_alpha", "alpha"), ("true_mu", "mu")):
        for i, w in enumerate(WHEELS):
            log[f"{name}_{w}"] = rec4[key][:, i].copy()
    log["seq"] = np.arange(n, dtype=float)
    internals = dict(rec)
    internals.update(rec4)
    internals["dt"] = np.array(dt)
    internals["substep"] = np.array(h)
    missing = [c for c in (*MEASURED, *TRUTH) if c not in log]
    assert not missing, missing
    return SimResult(log, internals, sc, cfg)


def simulate(scenario, rate_hz: float = 100.0, seed: int = 0, clean_sensors: bool = False,
             vehicle=None) -> dict[str, np.ndarray]:
    """Simulate a scenario (name, path or Scenario): every MEASURED and TRUTH column plus ``seq``.

    Time starts at 0 with uniform dt = 1/rate_hz. ``vehicle``: None (paper car), a VehicleConfig,
    VehicleParams or a vehicle TOML path. ``seed`` drives the sensor noise only (the plant is
    deterministic); ``clean_sensors`` gives measured = truth.
    """
    return run_plant(scenario, rate_hz, seed, clean_sensors, vehicle).log
