"""Core API of the sensor simulator (used by the CLI, the Zenoh service and the evaluation).

* :func:`load_scenario` (shipped name or file path) -> :class:`~services.sensor_sim.scenario.Scenario`
* :func:`list_scenarios` -> the shipped scenarios (``.name``, ``.set``, ``.description``, ``.duration``)
* :func:`simulate` -> ``dict[str, np.ndarray]`` with every column of ``MEASURED`` and ``TRUTH`` plus ``seq``
* :func:`run_plant` -> :class:`SimResult` with the log *and* plant internals (actual torque, applied
  torque, rolling resistance, aero force, pose, roll/pitch) for invariant checks.
* :func:`list_cars` -> the shipped cars (``.name``, ``.description``, ``.estimator_vehicle_file``: the
  estimator's vehicle file for that car); ``car=`` of :func:`simulate` / :func:`run_plant` picks one.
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

from .cars import DEFAULT_CAR, Car, apply_car, list_cars, load_car  # noqa: F401  (list_cars: public API)
from .driver import Driver, ReferencePath
from .ecu import Ecu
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
    scenario: Scenario                  # as simulated (made for the car: torques scaled)
    config: VehicleConfig               # the plant's vehicle data and plant-tire coefficients
    car: Car | None = None


def _plant_car(car, vehicle) -> tuple[Car, VehicleConfig]:
    """The car and the plant's VehicleConfig. ``vehicle`` (legacy) replaces the paper car's vehicle data and
    plant-tire coefficients by a vehicle file's; it cannot be combined with another car."""
    c = load_car(car)
    if vehicle is not None:
        if c.name != DEFAULT_CAR:
            raise ConfigError(f"give either a car ({c.name}) or a vehicle file for the plant, not both")
        return c, _vehicle_config(vehicle)
    return c, VehicleConfig(vehicle=c.vehicle, tire=c.tire, source=c.source)


#: The finest plant sub-step that keeps the ECU at its own period: 1/20 of it (beyond, at a log rate whose period
#: and the ECU's share no such sub-step, the ECU runs at every sub-step, up to its period).
ECU_SUBSTEPS_MAX = 20


def ecu_substeps(dt: float, nsub: int, period: float) -> tuple[int, int]:
    """Plant sub-steps per output interval dt, and sub-steps per ECU period, such that the ECU runs at its own
    period whatever the log's rate: the fewest sub-steps (at least ``nsub``) of which both dt and the period
    are whole multiples (300 Hz and a 1 ms ECU: 10 sub-steps of 1/3 ms, the ECU every 3).

    Parameters
    ----------
    dt : float
        The log's sample period [s].
    nsub : int
        The least number of sub-steps (the plant's and the ECU's step limits).
    period : float
        The ECU's control period [s].

    Returns
    -------
    (int, int)
        Sub-steps per output and per ECU period; (nsub, 1) where no sub-step of at least
        period / :data:`ECU_SUBSTEPS_MAX` fits both (the ECU then runs at every sub-step).
    """
    for m in range(nsub, max(nsub, int(math.ceil(ECU_SUBSTEPS_MAX * dt / period))) + 1):
        every = period * m / dt
        if abs(every - round(every)) < 1e-6 * every and round(every) >= 1:
            return m, int(round(every))
    return nsub, 1


