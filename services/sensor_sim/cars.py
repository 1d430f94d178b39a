"""The simulated cars: plant data per car, and the estimator's vehicle file that goes with each.

A car file (``services/sensor_sim/cars/<name>.toml``) holds what the *plant* needs, layered over the
paper car (so the paper car's file is nearly empty)::

    name = "suv"
    description = "..."
    estimator_vehicle = "suv.toml"   # the estimator's vehicle file: a bare name is in
                                     # services/common/vehicles/, a path is relative to the car file
    torque_scale = 3.3               # factor on every scenario torque (see below)
    [vehicle]                        # the car's data sheet (VehicleParams keys): the plant's truth
    [tire]                           # the PLANT tire's coefficients (TireParams keys a, b, nominal_load),
                                     # not the estimator's: the estimator's [tire] is fitted (vdse fit-tire)
    [plant]                          # PlantParams (suspension, relaxation lengths, actuator lag, drag)
    [plant_tire]                     # PlantTireParams (load sensitivity, combined-slip weighting)

**Torque scale.** Scenario files state torques for the paper car (812 kg, R = 0.29 m): the torque
overrides, the driver's per-wheel limits and the ABS/TCS torque rates. On another car they are multiplied
by its ``torque_scale`` (about m R / (812 kg x 0.29 m)), so one scenario file asks each car for about the
same accelerations. The driver's speed controller needs no scaling (it computes torques from the car's
own mass and wheel radius). The scenario's own [plant] / [plant_tire] / [driver] keys go on top of the
car's values. The paper car (``torque_scale = 1``) leaves a scenario exactly as it is.

:func:`list_cars` gives the shipped cars, :func:`load_car` one by name or path, :func:`apply_car` a
scenario made for a car.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from services.common.params import (ConfigError, TireParams, VehicleParams, build_section, load_vehicle,
                                    read_toml)

from .plant import PlantParams
from .scenario import Scenario
from .tire import PlantTireParams

DEFAULT_CAR = "paper_car"
_TOP = {"name", "description", "estimator_vehicle", "torque_scale", "vehicle", "tire", "plant", "plant_tire"}


@dataclass(frozen=True)
class Car:
    """A simulated car: the plant's vehicle data, plant tire and plant parameters."""

    name: str
    description: str
    vehicle: VehicleParams
    tire: TireParams                  # the plant tire's coefficients (Table-1 form)
    plant: PlantParams = field(default_factory=PlantParams)
    plant_tire: PlantTireParams = field(default_factory=PlantTireParams)
    torque_scale: float = 1.0
    estimator_vehicle: str = ""       # path of the estimator's vehicle file
    source: str = "<built-in>"

    @property
    def estimator_vehicle_file(self) -> Path:
        """The estimator's vehicle file for this car (``vdse replay --vehicle``); ConfigError if missing."""
        p = Path(self.estimator_vehicle)
        if not p.is_file():
            raise ConfigError(f"{self.source}: the estimator's vehicle file for car '{self.name}' is missing: {p}")
        return p


def car_dir() -> Path:
    return Path(str(resources.files("services.sensor_sim") / "cars"))


def _estimator_dir() -> Path:
    return Path(str(resources.files("services.common") / "vehicles"))


def read_car(path: str | Path) -> Car:
    """Parse and validate a car file; every problem raises ConfigError naming the file and the key."""
    p = Path(path)
    data = read_toml(p)
    src = str(p)
    for k in data:
        if k not in _TOP:
            raise ConfigError(f"{src}: unknown key '{k}' (known: {', '.join(sorted(_TOP))})")
    for req in ("name", "estimator_vehicle"):
        if req not in data:
            raise ConfigError(f"{src}: missing required key '{req}'")
    name = data["name"]
    if not isinstance(name, str) or not name or any(c.isspace() for c in name):
        raise ConfigError(f"{src}: key 'name' must be a non-empty word without spaces, got {name!r}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError(f"{src}: key 'description' must be a string")
    scale = data.get("torque_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0.05 <= float(scale) <= 50.0:
        raise ConfigError(f"{src}: key 'torque_scale' must be a number in [0.05, 50], got {scale!r}")
    ev = data["estimator_vehicle"]
    if not isinstance(ev, str) or not ev:
        raise ConfigError(f"{src}: key 'estimator_vehicle' must be a file name or path")
    # a bare file name is in services/common/vehicles/, a path is relative to the car file
    found = (_estimator_dir() / ev) if "/" not in ev else (p.parent / ev)   # checked when used
    base = load_vehicle()                         # the paper car: the base every car file is layered on
    veh = build_section(VehicleParams, data.get("vehicle", {}), "vehicle", src, base.vehicle)
    tire = build_section(TireParams, data.get("tire", {}), "tire", src, base.tire)
    plant = build_section(PlantParams, data.get("plant", {}), "plant", src)
    ptire = build_section(PlantTireParams, data.get("plant_tire", {}), "plant_tire", src)
    return Car(name, desc, veh, tire, plant, ptire, float(scale), str(found), src)


def list_cars() -> list[Car]:
    """The shipped cars, the paper car first."""
    cars = [read_car(p) for p in sorted(car_dir().glob("*.toml"))]
    return sorted(cars, key=lambda c: (c.name != DEFAULT_CAR, c.name))


def load_car(name_or_path=None) -> Car:
    """A shipped car by name (None: the paper car), a car file by path, or a :class:`Car` as is."""
    if isinstance(name_or_path, Car):
        return name_or_path
    s = DEFAULT_CAR if name_or_path is None else str(name_or_path)
    p = Path(s)
    if p.suffix == ".toml" or "/" in s:
        return read_car(p)
    cand = car_dir() / f"{s}.toml"
    if cand.exists():
        return read_car(cand)
    names = ", ".join(c.stem for c in sorted(car_dir().glob("*.toml")))
    raise ConfigError(f"{s}: no such car file or shipped car (shipped: {names})")


def apply_car(sc: Scenario, car: Car) -> Scenario:
    """``sc`` for ``car``: plant / plant-tire parameters over the car's, torques times its torque_scale.

    Returns ``sc`` itself for the paper car (unchanged, bit for bit). A scenario is made for one car
    only (applying a second car raises ConfigError).
    """
    if sc.car == car.name:
        return sc
    if sc.car != DEFAULT_CAR:
        raise ConfigError(f"scenario {sc.name} is already made for car {sc.car}; load it again for {car.name}")
    if car.name == DEFAULT_CAR:
        return sc
    k = car.torque_scale
    tables = dict(sc.tables)
    plant = build_section(PlantParams, tables.get("plant", {}), "plant", sc.source, car.plant)
    ptire = build_section(PlantTireParams, tables.get("plant_tire", {}), "plant_tire", sc.source, car.plant_tire)
    drv = dataclasses.replace(sc.driver, max_drive_torque=sc.driver.max_drive_torque * k,
                              max_brake_torque=sc.driver.max_brake_torque * k)
    ovs = tuple(dataclasses.replace(o, torque=tuple(t * k for t in o.torque)) for o in sc.overrides)
    return dataclasses.replace(sc, plant=plant, plant_tire=ptire, driver=drv, overrides=ovs, car=car.name)
