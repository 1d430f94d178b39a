"""The ROS 2 bridge: what rosbags encodes is decoded with pycdr2 (message classes written here from the
ROS 2 definitions), what pycdr2 encodes is decoded by the bridge; a real bridge process over loopback Zenoh."""

import math
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ROS 2 bridge is an extra: pip install -e '.[ros2]'")
pytest.importorskip("pycdr2", reason="the independent CDR decoder of these tests: pip install -e '.[ros2]'")

import zenoh  # noqa: E402
from pycdr2 import IdlStruct  # noqa: E402
from pycdr2.types import array, float64, int32, sequence, uint32  # noqa: E402

from services.common import schema as wire  # noqa: E402
from services.ros2_bridge import messages  # noqa: E402
from services.ros2_bridge.core import RosSourceCore, wheel_joint_names  # noqa: E402
from services.ros2_bridge.service import ros_key  # noqa: E402
from vdse.pipeline.testing import Mesh, wait_until  # noqa: E402


# -- the ROS 2 messages, from their .msg definitions (builtin_interfaces, std_msgs, geometry_msgs, ...) --
@dataclass
class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs/msg/Header"):
    stamp: Time
    frame_id: str


@dataclass
class Point(IdlStruct, typename="geometry_msgs/msg/Point"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs/msg/Quaternion"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs/msg/Pose"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs/msg/PoseWithCovariance"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs/msg/Vector3"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs/msg/Twist"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs/msg/TwistWithCovariance"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs/msg/Odometry"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class MultiArrayDimension(IdlStruct, typename="std_msgs/msg/MultiArrayDimension"):
    label: str
    size: uint32
    stride: uint32


@dataclass
class MultiArrayLayout(IdlStruct, typename="std_msgs/msg/MultiArrayLayout"):
    dim: sequence[MultiArrayDimension]
    data_offset: uint32


@dataclass
class Float64MultiArray(IdlStruct, typename="std_msgs/msg/Float64MultiArray"):
    layout: MultiArrayLayout
    data: sequence[float64]


@dataclass
class Imu(IdlStruct, typename="sensor_msgs/msg/Imu"):
    header: Header
    orientation: Quaternion
    orientation_covariance: array[float64, 9]
    angular_velocity: Vector3
    angular_velocity_covariance: array[float64, 9]
    linear_acceleration: Vector3
    linear_acceleration_covariance: array[float64, 9]


@dataclass
class JointState(IdlStruct, typename="sensor_msgs/msg/JointState"):
    header: Header
    name: sequence[str]
    position: sequence[float64]
    velocity: sequence[float64]
    effort: sequence[float64]


def state_msg(k=3, t=12.345678901):
    rng = np.random.default_rng(k)
    a = rng.normal(size=(3, 3))
    cov = (a @ a.T * 1e-3).ravel().tolist()
    f = {**wire.synthetic_inputs(["state"]), "t": t, "vx": 12.5 + k, "vy": -0.25, "yaw_rate": 0.125, "cov": cov}
    return wire.make_message("state", f, seq=k, stage="state_ckf", run="r")


def mu_msg(k=3, interval=True):
    f = {**wire.synthetic_inputs(["mu"]), "t": 0.01 * k, "mu_fl": 0.8, "mu_fr": 0.3, "mu_valid_fr": 1.0}
    if interval:
        f.update({f"mu_lo_{w}": 0.1 * i for i, w in enumerate(messages.WHEELS)})
        f.update({f"mu_hi_{w}": 1.0 + 0.1 * i for i, w in enumerate(messages.WHEELS)})
    msg = wire.make_message("mu", f, seq=k, stage="mu_sp")
    if not interval:        # a friction stage that sends no interval (whether or not the wire schema lists one)
        msg = {n: v for n, v in msg.items() if not n.startswith(("mu_lo_", "mu_hi_"))}
    return msg


def imu_payload(t, ax, ay, r):
    sec, nsec = messages.stamp(t)
    return Imu(Header(Time(sec, nsec), "imu"), Quaternion(0.0, 0.0, 0.0, 1.0), [-1.0] + [0.0] * 8,
               Vector3(0.0, 0.0, r), [0.0] * 9, Vector3(ax, ay, 9.81), [0.0] * 9).serialize()


def joints_payload(omega, torque, steer, names=("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")):
    return JointState(Header(Time(0, 0), ""), [*names, "steer"], [0.0] * 4 + [steer], [*omega, 0.0],
                      [*torque, 0.0]).serialize()


def check_odometry(payload, st):
    o = Odometry.deserialize(payload)
    sec, nsec = messages.stamp(st["t"])
    assert (o.header.stamp.sec, o.header.stamp.nanosec) == (sec, nsec)
    assert o.header.frame_id == "odom" and o.child_frame_id == "base_link"
    tw = o.twist.twist
    assert (tw.linear.x, tw.linear.y, tw.angular.z) == (st["vx"], st["vy"], st["yaw_rate"])
    assert (tw.linear.z, tw.angular.x, tw.angular.y) == (0.0, 0.0, 0.0)
    c6 = np.array(o.twist.covariance).reshape(6, 6)
    c3 = np.array(st["cov"]).reshape(3, 3)
    assert np.array_equal(c6[np.ix_([0, 1, 5], [0, 1, 5])], c3)
    assert [c6[k, k] for k in (2, 3, 4)] == [messages.NOT_ESTIMATED] * 3
    assert np.count_nonzero(c6) == 9 + 3
    p = o.pose
    assert (p.pose.orientation.w, p.pose.position.x) == (1.0, 0.0)
    assert list(np.array(p.covariance).reshape(6, 6).diagonal()) == [messages.NOT_ESTIMATED] * 6


def check_friction(payload, mu, interval=True):
    m = Float64MultiArray.deserialize(payload)
    assert m.layout.data_offset == 1
    assert [(d.label, d.size, d.stride) for d in m.layout.dim] == [("wheel", 4, 16), ("mu,mu_lo,mu_hi,mu_valid", 4, 4)]
    assert len(m.data) == 17 and m.data[0] == mu["t"]
    for i, w in enumerate(messages.WHEELS):
        row = m.data[1 + 16 * 0 + 4 * i: 1 + 4 * i + 4]
        assert row[0] == mu[f"mu_{w}"] and row[3] == mu[f"mu_valid_{w}"]
        if interval:
            assert (row[1], row[2]) == (mu[f"mu_lo_{w}"], mu[f"mu_hi_{w}"])
        else:
            assert math.isnan(row[1]) and math.isnan(row[2])


def test_odometry_decodes_with_another_library():
    for k, t in ((0, 0.0), (3, 12.345678901), (7, 1e5 + 0.999999999)):
        check_odometry(messages.odometry(state_msg(k, t)), state_msg(k, t))


def test_friction_layout_decodes_with_another_library():
    check_friction(messages.friction(mu_msg(3)), mu_msg(3))
    check_friction(messages.friction(mu_msg(4, interval=False)), mu_msg(4, interval=False), interval=False)


def test_stamp():
    assert messages.stamp(12.5) == (12, 500_000_000)
    assert messages.stamp(1.9999999999) == (2, 0)
    assert messages.stamp(-0.25) == (-1, 750_000_000)


def test_source_decodes_pycdr2_messages_and_joins_them():
    core = RosSourceCore()
    s = core.initial_state()
    wheels = wheel_joint_names("wheel_fl,wheel_fr,wheel_rl,wheel_rr")
    imu = messages.imu_fields(imu_payload(1.25, 0.5, -0.75, 0.0625))
    assert imu == {"t": 1.25, "ax": 0.5, "ay": -0.75, "yaw_rate": 0.0625}
    s, out = core.step(s, {"kind": "imu", **imu})
    assert "missing" in out and s.seq == 0                      # no wheel data yet: no sample
    j = messages.joint_fields(joints_payload([30.0, 31.0, 32.0, 33.0], [10.0, -20.0, 0.0, 5.5], 0.05), wheels, "steer")
    assert j["omega_rl"] == 32.0 and j["torque_fr"] == -20.0 and j["steer"] == 0.05
    s, out = core.step(s, {"kind": "joints", **j})
    s, out = core.step(s, {"kind": "imu", **imu})
    assert out["seq"] == 0 and out["sensors"] == {**j, **imu}
    s, out = core.step(s, {"kind": "imu", **imu})              # same stamp again
    assert out == {"not_increasing": 1.25} and s.seq == 1
    only_speeds = messages.joint_fields(joints_payload([1.0] * 4, [9.0] * 4, 0.3), wheels, "steer", ("velocity",))
    assert set(only_speeds) == {f"omega_{w}" for w in messages.WHEELS}
    with pytest.raises(messages.DecodeError):
        messages.imu_fields(b"\x00\x01\x00\x00\x01")
    with pytest.raises(ValueError):
        wheel_joint_names("a,b,c")


def test_key_convention():
    assert ros_key("/{vehicle}", "odom", "ego") == "ego/odom"
    assert ros_key("/", "/vdse/odom", "ego") == "vdse/odom"
    assert ros_key("/fleet/{vehicle}/", "/tf", "car2") == "fleet/car2/tf"


def test_bridge_process_both_ways():
    mesh = Mesh(["test", "bridge"])
    proc = subprocess.Popen([sys.executable, "-m", "services.ros2_bridge", *mesh.args("bridge"), "--vehicle-id", "ego",
                             "--from-ros", "--namespace", "/robot/{vehicle}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    got = {"odom": [], "friction": [], "sensors": []}
    try:
        with zenoh.open(mesh.config("test")) as s:
            subs = [s.declare_subscriber("robot/ego/odom", lambda x: got["odom"].append(x.payload.to_bytes())),
                    s.declare_subscriber("robot/ego/friction", lambda x: got["friction"].append(x.payload.to_bytes())),
                    s.declare_subscriber("vdse/ego/sensors", lambda x: got["sensors"].append(x.payload.to_bytes()))]
            pubs = {k: s.declare_publisher(k) for k in ("vdse/ego/state", "vdse/ego/mu", "robot/ego/imu",
                                                          "robot/ego/wheel_states")}
            assert wait_until(lambda: all(p.matching_status.matching for p in pubs.values()) or proc.poll() is not None,
                              60.0, ())
            assert proc.poll() is None, proc.communicate()
            assert wait_until(lambda: any(r.ok is not None for r in s.liveliness().get("vdse/ego/alive/ros2_bridge",
                                                                                      timeout=0.5)), 20.0, ())
            for k in range(5):
                pubs["vdse/ego/state"].put(wire._ENCODER.encode(state_msg(k, 0.01 * k)))
                pubs["vdse/ego/mu"].put(wire._ENCODER.encode(mu_msg(k)))
            pubs["vdse/ego/state"].put(b"\xc1")                                   # rejected, counted
            pubs["robot/ego/wheel_states"].put(joints_payload([30.0, 31.0, 32.0, 33.0], [1.0, 2.0, 3.0, 4.0], 0.02))
            time.sleep(0.2)
            for k in range(3):
                pubs["robot/ego/imu"].put(imu_payload(0.001 * (k + 1), 0.1 * k, -0.2, 0.01))
            pubs["robot/ego/imu"].put(b"garbage")
            assert wait_until(lambda: len(got["odom"]) >= 5 and len(got["friction"]) >= 5 and len(got["sensors"]) >= 3,
                              20.0, ())
            time.sleep(0.3)
            stats = [msgpack.unpackb(r.ok.payload.to_bytes()) for r in s.get("vdse/ego/stats/ros2_bridge", timeout=2.0)
                     if r.ok is not None]
            for x in subs:
                x.undeclare()
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    for k, p in enumerate(got["odom"]):
        check_odometry(p, state_msg(k, 0.01 * k))
    for k, p in enumerate(got["friction"]):
        check_friction(p, mu_msg(k))
    sens = [wire.decode("sensors", p) for p in got["sensors"]]
    assert [m["seq"] for m in sens] == [0, 1, 2] and [m["t"] for m in sens] == [0.001, 0.002, 0.003]
    assert [m["ax"] for m in sens] == [0.0, 0.1, 0.2] and all(m["omega_rr"] == 33.0 and m["steer"] == 0.02 for m in sens)
    assert all(m["stage"] == "ros2_bridge" for m in sens)
    assert stats and stats[0]["rejected"] == {"malformed": 2}
    assert stats[0]["counters"]["published_odom"] == 5 and stats[0]["counters"]["published_sensors"] == 3
