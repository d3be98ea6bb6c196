"""A ros2_control robot as an mrrctl plant, through the Zenoh–ROS 2 bridge (zenoh-bridge-ros2dds).

The bridge puts a ROS 2 topic ``/ns/name`` on the Zenoh key ``ns/name``, payloads in CDR with the
4-byte encapsulation header. This adapter reads ``sensor_msgs/msg/JointState`` from the
joint_state_broadcaster (default ``/joint_states``), publishes it as mrrctl JointState in the
assembly's joint order, and turns each valid TorqueCommand into a ``std_msgs/msg/Float64MultiArray``
for a JointGroupEffortController (default ``/effort_controller/commands``) in that controller's joint
order. CDR is read and written by the ``rosbags`` typestore (ROS 2 Humble message definitions).

The robot's chain (its topology, services/topology_publisher.py) is configured, not discovered:
``--library NAME --modules ID,ID,...`` is published at start (ros2_control reports joints, not modules).

    python -m services.adapters.ros2 --robot NAME --joints a,b,c [--command-joints c,a,b] ...
"""
from __future__ import annotations

import argparse
import json
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

from services.bus import end_process, service_main, stop_on_signals
from services.plant_adapter import DEFAULT_WATCHDOG_PERIODS, PlantAdapter, log_stderr
from services.topology_publisher import TopologyPublisher
from shared.core.errors import InputError
from shared.runtime.deployment import DeploymentSpec

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
JOINT_STATE = "sensor_msgs/msg/JointState"
EFFORT_COMMAND = "std_msgs/msg/Float64MultiArray"
DEFAULT_STATE_TOPIC = "/joint_states"
DEFAULT_COMMAND_TOPIC = "/effort_controller/commands"
_TOPIC = re.compile(r"/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")
_Float64MultiArray = TYPESTORE.types[EFFORT_COMMAND]
_MultiArrayLayout = TYPESTORE.types["std_msgs/msg/MultiArrayLayout"]


def topic_key(topic: str) -> str:
    """The Zenoh key the bridge uses for a ROS 2 topic: the name without its leading slash."""
    if not isinstance(topic, str) or not _TOPIC.fullmatch(topic):
        raise InputError("ros2 topic", f"{topic!r} is not a ROS 2 topic name (e.g. /joint_states)")
    return topic.lstrip("/")


def _names(values, where: str) -> tuple[str, ...]:
    if not isinstance(values, (list, tuple)) or not values or not all(isinstance(v, str) and v for v in values):
        raise InputError(where, f"must be a non-empty list of joint names, got {values!r}")
    repeated = sorted({v for v in values if list(values).count(v) > 1})
    if repeated:
        raise InputError(where, f"joint name(s) {repeated} appear more than once")
    return tuple(values)


def joint_list(text: str, where: str = "--joints") -> tuple[str, ...]:
    """``a,b,c`` as joint names."""
    return _names([s.strip() for s in text.split(",")], where)


@dataclass(frozen=True)
class JointMap:
    """The ROS 2 names of the assembly's joints: a list in the assembly's joint order, or a map
    assembly joint name -> ROS name; neither: the assembly's own joint names (a library imported
    from the robot's URDF keeps the URDF joint names)."""

    names: tuple[str, ...] | None = None
    by_joint: dict[str, str] | None = None

    def resolve(self, joint_names: tuple[str, ...]) -> tuple[str, ...]:
        """The ROS names in the order of ``joint_names`` (the assembly's)."""
        if self.names is not None:
            if len(self.names) != len(joint_names):
                raise InputError("ros2 joint map", f"{len(self.names)} ROS joint names {list(self.names)} for the "
                                                   f"assembly's {len(joint_names)} joints {list(joint_names)}")
            return self.names
        if self.by_joint is not None:
            missing = [j for j in joint_names if j not in self.by_joint]
            if missing:
                raise InputError("ros2 joint map", f"no ROS name for the assembly joint(s) {missing}")
            return _names([self.by_joint[j] for j in joint_names], "ros2 joint map values")
        return tuple(joint_names)