def run_plant(scenario, rate_hz: float = 100.0, seed: int = 0, clean_sensors: bool = False, vehicle=None,
              substep_hz: float | None = None, sensors: SensorParams | None = None, car=None) -> SimResult:
    """Simulate ``scenario``; output every 1/rate_hz s from t = 0, plant sub-stepped at >= substep_hz.

    Parameters
    ----------
    scenario : str, Path or Scenario
        Shipped scenario name, scenario file, or a parsed Scenario.
    rate_hz : float
        Log rate [Hz], in [1, 10000].
    seed : int
        Sensor-noise seed (the plant does not depend on it).
    clean_sensors : bool
        Measured = truth.
    vehicle : None, str, Path, VehicleConfig or VehicleParams
        Legacy: the paper car with the vehicle data (and plant-tire coefficients) of this file.
    substep_hz : float, optional
        Minimum plant sub-step rate [Hz] (default: the scenario's ``plant.substep_hz``).
    sensors : SensorParams, optional
        Sensor models (default: :class:`SensorParams`).
    car : None, str, Path or Car
        The simulated car (default: the paper car), see :mod:`services.sensor_sim.cars`.

    Returns
    -------
    SimResult
        The log and the plant internals (plus, with an ECU, ``ecu_vref``, ``abs_phase``, ``tcs_active``,
        ``abs_cycles`` and the driver's ``demand``).
    """
    sc = load_scenario(scenario)
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 1.0 <= rate_hz <= 10000.0):
        raise ConfigError(f"rate {rate_hz!r} Hz is out of range [1, 10000]")
    the_car, cfg = _plant_car(car, vehicle)
    sc = apply_car(sc, the_car)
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
    use_ecu = sc.has_ecu
    if use_ecu:                       # the ECU runs at its own period: sub-steps of at most that
        h_max = min(h_max, sc.ecu.period)
    nsub = max(1, int(math.ceil(dt / h_max - 1e-9)))
    ecu_every = 1
    if use_ecu:
        nsub, ecu_every = ecu_substeps(dt, nsub, sc.ecu.period)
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
    ecu = None
    if use_ecu:
        ecu = Ecu(sc.ecu, sc.abs, sc.tcs, veh.wheel_radius, the_car.torque_scale, x[OMEGA])
        rec_ecu = {"ecu_vref": np.empty(n), "demand": np.empty((n, 4)), "abs_phase": np.empty((n, 4)),
                   "tcs_active": np.empty((n, 4)), "ecu_slip": np.empty((n, 4)),
                   "torque_command": np.empty((n, 4)), "ecu_wheel_accel": np.empty((n, 4))}
        report_command = sc.ecu.torque_report == "command"
        legacy_tcs = sc.tcs is None           # the driver's limiter applies only without a [tcs] section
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
    demand = np.zeros(4)
    delta = 0.0
    t_drv = 1.0 / sc.driver.control_rate     # the driver's commands: at its own rate, held in between
    next_drv = 0                             # the index of its next update

    def control(t, i, slip):
        """The controllers before plant sub-step i (time t), each on its own tick: the driver at the first
        output or sub-step at or after its tick, the ECU at every ``ecu_every``-th sub-step."""
        nonlocal delta, demand, tcmd, next_drv
        if t >= next_drv * t_drv - 1e-9:
            delta = driver.steering_wheel(t, x[0], x[1], x[2], x[3], t_drv) / veh.steering_ratio
            if ecu is None:
                tcmd = driver.torques(t, x[3], x[ODO], t_drv, slip=slip)
            else:
                demand = driver.torques(t, x[3], x[ODO], t_drv, slip=slip if legacy_tcs else None)
            plant.set_steer(delta)
            next_drv = int(math.floor(t / t_drv + 1e-9)) + 1
        if ecu is not None and i % ecu_every == 0:
            tcmd = ecu.step(x[OMEGA], plant.ax_hold, demand, h * ecu_every)

    for k in range(n):
        t = k * dt
        control(t, k * nsub, rec4["slip"][k - 1] if k else None)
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
        if ecu is not None:
            rec_ecu["torque_command"][k] = tcmd
            rec_ecu["ecu_vref"][k] = ecu.v_ref
            rec_ecu["demand"][k] = demand
            rec_ecu["abs_phase"][k] = ecu.phase
            rec_ecu["tcs_active"][k] = ecu.tcs_active
            rec_ecu["ecu_slip"][k] = ecu.slip
            rec_ecu["ecu_wheel_accel"][k] = ecu.aw
        if k == n - 1:
            break
        for j in range(nsub):
            if j > 0:
                control(t + j * h, k * nsub + j, rec4["slip"][k])
            x = plant.step(x, tcmd, mu, h)
            if j == nsub - 1 or j % 10 == 9:      # exact projection at each output and every 10 sub-steps
                reproject(x)
            mu, s_w, d_w = road_mu(x)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"plant state not finite at t = {t + dt:.3f} s in scenario {sc.name}")

    t = np.arange(n) * dt
    truth_meas = {"steer": rec["steer"], "ax": rec["ax"], "ay": rec["ay"], "yaw_rate": rec["r"]}
    # the bus's torque: the actuator's actual torque, or with an ECU (torque_report = "command") its command
    tq_log = rec_ecu["torque_command"] if ecu is not None and report_command else rec4["torque"]
    for i, w in enumerate(WHEELS):
        truth_meas[f"omega_{w}"] = rec4["omega"][:, i]
        truth_meas[f"torque_{w}"] = tq_log[:, i]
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
    if ecu is not None:
        internals.update(rec_ecu)
        internals["abs_cycles"] = np.array(ecu.cycles)
    missing = [c for c in (*MEASURED, *TRUTH) if c not in log]
    assert not missing, missing
    return SimResult(log, internals, sc, cfg, the_car)


def simulate(scenario, rate_hz: float = 100.0, seed: int = 0, clean_sensors: bool = False,
             vehicle=None, car=None) -> dict[str, np.ndarray]:
    """Simulate a scenario (name, path or Scenario): every MEASURED and TRUTH column plus ``seq``.

    Parameters
    ----------
    scenario : str, Path or Scenario
        Shipped scenario name, scenario file or parsed Scenario.
    rate_hz : float
        Log rate [Hz]; time starts at 0 with uniform dt = 1/rate_hz.
    seed : int
        Drives the sensor noise only (the plant is deterministic).
    clean_sensors : bool
        Measured = truth.
    vehicle : None, str, Path, VehicleConfig or VehicleParams
        Legacy: the paper car with this vehicle data (and plant-tire coefficients).
    car : None, str, Path or Car
        The simulated car: a shipped name (``list_cars()``: "paper_car", "suv"), a car file or a Car.
        The estimator's vehicle file for it is ``load_car(car).estimator_vehicle_file``.

    Returns
    -------
    dict[str, np.ndarray]
        Every column of MEASURED and TRUTH, plus ``seq``.
    """
    return run_plant(scenario, rate_hz, seed, clean_sensors, vehicle, car=car).log
