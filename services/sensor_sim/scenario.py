"""Scenario files (TOML): road friction map, path, speed / torque / steering profiles, driver settings.

Format (all SI unless the key says otherwise; see docs/sensor_sim.md for a full example)::

    name = "serpentine"            # must match the file stem for shipped scenarios
    description = "..."
    set = "evaluation"             # or "calibration"
    duration = 30.0                # [s], 0 < duration <= 600

    [initial]
    speed_kmh = 35.0               # initial forward speed

    [road]
    mu = 0.85                      # friction everywhere no section covers
    split_offset = 0.0             # lateral offset [m, + left] of the left/right split from the path line
    [[road.section]]               # non-overlapping, by distance s along the path [m]
    start = 0.0
    end = 50.0
    left = 0.2                     # mu for contact patches left of the split line
    right = 0.85

    [path]                         # optional: absent = straight reference line along world +X
    [[path.segment]]
    kind = "straight"              # straight | clothoid | arc
    length = 60.0
    [[path.segment]]
    kind = "clothoid"              # curvature ramps linearly from the previous value to `curvature`
    length = 25.0
    curvature = 0.02               # [1/m], + turns left

    [speed]                        # target speed for the driver's PI speed control
    by = "time"                    # or "distance" (odometer)
    points = [[0, 40], [10, 55]]   # [[t or s, km/h], ...] piecewise linear, held beyond the ends

    [[torque_override]]            # replaces the speed controller: per-wheel torque [N m] fl, fr, rl, rr
    start = 8.0                    # [s]
    end = 10.0
    torque = [-400, -400, -250, -250]
    ramp = 0.2                     # [s] linear blend in and out

    [steering]
    mode = "path"                  # path (pure pursuit) | sine | points | none
    # sine:   amplitude_deg (steering wheel), period, start, cycles (0 = until the end)
    # points: points = [[t, steering-wheel deg], ...]

    [driver]                       # optional overrides of DriverParams (services/sensor_sim/driver.py)
    [plant]                        # optional overrides of PlantParams (services/sensor_sim/plant.py)
    [plant_tire]                   # optional overrides of PlantTireParams (services/sensor_sim/tire.py)

    [abs]                          # optional: the ECU's ABS (AbsParams, services/sensor_sim/ecu.py); present = on
    enabled = true                 #   unless enabled = false
    [tcs]                          # optional: the ECU's traction control (TcsParams); present = on unless
                                   #   enabled = false; replaces the driver's legacy limiter (driver.tcs_slip)
    [ecu]                          # optional: control period, speed reference, torque report (EcuParams)

Torques (``torque_override``, ``driver.max_*_torque``) and the ABS/TCS torque rates are stated for the
paper car; another car scales them by its ``torque_scale`` (:mod:`services.sensor_sim.cars`).

Every problem raises :class:`services.common.params.ConfigError` naming the file and the key.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.common.params import ConfigError, build_section, read_toml

from .driver import DriverParams
from .ecu import AbsParams, EcuParams, TcsParams
from .plant import PlantParams
from .tire import PlantTireParams

SETS = ("calibration", "evaluation")
_TOP_KEYS = {"name", "description", "set", "duration", "initial", "road", "path", "speed",
             "torque_override", "steering", "driver", "plant", "plant_tire", "abs", "tcs", "ecu"}
#: sections a car (services/sensor_sim/cars.py) provides the base of; the scenario's keys go on top
CAR_SECTIONS = ("driver", "plant", "plant_tire")


@dataclass(frozen=True)
class RoadSection:
    start: float
    end: float
    left: float
    right: float


@dataclass(frozen=True)
class Road:
    """Peak-friction map mu(s, side) by distance along the path and side of the split line."""

    mu: float = 0.85
    split_offset: float = 0.0
    sections: tuple[RoadSection, ...] = ()

    def __post_init__(self):
        secs = sorted(self.sections, key=lambda r: r.start)
        edges = [-math.inf]
        left = [self.mu]
        right = [self.mu]
        for sec in secs:
            if sec.start > edges[-1]:
                edges.append(sec.start); left.append(sec.left); right.append(sec.right)
            else:  # starts exactly where the previous ended
                edges[-1] = sec.start; left[-1] = sec.left; right[-1] = sec.right
            edges.append(sec.end); left.append(self.mu); right.append(self.mu)
        object.__setattr__(self, "_edges", np.array(edges[1:]))
        object.__setattr__(self, "_left", np.array(left))
        object.__setattr__(self, "_right", np.array(right))

    def mu_at(self, s, d):
        """mu under points at path distance ``s`` [m] and lateral offset ``d`` [m, + left] (arrays)."""
        k = np.searchsorted(self._edges, s, side="right")
        return np.where(np.asarray(d) > self.split_offset, self._left[k], self._right[k])


@dataclass(frozen=True)
class PathSegment:
    kind: str
    length: float
    curvature: float = 0.0


@dataclass(frozen=True)
class TorqueOverride:
    start: float
    end: float
    torque: tuple[float, float, float, float]
    ramp: float = 0.2


@dataclass(frozen=True)
class Steering:
    mode: str = "path"
    amplitude_deg: float = 0.0
    period: float = 1.0
    start: float = 0.0
    cycles: float = 0.0
    points: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class SpeedProfile:
    by: str = "time"
    points: tuple[tuple[float, float], ...] = ((0.0, 0.0),)   # (t or s, m/s)

    def target(self, x: float) -> float:
        xs = [p[0] for p in self.points]
        vs = [p[1] for p in self.points]
        return float(np.interp(x, xs, vs))

    def slope(self, x: float) -> float:
        """d v_target / d x (per s or per m), for the driver's feed-forward."""
        xs = [p[0] for p in self.points]
        vs = [p[1] for p in self.points]
        k = int(np.searchsorted(xs, x, side="right"))
        if k <= 0 or k >= len(xs):
            return 0.0
        dx = xs[k] - xs[k - 1]
        return (vs[k] - vs[k - 1]) / dx if dx > 0 else 0.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    set: str
    duration: float
    initial_speed: float
    road: Road
    path: tuple[PathSegment, ...]
    speed: SpeedProfile
    overrides: tuple[TorqueOverride, ...]
    steering: Steering
    driver: DriverParams = field(default_factory=DriverParams)
    plant: PlantParams = field(default_factory=PlantParams)
    plant_tire: PlantTireParams = field(default_factory=PlantTireParams)
    source: str = "<built-in>"
    abs: AbsParams | None = None         # None: no ABS
    tcs: TcsParams | None = None         # None: no [tcs] section (the driver's legacy limiter applies)
    ecu: EcuParams = field(default_factory=EcuParams)
    car: str = "paper_car"               # the car the torques and plant parameters are for (set by cars.apply_car)
    #: the scenario's own [driver], [plant], [plant_tire] keys, to re-apply over another car's base
    tables: tuple = field(default=(), repr=False, compare=False)

    @property
    def has_ecu(self) -> bool:
        """True if the ABS or the [tcs] traction control is on (the plant then runs the ECU)."""
        return (self.abs is not None and self.abs.enabled) or (self.tcs is not None and self.tcs.enabled)

    def override_torque(self, t: float):
        """Per-wheel torque override at time t and its blend weight in [0, 1] (weight 0: driver)."""
        for ov in self.overrides:
            if ov.start - ov.ramp <= t <= ov.end + ov.ramp:
                if t < ov.start:
                    w = (t - (ov.start - ov.ramp)) / ov.ramp
                elif t > ov.end:
                    w = ((ov.end + ov.ramp) - t) / ov.ramp
                else:
                    w = 1.0
                return np.array(ov.torque, dtype=float), min(max(w, 0.0), 1.0)
        return None, 0.0