def joint_map_from_file(path: str | Path) -> JointMap:
    """A JSON list (ROS names in the assembly's joint order) or object (assembly joint -> ROS name)."""
    where = f"ros2 joint map {Path(path).name}"
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(where, f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise InputError(where, f"not valid JSON: {e}") from None
    if isinstance(data, list):
        return JointMap(names=_names(data, where))
    if isinstance(data, dict):
        _names(list(data), f"{where} keys")
        _names(list(data.values()), f"{where} values")
        return JointMap(by_joint=dict(data))
    raise InputError(where, "must be a JSON list of ROS joint names or an object assembly joint -> ROS joint")


@dataclass(frozen=True)
class RosJoints:
    """The joints of one deployment on the ROS side: ROS names in the assembly's order, and for each
    entry of the effort controller's command the assembly joint index it carries."""

    names: tuple[str, ...]
    command_order: tuple[int, ...]


def ros_joints(names: tuple[str, ...], command_joints: tuple[str, ...] | None) -> RosJoints:
    order = names if command_joints is None else command_joints
    if sorted(order) != sorted(names):
        raise InputError("ros2 --command-joints", f"{list(order)} must be the mapped joints {list(names)} in the "
                                                  "effort controller's order")
    return RosJoints(names, tuple(names.index(j) for j in order))


def decode_joint_state(data: bytes) -> tuple[list[str], np.ndarray, np.ndarray, float]:
    """(names, positions, velocities, stamp in s) of a CDR sensor_msgs/msg/JointState."""
    try:
        msg = TYPESTORE.deserialize_cdr(bytes(data), JOINT_STATE)
    except Exception as e:  # rosbags raises struct / index / value / unicode errors on bad bytes
        raise InputError(f"ros2 {JOINT_STATE}", f"not valid CDR ({type(e).__name__}: {e})") from None
    return (list(msg.name), np.asarray(msg.position, dtype=float), np.asarray(msg.velocity, dtype=float),
            msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)


def state_in_order(names: list[str], position: np.ndarray, velocity: np.ndarray,
                   ros_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """q and qd of ``ros_names``, in that order, from a JointState listing joints in any order
    (extra joints ignored)."""
    where = f"ros2 {JOINT_STATE}"
    n = len(names)
    if position.shape != (n,) or velocity.shape != (n,):
        raise InputError(where, f"{n} names but {position.size} positions and {velocity.size} velocities "
                                "(both are needed for every joint)")
    index = {name: i for i, name in enumerate(names)}
    if len(index) != n:
        raise InputError(where, f"joint names repeated in {names}")
    missing = [j for j in ros_names if j not in index]
    if missing:
        raise InputError(where, f"joint(s) {missing} missing (the state names {names})")
    rows = [index[j] for j in ros_names]
    q, qd = position[rows], velocity[rows]
    bad = [ros_names[i] for i in np.flatnonzero(~(np.isfinite(q) & np.isfinite(qd)))]
    if bad:
        raise InputError(where, f"position or velocity of joint(s) {bad} not finite")
    return q, qd


def encode_effort_command(tau: np.ndarray, joints: RosJoints) -> bytes:
    """CDR Float64MultiArray of ``tau`` (assembly order) in the effort controller's joint order."""
    data = np.asarray(tau, dtype=float)[list(joints.command_order)]
    msg = _Float64MultiArray(layout=_MultiArrayLayout(dim=[], data_offset=0), data=data)
    return bytes(TYPESTORE.serialize_cdr(msg, EFFORT_COMMAND))


class Ros2Adapter:
    """The ROS 2 side of one robot on an mrrctl ``PlantAdapter`` (one Zenoh session for both: the
    bridge joins the mrrctl bus)."""

    def __init__(self, robot: str, joint_map: JointMap, *, state_topic: str = DEFAULT_STATE_TOPIC,
                 command_topic: str = DEFAULT_COMMAND_TOPIC, command_joints: tuple[str, ...] | None = None,
                 watchdog_periods: int = DEFAULT_WATCHDOG_PERIODS, chain: tuple[str, tuple[str, ...]] | None = None,
                 zenoh_config=None, zenoh_port: int | None = None, log=log_stderr):
        self.joint_map = joint_map
        self.command_joints = command_joints
        # with a list of names the joint order is known before any deployment
        self._initial = ros_joints(joint_map.names, command_joints) if joint_map.names is not None else None
        self.state_key, self.command_key = topic_key(state_topic), topic_key(command_topic)
        self.plant = PlantAdapter(robot, accept=self._accept, on_torque=self._send, watchdog_periods=watchdog_periods,
                                  zenoh_config=zenoh_config, zenoh_port=zenoh_port, log=log)
        session = self.plant.session
        self._command_pub = session.declare_publisher(self.command_key, express=True,
                                                      priority=zenoh.Priority.REAL_TIME)
        self._state_sub = session.declare_subscriber(self.state_key, self._ros_state)
        self.topology = TopologyPublisher(session, self.plant.keys, "ros2")
        if chain is not None:  # (library, module IDs) as configured
            self.topology.update(*chain)

    def close(self) -> None:
        self.plant.close(self._state_sub, self._command_pub, *self.topology.entities())

    def _accept(self, spec: DeploymentSpec) -> RosJoints:
        return ros_joints(self.joint_map.resolve(spec.model.joint_names), self.command_joints)

    def _joints(self) -> RosJoints | None:
        deployment = self.plant.deployment
        return self._initial if deployment is None else deployment.context

    def _ros_state(self, sample: zenoh.Sample) -> None:
        joints = self._joints()
        if joints is None:
            self.plant.report("no joint order", "ROS joint states ignored until a deployment names the joints")
            return
        try:
            names, position, velocity, stamp = decode_joint_state(sample.payload.to_bytes())
            q, qd = state_in_order(names, position, velocity, joints.names)
            self.plant.publish_state(q, qd, stamp)
            if self.plant.mode == "safe":
                self._send(self.plant.hold_torque(q, qd), joints)
        except InputError as e:  # a bad state, or a deployment switched in meanwhile
            self.plant.report(str(e), f"{e}; no state published, no command sent")

    def _send(self, tau: np.ndarray, joints: RosJoints) -> None:
        self._command_pub.put(encode_effort_command(tau, joints))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", required=True, help="robot name on the mrrctl bus (keys mrrctl/NAME/...)")
    names = p.add_mutually_exclusive_group()
    names.add_argument("--joints", metavar="A,B,C", help="ROS joint names in the assembly's joint order")
    names.add_argument("--joint-map", type=Path, metavar="FILE",
                       help="JSON: a list of ROS joint names in the assembly's order, or an object assembly "
                            "joint -> ROS joint (default: the assembly's joint names)")
    p.add_argument("--command-joints", metavar="A,B,C",
                   help="the effort controller's 'joints' parameter, if its order differs")
    p.add_argument("--state-topic", default=DEFAULT_STATE_TOPIC, help=f"default {DEFAULT_STATE_TOPIC}")
    p.add_argument("--command-topic", default=DEFAULT_COMMAND_TOPIC, help=f"default {DEFAULT_COMMAND_TOPIC}")
    p.add_argument("--watchdog", type=int, default=DEFAULT_WATCHDOG_PERIODS, metavar="N",
                   help=f"control periods without a valid command before the safe state "
                        f"(default {DEFAULT_WATCHDOG_PERIODS})")
    p.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (default: services.bus's)")
    p.add_argument("--modules", metavar="ID,ID,...",
                   help="the robot's module IDs, base first: published as its topology (needs --library)")
    p.add_argument("--library", metavar="NAME", help="the library of --modules (deploy/libraries/NAME)")


def module_chain(library: str | None, modules: str | None) -> tuple[str, tuple[str, ...]] | None:
    """``--library`` and ``--modules`` as a chain (both or neither)."""
    if (library is None) != (modules is None):
        raise InputError("--modules", "--modules and --library go together")
    if modules is None:
        return None
    ids = tuple(s.strip() for s in modules.split(","))
    if not all(ids):
        raise InputError("--modules", f"{modules!r} has an empty module ID")
    return library, ids


def run(args) -> int:
    if args.joints is not None:
        joint_map = JointMap(names=joint_list(args.joints))
    elif args.joint_map is not None:
        joint_map = joint_map_from_file(args.joint_map)
    else:
        joint_map = JointMap()
    command_joints = None if args.command_joints is None else joint_list(args.command_joints, "--command-joints")
    adapter = Ros2Adapter(args.robot, joint_map, state_topic=args.state_topic, command_topic=args.command_topic,
                          command_joints=command_joints, watchdog_periods=args.watchdog,
                          chain=module_chain(args.library, args.modules), zenoh_config=args.zenoh)
    log_stderr(f"ros2 adapter {args.robot}: ROS joint states from key {adapter.state_key!r}, effort commands "
            f"to {adapter.command_key!r}")
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        while not stop.wait(1.0):
            adapter.plant.log_dropped()
    finally:
        status = adapter.plant.status()
        adapter.close()
    log_stderr(f"ros2 adapter {args.robot}: stopped: {json.dumps(status)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return service_main("services.adapters.ros2", __doc__.splitlines()[0], add_arguments, run, argv)


if __name__ == "__main__":
    end_process(main())
