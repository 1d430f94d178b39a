"""The ROS 2 messages of the bridge, CDR-encoded with rosbags (its built-in ROS 2 Humble types).

Why rosbags: pure Python (no ROS install, no compiler), ships the standard ROS 2 message definitions
(nav_msgs, sensor_msgs, std_msgs, ...) so that no IDL is written by hand here, and its CDR serializer is
the one its users convert real rosbag2 files with. The tests decode what it encodes with pycdr2 (the IDL
layer of Cyclone DDS's Python binding) on message classes written from the ROS definitions, and encode
with pycdr2 what the bridge decodes: two libraries, two sets of type definitions.

Messages (payloads are CDR little-endian with the 4-byte encapsulation header, as DDS and
zenoh-bridge-ros2dds carry them):

``nav_msgs/msg/Odometry`` (from each ``state`` message)
    header.stamp = the sample time ``t`` (s, ns); header.frame_id = ``odom`` (configurable),
    child_frame_id = ``base_link``; twist.twist.linear.x = vx, .linear.y = vy, .angular.z = yaw_rate (ISO
    axes as vdse: x forward, y left, z up; the twist is in the child frame); twist.covariance (6x6 row-major
    over vx, vy, vz, wx, wy, wz) holds the filter's 3x3 ``cov`` of (vx, vy, r) at rows/columns 0, 1, 5;
    the other three variances are :data:`NOT_ESTIMATED` (the filter is planar); the pose is not estimated:
    zero position, identity orientation, variances :data:`NOT_ESTIMATED`.
``std_msgs/msg/Float64MultiArray`` (per-wheel friction, from each ``mu`` message)
    ``layout.data_offset = 1``: ``data[0]`` is the sample time ``t`` [s]; then 4 x 4 values, row-major:
    ``layout.dim[0]`` = ("wheel", size 4, stride 16) over fl, fr, rl, rr; ``layout.dim[1]`` =
    ("mu,mu_lo,mu_hi,mu_valid", size 4, stride 4). So wheel w's field f is
    ``data[1 + 4 w + f]``. ``mu_lo``/``mu_hi`` (a 90 % interval) are NaN when the friction stage sends no
    interval; ``mu_valid`` is 1.0 or 0.0.
``sensor_msgs/msg/Imu`` (source)
    t = header.stamp, ax = linear_acceleration.x, ay = linear_acceleration.y (without gravity, at the
    CG, as vdse's log format), yaw_rate = angular_velocity.z.
``sensor_msgs/msg/JointState`` (source: wheel speeds and torques; one topic or two)
    the joints named for fl, fr, rl, rr (default ``wheel_fl`` ...): velocity = wheel spin rate [rad/s],
    effort = drive minus brake torque [N m]; the joint ``steer``: position = front road-wheel angle [rad].
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

WHEELS = ("fl", "fr", "rl", "rr")
ODOMETRY = "nav_msgs/msg/Odometry"
FRICTION = "std_msgs/msg/Float64MultiArray"
IMU = "sensor_msgs/msg/Imu"
JOINT_STATE = "sensor_msgs/msg/JointState"
FRICTION_FIELDS = ("mu", "mu_lo", "mu_hi", "mu_valid")
#: Variance given to what the planar filter does not estimate (pose; vz, roll and pitch rate).
NOT_ESTIMATED = 1e9
#: (row, column) of vx, vy, r in the 6x6 twist covariance
TWIST_INDEX = (0, 1, 5)
EXTRA = "pip install -e '.[ros2]'"

_TS = None


class Ros2Missing(ImportError):
    """The optional rosbags package is not installed."""


def typestore():
    """rosbags' store of the ROS 2 Humble message types (loaded once)."""
    global _TS
    if _TS is None:
        try:
            from rosbags.typesys import Stores, get_typestore
        except ModuleNotFoundError as e:
            raise Ros2Missing(f"the ROS 2 bridge needs the rosbags package ({EXTRA}): {e}") from None
        _TS = get_typestore(Stores.ROS2_HUMBLE)
    return _TS


def stamp(t: float) -> tuple[int, int]:
    """A time as a ROS stamp.

    Parameters
    ----------
    t : float
        [s]

    Returns
    -------
    tuple of int
        (sec, nanosec), nanosec in [0, 1e9).
    """
    sec = math.floor(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return int(sec), nsec


def _header(ts, t: float, frame_id: str):
    sec, nsec = stamp(t)
    return ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                           frame_id=frame_id)


def twist_covariance(cov9: Sequence[float]) -> np.ndarray:
    """The twist covariance of the Odometry message.

    Parameters
    ----------
    cov9 : sequence of 9 float
        vdse's row-major 3x3 ``cov`` of (vx, vy, r).

    Returns
    -------
    ndarray, shape (36,)
        Row-major 6x6 over (vx, vy, vz, wx, wy, wz); see the module docstring.
    """
    c = np.asarray(cov9, dtype=float).reshape(3, 3)
    out = np.zeros((6, 6))
    for k in (2, 3, 4):
        out[k, k] = NOT_ESTIMATED
    for a, i in enumerate(TWIST_INDEX):
        for b, j in enumerate(TWIST_INDEX):
            out[i, j] = c[a, b]
    return out.ravel()


