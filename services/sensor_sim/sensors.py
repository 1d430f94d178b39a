"""Production-grade sensor models: IMU (a_x, a_y, yaw rate), wheel-speed sensors, inverter torque report,
steering-angle sensor. All randomness comes from one ``numpy.random.Generator(seed)`` drawn in a fixed
order (per-run offsets / gain errors first, then the noise sequences), so a run repeats byte for byte.

Model of every channel: measured = quantise(gain * truth + offset + white noise, lsb).
``clean=True`` gives measured = truth exactly (no noise, offset, gain error or quantisation).

Default figures (docs/sensor_sim.md): between ADAS grade (6 mg, 0.2 deg/s RMS) and ESP grade
(< 15 mg, < 0.4 deg/s RMS) inertial sensors, see the paper notes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.logformat import per_wheel


def _rng(lo=None, hi=None):
    return {"lo": lo, "hi": hi, "lo_open": False}


@dataclass(frozen=True)
class SensorParams:
    accel_noise: float = field(default=0.08, metadata=_rng(0.0, 10.0))        # [m/s^2] RMS (~8 mg)
    accel_offset: float = field(default=0.05, metadata=_rng(0.0, 10.0))       # [m/s^2] 1-sigma per run (~5 mg)
    accel_lsb: float = field(default=0.01, metadata=_rng(0.0, 1.0))           # [m/s^2] (~1 mg)
    yaw_rate_noise: float = field(default=math.radians(0.3), metadata=_rng(0.0, 1.0))    # [rad/s] RMS
    yaw_rate_offset: float = field(default=math.radians(0.2), metadata=_rng(0.0, 1.0))   # [rad/s] 1-sigma
    yaw_rate_lsb: float = field(default=math.radians(0.02), metadata=_rng(0.0, 1.0))     # [rad/s]
    omega_noise: float = field(default=0.05, metadata=_rng(0.0, 10.0))        # wheel speed [rad/s] RMS
    omega_lsb: float = field(default=0.01, metadata=_rng(0.0, 10.0))          # [rad/s]
    torque_gain_error: float = field(default=0.015, metadata=_rng(0.0, 0.5))  # 1-sigma per wheel per run [-]
    torque_noise: float = field(default=1.0, metadata=_rng(0.0, 1000.0))      # [N m] RMS
    torque_lsb: float = field(default=0.1, metadata=_rng(0.0, 100.0))         # [N m]
    swa_noise: float = field(default=math.radians(0.1), metadata=_rng(0.0, 1.0))     # steering wheel [rad] RMS
    swa_offset: float = field(default=math.radians(0.5), metadata=_rng(0.0, 1.0))    # [rad] 1-sigma per run
    swa_lsb: float = field(default=math.radians(0.1), metadata=_rng(0.0, 1.0))       # [rad]


def _q(x, lsb):
    return np.round(x / lsb) * lsb if lsb > 0 else x


def measure(truth: dict[str, np.ndarray], steering_ratio: float, seed: int = 0, clean: bool = False,
            params: SensorParams | None = None) -> dict[str, np.ndarray]:
    """Measured channels from the truth channels.

    ``truth`` must hold ``steer`` (road-wheel angle), ``omega_*``, ``torque_*`` (actuator torque),
    ``ax``, ``ay``, ``yaw_rate``. Returns the same keys, measured.
    """
    keys = ["steer", *per_wheel("omega"), *per_wheel("torque"), "ax", "ay", "yaw_rate"]
    if clean:
        return {k: np.array(truth[k], dtype=float) for k in keys}
    p = params or SensorParams()
    rng = np.random.Generator(np.random.PCG64(seed))
    n = len(truth["ax"])
    # per-run offsets and gain errors (fixed order)
    off_ax, off_ay = rng.normal(0.0, p.accel_offset, 2)
    off_r = rng.normal(0.0, p.yaw_rate_offset)
    gains = 1.0 + rng.normal(0.0, p.torque_gain_error, 4)
    off_swa = rng.normal(0.0, p.swa_offset)
    out = {}
    out["ax"] = _q(truth["ax"] + off_ax + rng.normal(0.0, p.accel_noise, n), p.accel_lsb)
    out["ay"] = _q(truth["ay"] + off_ay + rng.normal(0.0, p.accel_noise, n), p.accel_lsb)
    out["yaw_rate"] = _q(truth["yaw_rate"] + off_r + rng.normal(0.0, p.yaw_rate_noise, n), p.yaw_rate_lsb)
    for k in per_wheel("omega"):
        out[k] = _q(truth[k] + rng.normal(0.0, p.omega_noise, n), p.omega_lsb)
    for g, k in zip(gains, per_wheel("torque")):
        out[k] = _q(g * truth[k] + rng.normal(0.0, p.torque_noise, n), p.torque_lsb)
    swa = truth["steer"] * steering_ratio
    out["steer"] = _q(swa + off_swa + rng.normal(0.0, p.swa_noise, n), p.swa_lsb) / steering_ratio
    return out
