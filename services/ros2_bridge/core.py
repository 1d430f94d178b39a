"""Pure cores of the ROS 2 bridge (no Zenoh): ``initial_state`` / ``step(state, inputs) -> (state, outputs)``.

- :class:`OdometryCore`: a vdse ``state`` message -> ``{"odom": nav_msgs/msg/Odometry CDR payload}``;
- :class:`FrictionCore`: a vdse ``mu`` message -> ``{"friction": std_msgs/msg/Float64MultiArray payload}``;
- :class:`RosSourceCore`: ROS inputs -> vdse ``sensors`` fields. Each ``sensor_msgs/msg/Imu`` sample makes
  one sensors sample (its stamp is ``t``) with the latest wheel speeds, torques and steering angle from
  the JointState topic(s); until each of them was seen once, an IMU sample makes none (``missing``);
  a stamp that does not increase makes none (``not_increasing``). ``seq`` counts the samples made.

Message layouts: :mod:`.messages`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

from services.common.logformat import MEASURED

from . import messages


class OdometryCore:
    """vdse ``state`` -> nav_msgs/msg/Odometry.

    Parameters
    ----------
    frame_id, child_frame_id : str
        The header's frame and the twist's (body) frame.
    """

    def __init__(self, frame_id: str = "odom", child_frame_id: str = "base_link"):
        self.frame_id, self.child_frame_id = frame_id, child_frame_id

    def initial_state(self, from_outputs=None):
        """Stateless: None."""
        return None

    def step(self, state, inputs: Mapping) -> tuple[None, dict]:
        """``inputs``: a decoded ``state`` message. Returns ``(None, {"odom": payload})``."""
        return state, {"odom": messages.odometry(inputs, self.frame_id, self.child_frame_id)}


class FrictionCore:
    """vdse ``mu`` -> std_msgs/msg/Float64MultiArray (layout in :mod:`.messages`)."""

    def initial_state(self, from_outputs=None):
        """Stateless: None."""
        return None

    def step(self, state, inputs: Mapping) -> tuple[None, dict]:
        """``inputs``: a decoded ``mu`` message. Returns ``(None, {"friction": payload})``."""
        return state, {"friction": messages.friction(inputs)}


@dataclass(frozen=True)
class SourceState:
    """What :class:`RosSourceCore` carries from one input to the next."""
    seq: int = 0                                   # seq of the next sensors sample
    t_last: float | None = None                    # stamp of the last sample made
    latest: dict = field(default_factory=dict)     # latest omega_*, torque_*, steer


#: The sensors fields the JointState topic(s) give; the IMU gives t, ax, ay, yaw_rate.
JOINT_FIELDS = tuple(c for c in MEASURED if c.startswith(("omega_", "torque_")) or c == "steer")


class RosSourceCore:
    """ROS inputs -> vdse sensors fields (see the module docstring)."""

    def initial_state(self, from_outputs: Mapping | None = None) -> SourceState:
        """A fresh state; ``from_outputs`` (the last sensors message on the bus) continues its seq."""
        if from_outputs and "seq" in from_outputs:
            return SourceState(seq=int(from_outputs["seq"]) + 1)
        return SourceState()

    def step(self, state: SourceState, inputs: Mapping) -> tuple[SourceState, dict]:
        """``inputs``: ``{"kind": "joints", <some of JOINT_FIELDS>}`` or ``{"kind": "imu", t, ax, ay,
        yaw_rate}``. Returns the new state and ``{}`` (joints), ``{"missing": [...]}``,
        ``{"not_increasing": t}`` or ``{"sensors": fields, "seq": k}``."""
        kind = inputs.get("kind")
        if kind == "joints":
            latest = {**state.latest, **{k: float(inputs[k]) for k in JOINT_FIELDS if k in inputs}}
            return replace(state, latest=latest), {}
        if kind != "imu":
            raise ValueError(f"input kind {kind!r}: expected 'imu' or 'joints'")
        missing = [k for k in JOINT_FIELDS if k not in state.latest]
        if missing:
            return state, {"missing": missing}
        t = float(inputs["t"])
        if state.t_last is not None and not t > state.t_last:
            return state, {"not_increasing": t}
        fields = {**state.latest, "t": t, "ax": float(inputs["ax"]), "ay": float(inputs["ay"]),
                  "yaw_rate": float(inputs["yaw_rate"])}
        return replace(state, seq=state.seq + 1, t_last=t), {"sensors": fields, "seq": state.seq}


def wheel_joint_names(spec: str | Sequence[str]) -> tuple[str, ...]:
    """The wheel joint names of ``--wheel-joints``.

    Parameters
    ----------
    spec : str or sequence of str
        ``"a,b,c,d"`` for fl, fr, rl, rr.

    Returns
    -------
    tuple of 4 str

    Raises
    ------
    ValueError
        Not 4 distinct non-empty names.
    """
    names = tuple(s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec))
    if len(names) != 4 or not all(names) or len(set(names)) != 4:
        raise ValueError(f"wheel joints {spec!r}: expected 4 distinct names (fl, fr, rl, rr)")
    return names