def odometry(state: Mapping, frame_id: str = "odom", child_frame_id: str = "base_link") -> bytes:
    """nav_msgs/msg/Odometry of a vdse ``state`` message (layout in the module docstring).

    Parameters
    ----------
    state : Mapping
        A decoded ``state`` message (``t``, ``vx``, ``vy``, ``yaw_rate``, ``cov``).
    frame_id, child_frame_id : str
        The header's frame and the twist's frame.

    Returns
    -------
    bytes
        CDR payload.
    """
    ts = typestore()
    T = ts.types
    pose_cov = np.zeros(36)
    pose_cov[::7] = NOT_ESTIMATED
    msg = T[ODOMETRY](
        header=_header(ts, float(state["t"]), frame_id), child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                             orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
            covariance=pose_cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=T["geometry_msgs/msg/Vector3"](x=float(state["vx"]), y=float(state["vy"]), z=0.0),
                angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(state["yaw_rate"]))),
            covariance=twist_covariance(state["cov"])))
    return bytes(ts.serialize_cdr(msg, ODOMETRY))


def friction_values(mu: Mapping) -> np.ndarray:
    """The ``data`` of the friction message.

    Parameters
    ----------
    mu : Mapping
        A decoded ``mu`` message.

    Returns
    -------
    ndarray, shape (17,)
        t, then mu, mu_lo, mu_hi, mu_valid of fl, fr, rl, rr (NaN for an absent field).
    """
    vals = [float(mu["t"])]
    for w in WHEELS:
        for f in FRICTION_FIELDS:
            v = mu.get(f"{f}_{w}")
            vals.append(float("nan") if v is None else float(v))
    return np.array(vals)


def friction(mu: Mapping) -> bytes:
    """std_msgs/msg/Float64MultiArray of a vdse ``mu`` message (layout in the module docstring).

    Parameters
    ----------
    mu : Mapping
        A decoded ``mu`` message.

    Returns
    -------
    bytes
        CDR payload.
    """
    ts = typestore()
    T = ts.types
    dim = T["std_msgs/msg/MultiArrayDimension"]
    layout = T["std_msgs/msg/MultiArrayLayout"](
        dim=[dim(label="wheel", size=4, stride=16), dim(label=",".join(FRICTION_FIELDS), size=4, stride=4)],
        data_offset=1)
    return bytes(ts.serialize_cdr(T[FRICTION](layout=layout, data=friction_values(mu)), FRICTION))


class DecodeError(ValueError):
    """A ROS payload that is not the expected message."""


def _deserialize(payload: bytes, typename: str):
    try:
        return typestore().deserialize_cdr(payload, typename)
    except Ros2Missing:
        raise
    except Exception as e:  # noqa: BLE001 - any CDR problem is a counted rejection
        raise DecodeError(f"not a {typename}: {type(e).__name__}: {e}") from None


def imu_fields(payload: bytes) -> dict:
    """The vdse fields of a sensor_msgs/msg/Imu payload.

    Parameters
    ----------
    payload : bytes
        CDR.

    Returns
    -------
    dict
        ``t``, ``ax``, ``ay``, ``yaw_rate``.

    Raises
    ------
    DecodeError
        Not an Imu message.
    """
    m = _deserialize(payload, IMU)
    return {"t": m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, "ax": float(m.linear_acceleration.x),
            "ay": float(m.linear_acceleration.y), "yaw_rate": float(m.angular_velocity.z)}


def joint_fields(payload: bytes, wheel_joints: Sequence[str], steer_joint: str | None,
                 want: Sequence[str] = ("velocity", "effort", "position")) -> dict:
    """The vdse fields of a sensor_msgs/msg/JointState payload.

    Parameters
    ----------
    payload : bytes
        CDR.
    wheel_joints : sequence of 4 str
        Joint names of the fl, fr, rl, rr wheels.
    steer_joint : str or None
        Joint whose position is the road-wheel angle.
    want : sequence of str
        Which of ``velocity``, ``effort``, ``position`` to take.

    Returns
    -------
    dict
        The ``omega_*`` (velocity), ``torque_*`` (effort) and ``steer`` (position) found.

    Raises
    ------
    DecodeError
        Not a JointState message.
    """
    m = _deserialize(payload, JOINT_STATE)
    names = list(m.name)
    out: dict[str, float] = {}
    for w, joint in zip(WHEELS, wheel_joints):
        if joint not in names:
            continue
        i = names.index(joint)
        if "velocity" in want and i < len(m.velocity):
            out[f"omega_{w}"] = float(m.velocity[i])
        if "effort" in want and i < len(m.effort):
            out[f"torque_{w}"] = float(m.effort[i])
    if steer_joint and "position" in want and steer_joint in names:
        i = names.index(steer_joint)
        if i < len(m.position):
            out["steer"] = float(m.position[i])
    return out
