"""`vdse-ros2-bridge`: vdse state/mu -> ROS 2 Odometry and friction, and ROS 2 Imu + JointState -> vdse sensors.

ROS topics are Zenoh keys as zenoh-bridge-ros2dds maps them: the topic name without its leading slash,
under the bridge's namespace (``--namespace``, default ``/{vehicle}``: vehicle ``ego``'s odometry is the ROS
topic ``/ego/odom``, key ``ego/odom``). A zenoh-bridge-ros2dds on the same Zenoh network then routes them to
and from the ROS 2 nodes of its host; a ROS 2 node on rmw_zenoh uses another key format and needs that
bridge too. Payloads are CDR (:mod:`.messages`).

Why not the StageRunner of services/common: its output is one vdse topic, msgpack-encoded by the wire
schema, and its inputs are vdse topics; this stage's outputs are CDR payloads on ROS keys and, as a
source, its inputs are ROS keys. It uses the shared zenoh flags (zconfig) and, like every stage, declares the liveliness
token ``vdse/<id>/alive/ros2_bridge`` and answers ``vdse/<id>/stats/ros2_bridge`` (`vdse status` lists it).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import uuid
from collections import Counter

import msgpack
import zenoh

from services.common import schema
from services.common.zconfig import add_config_arguments, get_config_from_args, use_edge_runtime

from . import messages
from .core import FrictionCore, OdometryCore, RosSourceCore, wheel_joint_names

STAGE = "ros2_bridge"
CDR = "application/cdr"


def ros_key(namespace: str, topic: str, vehicle: str) -> str:
    """The Zenoh key of a ROS topic, as zenoh-bridge-ros2dds maps it.

    Parameters
    ----------
    namespace : str
        ROS namespace; ``{vehicle}`` is replaced by ``vehicle``.
    topic : str
        ROS topic name (an absolute one stays under the namespace too, as the bridge does for ``/tf``).
    vehicle : str
        Vehicle id.

    Returns
    -------
    str
        e.g. ``/ego`` + ``odom`` -> ``ego/odom``.
    """
    ns = namespace.replace("{vehicle}", vehicle).strip("/")
    t = topic.strip("/")
    if not t:
        raise ValueError("empty ROS topic name")
    return f"{ns}/{t}" if ns else t


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--vehicle-id", default="ego",
                        help="vehicle id of the vdse keys; '*' bridges every vehicle's estimates (not with --from-ros)")
    parser.add_argument("--namespace", default="/{vehicle}",
                        help="ROS namespace of the topics ({vehicle} is replaced by the vehicle id; default /{vehicle})")
    parser.add_argument("--odom-topic", default="odom", help="nav_msgs/msg/Odometry topic (default odom)")
    parser.add_argument("--friction-topic", default="friction",
                        help="per-wheel friction, std_msgs/msg/Float64MultiArray (default friction)")
    parser.add_argument("--frame-id", default="odom", help="the Odometry header's frame (default odom)")
    parser.add_argument("--child-frame-id", default="base_link", help="the Odometry twist's frame (default base_link)")
    parser.add_argument("--no-to-ros", action="store_true", help="do not publish the estimates on ROS topics")
    parser.add_argument("--from-ros", action="store_true",
                        help="be the vehicle's source: sensors from sensor_msgs/msg/Imu + JointState topics")
    parser.add_argument("--imu-topic", default="imu", help="sensor_msgs/msg/Imu topic (default imu)")
    parser.add_argument("--wheel-speed-topic", default="wheel_states",
                        help="sensor_msgs/msg/JointState with the wheel speeds as velocity (default wheel_states)")
    parser.add_argument("--torque-topic", default=None,
                        help="sensor_msgs/msg/JointState with the wheel torques as effort (default: the wheel-speed topic)")
    parser.add_argument("--steer-topic", default=None,
                        help="sensor_msgs/msg/JointState with the steer joint's position (default: the wheel-speed topic)")
    parser.add_argument("--wheel-joints", default="wheel_fl,wheel_fr,wheel_rl,wheel_rr",
                        help="joint names of the fl, fr, rl, rr wheels (default wheel_fl,wheel_fr,wheel_rl,wheel_rr)")
    parser.add_argument("--steer-joint", default="steer", help="joint whose position is the road-wheel angle (default steer)")


class Bridge:
    """The process wrapper: owns the subscriptions and publishers on an open session (see :func:`main`)."""

    def __init__(self, session: zenoh.Session, args: argparse.Namespace):
        self.session, self.args = session, args
        self.vid = args.vehicle_id
        self.counters: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.last_error = ""
        self._lock = threading.Lock()
        self._pubs: dict[str, object] = {}
        self._decls: list = []
        self._tokens: dict[str, object] = {}
        self.odom = OdometryCore(args.frame_id, args.child_frame_id)
        self.friction = FrictionCore()
        self.wheels = wheel_joint_names(args.wheel_joints)
        self.run_id = uuid.uuid4().hex[:12]
        self._token(self.vid)
        self._decls.append(session.declare_queryable(schema.stats_key(self.vid, STAGE), self._on_stats))
        if not args.no_to_ros:
            self._decls.append(session.declare_subscriber(schema.key(self.vid, "state"), self._to_ros("state")))
            self._decls.append(session.declare_subscriber(schema.key(self.vid, "mu"), self._to_ros("mu")))
        if args.from_ros:
            self.source = RosSourceCore()
            self.source_state = self.source.initial_state()
            self.sensors_pub = session.declare_publisher(
                schema.key(self.vid, "sensors"), encoding=zenoh.Encoding(schema.ENCODING),
                congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            self._decls.append(session.declare_subscriber(ros_key(args.namespace, args.imu_topic, self.vid), self._on_imu))
            topics: dict[str, set] = {}
            for topic, kind in ((args.wheel_speed_topic, "velocity"), (args.torque_topic or args.wheel_speed_topic, "effort"),
                                (args.steer_topic or args.wheel_speed_topic, "position")):
                topics.setdefault(ros_key(args.namespace, topic, self.vid), set()).add(kind)
            for key, kinds in topics.items():
                self._decls.append(session.declare_subscriber(key, self._on_joints(tuple(sorted(kinds)))))

    def _token(self, vid: str) -> None:
        if vid not in self._tokens:
            self._tokens[vid] = self.session.liveliness().declare_token(schema.alive_key(vid, STAGE))

    def _reject(self, reason: str, text: str) -> None:
        with self._lock:
            self.rejected[reason] += 1
            self.last_error = text

    def _put(self, key: str, payload: bytes, kind: str) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._pubs[key] = self.session.declare_publisher(
                        key, encoding=zenoh.Encoding(CDR), congestion_control=zenoh.CongestionControl.DROP)
        pub.put(payload)
        with self._lock:
            self.counters[f"published_{kind}"] += 1

    # -- vdse -> ROS -------------------------------------------------------------------------------
    def _to_ros(self, topic: str):
        core = self.odom if topic == "state" else self.friction
        ros_topic = self.args.odom_topic if topic == "state" else self.args.friction_topic

        def cb(sample: zenoh.Sample) -> None:
            ke = str(sample.key_expr)
            vid = schema.vehicle_of(ke)
            try:
                msg = schema.decode(topic, sample.payload.to_bytes())
            except schema.SchemaError as e:
                self._reject(e.reason, f"{ke}: {e}")
                return
            try:
                _, out = core.step(None, msg)
                for kind, payload in out.items():
                    self._put(ros_key(self.args.namespace, ros_topic, vid), payload, kind)
            except Exception as e:  # noqa: BLE001 - counted, the bridge keeps running
                self._reject("error", f"{ke}: {type(e).__name__}: {e}")
                return
            if vid != self.vid:
                self._token(vid)
        return cb

    # -- ROS -> vdse (source) ----------------------------------------------------------------------
    def _step_source(self, inputs: dict) -> None:
        with self._lock:
            self.source_state, out = self.source.step(self.source_state, inputs)
        if "missing" in out:
            with self._lock:
                self.counters["imu_before_joints"] += 1
            return
        if "not_increasing" in out:
            self._reject("not_increasing", f"imu stamp {out['not_increasing']!r} does not increase")
            return
        if "sensors" not in out:
            return
        try:
            msg = schema.make_message("sensors", out["sensors"], seq=out["seq"], stage=STAGE, run=self.run_id,
                                      impl=f"{STAGE}:ros")
            schema.validate("sensors", msg)
        except schema.SchemaError as e:
            self._reject(e.reason, f"sensors seq {out['seq']}: {e}")
            return
        self.sensors_pub.put(schema.encode("sensors", out["sensors"], seq=out["seq"], stage=STAGE, run=self.run_id,
                                           impl=f"{STAGE}:ros"))
        with self._lock:
            self.counters["published_sensors"] += 1

    def _on_imu(self, sample: zenoh.Sample) -> None:
        try:
            fields = messages.imu_fields(sample.payload.to_bytes())
        except messages.DecodeError as e:
            self._reject("malformed", f"{sample.key_expr}: {e}")
            return
        self._step_source({"kind": "imu", **fields})

    def _on_joints(self, kinds: tuple[str, ...]):
        def cb(sample: zenoh.Sample) -> None:
            try:
                fields = messages.joint_fields(sample.payload.to_bytes(), self.wheels, self.args.steer_joint, kinds)
            except messages.DecodeError as e:
                self._reject("malformed", f"{sample.key_expr}: {e}")
                return
            self._step_source({"kind": "joints", **fields})
        return cb

    # -- stats -------------------------------------------------------------------------------------
    def stats(self) -> dict:
        with self._lock:
            c = dict(self.counters)
            return {"vehicle": self.vid, "stage": STAGE, "impl": f"{STAGE}:ros2", "run": self.run_id,
                    "published": sum(v for k, v in c.items() if k.startswith("published_")), "counters": c,
                    "rejected": dict(self.rejected), "last_error": self.last_error}

    def _on_stats(self, query: zenoh.Query) -> None:
        try:
            query.reply(schema.stats_key(self.vid, STAGE), msgpack.packb(self.stats(), use_bin_type=True),
                        encoding=zenoh.Encoding(schema.ENCODING))
        except Exception as e:  # noqa: BLE001 - a stats query must never kill the stage
            self.last_error = f"stats query failed: {e}"

    def close(self) -> None:
        for obj in self._decls + list(self._tokens.values()) + list(self._pubs.values()) + \
                ([self.sensors_pub] if self.args.from_ros else []):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001
                pass


def main(conf: zenoh.Config, args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Run the bridge until ``stop`` is set (SIGINT/SIGTERM in :func:`cli`)."""
    stop = stop or threading.Event()
    messages.typestore()                    # fail here (no rosbags) rather than in a callback
    with zenoh.open(conf) as session:
        bridge = Bridge(session, args)
        print(f"[{STAGE}] vdse/{args.vehicle_id}: "
              + ("" if args.no_to_ros else f"state -> {ros_key(args.namespace, args.odom_topic, args.vehicle_id)}, "
                 f"mu -> {ros_key(args.namespace, args.friction_topic, args.vehicle_id)}")
              + (f"; sensors <- {ros_key(args.namespace, args.imu_topic, args.vehicle_id)} + "
                 f"{ros_key(args.namespace, args.wheel_speed_topic, args.vehicle_id)}" if args.from_ros else ""),
              file=sys.stderr, flush=True)
        try:
            while not stop.wait(0.2):
                pass
        finally:
            bridge.close()
    print(f"[{STAGE}] stopped", file=sys.stderr, flush=True)
    return 0


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vdse-ros2-bridge", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.from_ros and "*" in args.vehicle_id:
        parser.error("--from-ros needs one vehicle id, not a wildcard")
    if args.no_to_ros and not args.from_ros:
        parser.error("--no-to-ros without --from-ros leaves nothing to do")
    try:
        wheel_joint_names(args.wheel_joints)
        for t in (args.odom_topic, args.friction_topic, args.imu_topic, args.wheel_speed_topic):
            ros_key(args.namespace, t, "x")
        messages.typestore()
    except (ValueError, messages.Ros2Missing) as e:
        print(f"vdse-ros2-bridge: error: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    conf = get_config_from_args(args)
    use_edge_runtime()
    zenoh.init_log_from_env_or("error")
    return main(conf, args, stop)