# ---------------------------------------------------------------- parsing helpers
def _num(v: Any, key: str, path: str, lo=None, hi=None, lo_open=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{path}: key '{key}' must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(f"{path}: key '{key}' must be finite, got {v!r}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise ConfigError(f"{path}: key '{key}' = {x} is out of range (must be {'>' if lo_open else '>='} {lo})")
    if hi is not None and x > hi:
        raise ConfigError(f"{path}: key '{key}' = {x} is out of range (must be <= {hi})")
    return x


def _table(v: Any, key: str, path: str, known: set[str]) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"{path}: '{key}' must be a table")
    for k in v:
        if k not in known:
            raise ConfigError(f"{path}: unknown key '{key}.{k}' (known: {', '.join(sorted(known))})")
    return v


def _str(v: Any, key: str, path: str, choices=None) -> str:
    if not isinstance(v, str) or (choices and v not in choices):
        want = f"one of {', '.join(choices)}" if choices else "a string"
        raise ConfigError(f"{path}: key '{key}' must be {want}, got {v!r}")
    return v


def _points(v: Any, key: str, path: str, scale: float = 1.0, increasing: bool = True):
    if not isinstance(v, list) or len(v) < 1:
        raise ConfigError(f"{path}: key '{key}' must be a non-empty list of [x, value] pairs")
    out = []
    for i, p in enumerate(v):
        if not isinstance(p, list) or len(p) != 2:
            raise ConfigError(f"{path}: key '{key}[{i}]' must be a pair [x, value], got {p!r}")
        x = _num(p[0], f"{key}[{i}][0]", path)
        y = _num(p[1], f"{key}[{i}][1]", path)
        if increasing and out and x <= out[-1][0]:
            raise ConfigError(f"{path}: key '{key}[{i}]': x = {x} does not increase (previous {out[-1][0]})")
        out.append((x, y * scale))
    return tuple(out)


def parse_scenario(data: dict, path: str) -> Scenario:
    """Validate a scenario table (from TOML) and build a :class:`Scenario`."""
    for k in data:
        if k not in _TOP_KEYS:
            raise ConfigError(f"{path}: unknown key '{k}' (known: {', '.join(sorted(_TOP_KEYS))})")
    for req in ("name", "set", "duration"):
        if req not in data:
            raise ConfigError(f"{path}: missing required key '{req}'")
    name = _str(data["name"], "name", path)
    if not name or any(c.isspace() for c in name):
        raise ConfigError(f"{path}: key 'name' must be a non-empty word without spaces, got {name!r}")
    description = _str(data.get("description", ""), "description", path)
    set_ = _str(data["set"], "set", path, SETS)
    duration = _num(data["duration"], "duration", path, 0.0, 600.0, lo_open=True)

    init = _table(data.get("initial", {}), "initial", path, {"speed_kmh"})
    v0 = _num(init.get("speed_kmh", 0.0), "initial.speed_kmh", path, 0.0, 250.0) / 3.6

    # road
    rd = _table(data.get("road", {}), "road", path, {"mu", "split_offset", "section"})
    mu = _num(rd.get("mu", 0.85), "road.mu", path, 0.0, 1.5, lo_open=True)
    split = _num(rd.get("split_offset", 0.0), "road.split_offset", path, -10.0, 10.0)
    secs_raw = rd.get("section", [])
    if not isinstance(secs_raw, list):
        raise ConfigError(f"{path}: 'road.section' must be an array of tables ([[road.section]])")
    secs = []
    for i, s in enumerate(secs_raw):
        key = f"road.section[{i}]"
        s = _table(s, key, path, {"start", "end", "left", "right", "mu"})
        for req in ("start", "end"):
            if req not in s:
                raise ConfigError(f"{path}: missing key '{key}.{req}'")
        st = _num(s["start"], f"{key}.start", path)
        en = _num(s["end"], f"{key}.end", path)
        if en <= st:
            raise ConfigError(f"{path}: '{key}': end ({en}) must be greater than start ({st})")
        both = s.get("mu")
        if both is not None and ("left" in s or "right" in s):
            raise ConfigError(f"{path}: '{key}': give either 'mu' or 'left'/'right', not both")
        if both is not None:
            left = right = _num(both, f"{key}.mu", path, 0.0, 1.5, lo_open=True)
        else:
            if "left" not in s or "right" not in s:
                raise ConfigError(f"{path}: '{key}' needs 'mu' or both 'left' and 'right'")
            left = _num(s["left"], f"{key}.left", path, 0.0, 1.5, lo_open=True)
            right = _num(s["right"], f"{key}.right", path, 0.0, 1.5, lo_open=True)
        secs.append(RoadSection(st, en, left, right))
    srt = sorted(secs, key=lambda r: r.start)
    for a, b in zip(srt, srt[1:]):
        if b.start < a.end:
            raise ConfigError(f"{path}: road sections overlap ([{a.start}, {a.end}] and [{b.start}, {b.end}])")
    road = Road(mu, split, tuple(secs))

    # path
    segs = []
    if "path" in data:
        pt = _table(data["path"], "path", path, {"segment"})
        raw = pt.get("segment", [])
        if not isinstance(raw, list) or not raw:
            raise ConfigError(f"{path}: 'path' needs at least one [[path.segment]]")
        for i, s in enumerate(raw):
            key = f"path.segment[{i}]"
            s = _table(s, key, path, {"kind", "length", "curvature"})
            kind = _str(s.get("kind"), f"{key}.kind", path, ("straight", "clothoid", "arc"))
            length = _num(s.get("length"), f"{key}.length", path, 0.0, 1e5, lo_open=True)
            if kind == "straight":
                if "curvature" in s:
                    raise ConfigError(f"{path}: '{key}': a straight has no 'curvature'")
                curv = 0.0
            else:
                if "curvature" not in s:
                    raise ConfigError(f"{path}: missing key '{key}.curvature'")
                curv = _num(s["curvature"], f"{key}.curvature", path, -0.5, 0.5)
            segs.append(PathSegment(kind, length, curv))

    # speed
    sp = _table(data.get("speed", {}), "speed", path, {"by", "points"})
    by = _str(sp.get("by", "time"), "speed.by", path, ("time", "distance"))
    pts = _points(sp.get("points", [[0.0, v0 * 3.6]]), "speed.points", path, scale=1 / 3.6)
    for i, (_, v) in enumerate(pts):
        if v < 0 or v > 250 / 3.6:
            raise ConfigError(f"{path}: key 'speed.points[{i}][1]' = {v * 3.6:g} km/h is out of range [0, 250]")
    speed = SpeedProfile(by, pts)

    # torque overrides
    ovs = []
    raw = data.get("torque_override", [])
    if not isinstance(raw, list):
        raise ConfigError(f"{path}: 'torque_override' must be an array of tables ([[torque_override]])")
    for i, o in enumerate(raw):
        key = f"torque_override[{i}]"
        o = _table(o, key, path, {"start", "end", "torque", "ramp"})
        for req in ("start", "end", "torque"):
            if req not in o:
                raise ConfigError(f"{path}: missing key '{key}.{req}'")
        st = _num(o["start"], f"{key}.start", path, 0.0)
        en = _num(o["end"], f"{key}.end", path)
        if en <= st:
            raise ConfigError(f"{path}: '{key}': end ({en}) must be greater than start ({st})")
        tq = o["torque"]
        if not isinstance(tq, list) or len(tq) != 4:
            raise ConfigError(f"{path}: key '{key}.torque' must be a list of 4 torques [fl, fr, rl, rr] in N m")
        tq = tuple(_num(x, f"{key}.torque[{j}]", path, -5000.0, 5000.0) for j, x in enumerate(tq))
        ramp = _num(o.get("ramp", 0.2), f"{key}.ramp", path, 0.0, 10.0, lo_open=True)
        ovs.append(TorqueOverride(st, en, tq, ramp))
    so = sorted(ovs, key=lambda o: o.start)
    for a, b in zip(so, so[1:]):
        if b.start - b.ramp < a.end + a.ramp:
            raise ConfigError(f"{path}: torque overrides overlap (incl. ramps): [{a.start}, {a.end}] and [{b.start}, {b.end}]")

    # steering
    st = _table(data.get("steering", {}), "steering", path,
                {"mode", "amplitude_deg", "period", "start", "cycles", "points"})
    mode = _str(st.get("mode", "path" if segs else "none"), "steering.mode", path, ("path", "sine", "points", "none"))
    if mode == "sine":
        for req in ("amplitude_deg", "period"):
            if req not in st:
                raise ConfigError(f"{path}: steering.mode = 'sine' needs key 'steering.{req}'")
        steering = Steering(mode, _num(st["amplitude_deg"], "steering.amplitude_deg", path, -1080, 1080),
                            _num(st["period"], "steering.period", path, 0.0, 100.0, lo_open=True),
                            _num(st.get("start", 0.0), "steering.start", path, 0.0),
                            _num(st.get("cycles", 0.0), "steering.cycles", path, 0.0))
    elif mode == "points":
        if "points" not in st:
            raise ConfigError(f"{path}: steering.mode = 'points' needs key 'steering.points'")
        steering = Steering(mode, points=_points(st["points"], "steering.points", path))
    else:
        extra = [k for k in st if k != "mode"]
        if extra:
            raise ConfigError(f"{path}: key 'steering.{extra[0]}' is not used with steering.mode = '{mode}'")
        steering = Steering(mode)

    drv = build_section(DriverParams, data.get("driver", {}), "driver", path)
    plant = build_section(PlantParams, data.get("plant", {}), "plant", path)
    ptire = build_section(PlantTireParams, data.get("plant_tire", {}), "plant_tire", path)
    abs_ = build_section(AbsParams, data["abs"], "abs", path) if "abs" in data else None
    tcs = build_section(TcsParams, data["tcs"], "tcs", path) if "tcs" in data else None
    ecu = build_section(EcuParams, data.get("ecu", {}), "ecu", path)
    if abs_ is not None and abs_.slip_deep <= abs_.slip_threshold:
        raise ConfigError(f"{path}: 'abs.slip_deep' ({abs_.slip_deep}) must be greater than "
                          f"'abs.slip_threshold' ({abs_.slip_threshold})")
    if tcs is not None and (tcs.slip_target >= tcs.slip_on or tcs.dv_target >= tcs.dv_on):
        raise ConfigError(f"{path}: 'tcs.slip_target' and 'tcs.dv_target' must be below 'tcs.slip_on' and "
                          f"'tcs.dv_on' (the controlled target lies below the intervention threshold)")
    tables = tuple((sec, dict(data[sec])) for sec in CAR_SECTIONS if sec in data)
    return Scenario(name, description, set_, duration, v0, road, tuple(segs), speed, tuple(ovs),
                    steering, drv, plant, ptire, path, abs_, tcs, ecu, tables=tables)


def read_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    return parse_scenario(read_toml(p), str(p))
