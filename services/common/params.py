"""Vehicle and tire parameters as typed config objects, loaded from TOML.

The shipped default (``services/common/vehicles/paper_car.toml``) is the car of Chen et al. 2022, Tables 1 and 3.
Values the paper does not give are documented in that file and in ``docs/decisions.md``.

A ``--vehicle FILE`` may override any subset of keys; a wrong, missing or out-of-range key raises
:class:`ConfigError` naming the key and the file.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

GRAVITY = 9.81
#: The standard normal's 95 % quantile: a 90 % interval is +-Z90 sigma (the friction interval's).
Z90 = 1.6448536269514722

#: The log/wire name of each wheel, in the order used by every array in the project.
WHEELS = ("fl", "fr", "rl", "rr")


class ConfigError(ValueError):
    """A configuration file has a wrong, missing or out-of-range key."""


def _rng(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> dict:
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


@dataclass(frozen=True)
class VehicleParams:
    """Body and wheel parameters (Table 3; track, steering ratio: see docs/decisions.md)."""

    mass: float = field(default=812.0, metadata=_rng(1.0, 1e5, lo_open=True))            # m [kg]
    wheel_mass: float = field(default=20.0, metadata=_rng(0.0, 1e3))                      # m_w [kg]
    lf: float = field(default=1.1, metadata=_rng(0.0, 10.0, lo_open=True))                # [m]
    lr: float = field(default=1.25, metadata=_rng(0.0, 10.0, lo_open=True))               # [m]
    track: float = field(default=1.4, metadata=_rng(0.0, 5.0, lo_open=True))              # B_w [m]
    yaw_inertia: float = field(default=808.0, metadata=_rng(0.0, 1e6, lo_open=True))      # I_z [kg m^2]
    wheel_inertia: float = field(default=0.5, metadata=_rng(0.0, 100.0, lo_open=True))    # I_w [kg m^2]
    cg_height: float = field(default=0.27, metadata=_rng(0.0, 3.0))                       # h [m]
    wheel_radius: float = field(default=0.29, metadata=_rng(0.0, 2.0, lo_open=True))      # R_w [m]
    steering_ratio: float = field(default=16.0, metadata=_rng(1.0, 50.0))                 # [-]
    rolling_resistance: float = field(default=0.02, metadata=_rng(0.0, 0.2))              # f_roll [-]
    drag_area: float = field(default=0.6, metadata=_rng(0.0, 10.0))                      # C_d A [m^2]
    air_density: float = field(default=1.2, metadata=_rng(0.0, 2.0))                     # rho [kg/m^3]

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr


@dataclass(frozen=True)
class TireParams:
    """Magic Formula coefficients (Table 1) and the peak-slip constants theta_X, theta_Y (Eq. 38).

    ``a`` are the longitudinal a0..a8, ``b`` the lateral b0..b6, both for F_z in kN and forces in N.
    ``nominal_load`` [N] is where the longitudinal shape factors B, C, E are evaluated (Table 1 is not
    usable literally across the load range; see :mod:`services.common.tire`).
    """

    a: tuple[float, ...] = (1.706, -18.452, 1011.2, 2786.0, 61795.0, -0.436, -6.49, 12.58, 1.73)
    b: tuple[float, ...] = (1.3937, -2.6758, 987.45, 71717.0, 9.157, -0.702, 0.894)
    nominal_load: float = field(default=2000.0, metadata=_rng(100.0, 1e5))
    theta_x: float = field(default=0.14, metadata=_rng(0.0, 1.0, lo_open=True))
    theta_y: float = field(default=0.183, metadata=_rng(0.0, 1.5, lo_open=True))
    relaxation_length: float = field(default=0.45, metadata=_rng(0.0, 5.0))   # sigma_alpha [m] (0: no relaxation)


@dataclass(frozen=True)
class VehicleConfig:
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    tire: TireParams = field(default_factory=TireParams)
    source: str = "<default>"


def _check_value(section: str, name: str, value: Any, meta: dict, path: str) -> float:
    key = f"{section}.{name}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: key '{key}' must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{path}: key '{key}' must be finite, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (v < lo or (meta.get("lo_open") and v == lo)):
        raise ConfigError(f"{path}: key '{key}' = {v} is out of range (must be {'>' if meta.get('lo_open') else '>='} {lo})")
    if hi is not None and v > hi:
        raise ConfigError(f"{path}: key '{key}' = {v} is out of range (must be <= {hi})")
    return v


def build_section(cls, table: dict, section: str, path: str, base=None):
    """Build dataclass ``cls`` from a TOML table, validating every key (shared by all stage configs)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: '{section}' must be a table")
    base = base if base is not None else cls()
    known = {f.name: f for f in fields(cls)}
    out = {}
    for name, value in table.items():
        if name not in known:
            raise ConfigError(f"{path}: unknown key '{section}.{name}' (known: {', '.join(sorted(known))})")
        f = known[name]
        default = getattr(base, name)
        if isinstance(default, tuple):
            if not isinstance(value, list) or len(value) != len(default):
                raise ConfigError(f"{path}: key '{section}.{name}' must be a list of {len(default)} numbers")
            out[name] = tuple(_check_value(section, f"{name}[{i}]", v, {}, path) for i, v in enumerate(value))
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{path}: key '{section}.{name}' must be true or false, got {value!r}")
            out[name] = value
        elif isinstance(default, str):
            choices = f.metadata.get("choices")
            if not isinstance(value, str) or (choices and value not in choices):
                raise ConfigError(f"{path}: key '{section}.{name}' must be one of {choices}, got {value!r}")
            out[name] = value
        else:
            out[name] = _check_value(section, name, value, f.metadata, path)
    return dataclasses.replace(base, **out)


def read_toml(path: str | Path) -> dict:
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None


def default_vehicle_path() -> Path:
    return Path(str(resources.files("services.common") / "vehicles" / "paper_car.toml"))


def load_vehicle(path: str | Path | None = None) -> VehicleConfig:
    """Load the shipped paper car, then apply ``path`` (any subset of keys) on top of it."""
    cfg = _load_one(default_vehicle_path(), VehicleConfig())
    if path is not None:
        cfg = _load_one(Path(path), cfg)
    return cfg


#: Sections a vehicle file may hold besides [vehicle] and [tire]: the stage configs, read by each stage.
STAGE_SECTIONS = ("rls", "state_filter", "friction")


def _load_one(path: Path, base: VehicleConfig) -> VehicleConfig:
    data = read_toml(path)
    for k in data:
        if k not in ("vehicle", "tire") + STAGE_SECTIONS:
            raise ConfigError(f"{path}: unknown section '[{k}]' (known: vehicle, tire, {', '.join(STAGE_SECTIONS)})")
    veh = build_section(VehicleParams, data.get("vehicle", {}), "vehicle", str(path), base.vehicle)
    tire = build_section(TireParams, data.get("tire", {}), "tire", str(path), base.tire)
    return VehicleConfig(vehicle=veh, tire=tire, source=str(path))


def load_stage_config(cls, section: str, path: str | Path | None):
    """Stage config ``cls`` from section ``[section]`` of a vehicle file (defaults where absent)."""
    cfg = cls()
    if path is not None:
        data = read_toml(path)
        if section in data:
            cfg = build_section(cls, data[section], section, str(path), cfg)
    return cfg
