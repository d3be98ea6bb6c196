"""The ROS 2 adapter as a real process on a private bus; this test plays the Zenoh–ROS 2 bridge
(CDR JointState on ``joint_states``, CDR Float64MultiArray read from ``effort_controller/commands``,
made and read with the rosbags typestore) and the controller (TorqueCommand on the mrrctl key)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from services.adapters.ros2 import JointMap, main
from services.bus import Mailbox, fetch_into, open_session, wait_alive
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.sim.mjcf import mjcf_string
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, JointState, Topology, TorqueCommand, decode, encode
from stacks import free_port
from waiting import Collector, Recorder, wait_for

ROOT = Path(__file__).resolve().parents[1]
ROS = get_typestore(Stores.ROS2_HUMBLE)
ROBOT = "ros-arm"
# paper-1's joints (21_joint_1, 21_joint_2, 22_joint_1, 22_joint_2) as the ROS side names them
ASSEMBLY_ORDER = ["shoulder", "upper", "elbow", "wrist"]
CONTROLLER_ORDER = ["elbow", "shoulder", "wrist", "upper"]  # the effort controller's 'joints' parameter
PAPER_1 = ["1", "21", "4", "22"]  # its module IDs, as configured (ros2_control does not report modules)
TORQUE_LIMIT = 75.504  # N m, every paper-1 joint (IMPROV modules 21 and 22)


def ros_joint_state(names, position, velocity, sec: int) -> bytes:
    msg = ROS.types["sensor_msgs/msg/JointState"](
        header=ROS.types["std_msgs/msg/Header"](stamp=ROS.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=0),
                                                frame_id=""),
        name=list(names), position=np.asarray(position, float), velocity=np.asarray(velocity, float),
        effort=np.array([], dtype=float))
    return bytes(ROS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def effort_values(data: bytes) -> list[float]:
    return ROS.deserialize_cdr(data, "std_msgs/msg/Float64MultiArray").data.tolist()


# the bridge's order differs from the assembly's and has an extra joint
STATE_NAMES = ["gripper", "wrist", "elbow", "upper", "shoulder"]
STATE_Q = {"gripper": 0.04, "wrist": -0.4, "elbow": 0.3, "upper": -0.2, "shoulder": 0.1}
STATE_QD = {"gripper": 0.0, "wrist": 0.04, "elbow": -0.03, "upper": 0.02, "shoulder": 0.01}


def valid_state(sec: int, moving: bool = True) -> bytes:
    return ros_joint_state(STATE_NAMES, [STATE_Q[n] for n in STATE_NAMES],
                           [STATE_QD[n] if moving else 0.0 for n in STATE_NAMES], sec)


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    """The adapter process (started first: it holds the bus anchor, so it can leave quickly) and the
    test's session with collectors on the mrrctl state and the ROS effort command keys."""
    port = free_port()
    err_path = tmp_path_factory.mktemp("ros2") / "adapter.log"
    err = open(err_path, "w")
    env = {**os.environ, "MRRCTL_ZENOH_PORT": str(port), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "services.adapters.ros2", "--robot", ROBOT,
                             "--joints", ",".join(ASSEMBLY_ORDER),
                             "--command-joints", ",".join(CONTROLLER_ORDER),
                             "--library", "improv", "--modules", ",".join(PAPER_1)],
                            cwd=ROOT, env=env, stdout=err, stderr=subprocess.STDOUT)
    wait_for(lambda: "effort commands to" in err_path.read_text() or proc.poll() is not None, timeout_s=60.0)
    session = open_session(port=port)
    keys = robot_keys(ROBOT)
    rig = SimpleNamespace(proc=proc, session=session, keys=keys, log=err_path, sec=0,
                          states=Recorder(session, keys.state, JointState),
                          efforts=Collector(session, "effort_controller/commands", effort_values))
    rig.deployments = session.declare_publisher(keys.deployment)
    try:
        assert wait_alive(session, keys.alive("plant"), 30.0), err_path.read_text()
        wait_for(lambda: rig.deployments.matching_status.matching)
        yield rig
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
        rig.states.close()
        rig.efforts.close()
        session.close()
        err.close()
    assert code == 0, err_path.read_text()
    assert "stopped:" in err_path.read_text()


def _log(rig) -> str:
    return rig.log.read_text()


def _publish_until_state(rig, make, deployment_id: str) -> JointState:
    """Publish ROS states (``make(sec)``) until the adapter's mrrctl state for one echoes ``deployment_id``."""
    def published():
        rig.sec += 1
        rig.session.put("joint_states", make(rig.sec))
        sent = rig.sec
        try:
            return wait_for(lambda: next((s for s in rig.states.items if s.time == sent
                                          and s.deployment_id == deployment_id), None), timeout_s=0.2)
        except AssertionError:
            return None
    return wait_for(published, timeout_s=20.0, poll_s=0.0)


def _deploy(rig, deployment_id: str, assembly: str = "paper-1") -> None:
    rig.deployments.put(encode(DeploymentMsg(deployment_id, load_assembly(assembly).to_dict(), {})))


def test_states_in_assembly_order_and_commands_in_the_controllers_order(ros):
    _deploy(ros, "d1")
    state = _publish_until_state(ros, valid_state, "d1")
    np.testing.assert_array_equal(state.q, [STATE_Q[n] for n in ASSEMBLY_ORDER])
    np.testing.assert_array_equal(state.qd, [STATE_QD[n] for n in ASSEMBLY_ORDER])
    tau = {"shoulder": 1.0, "upper": -2.0, "elbow": 3.0, "wrist": 80.0}  # the wrist's is beyond its limit
    before = len(ros.efforts.items)  # (another test's safe state may have sent hold efforts before d1)
    ros.session.put(ros.keys.command, encode(TorqueCommand(state.seq, np.array([tau[n] for n in ASSEMBLY_ORDER]),
                                                           "d1")))
    wait_for(lambda: len(ros.efforts.items) > before, "the effort command")
    expected = [float(np.clip(tau[n], -TORQUE_LIMIT, TORQUE_LIMIT)) for n in CONTROLLER_ORDER]
    np.testing.assert_allclose(ros.efforts.items[before:], [expected], rtol=0, atol=1e-12)


def test_without_commands_the_watchdog_holds_the_arm_against_gravity(ros):
    _deploy(ros, "d-watchdog")
    state = _publish_until_state(ros, lambda sec: valid_state(sec, moving=False), "d-watchdog")
    before = len(ros.efforts.items)
    ros.session.put(ros.keys.command, encode(TorqueCommand(state.seq, np.zeros(4), "d-watchdog")))
    wait_for(lambda: len(ros.efforts.items) > before)
    commanded = len(ros.efforts.items)
    for _ in range(25):  # no command for these: the 21st is one too many
        ros.sec += 1
        ros.session.put("joint_states", valid_state(ros.sec, moving=False))
    wait_for(lambda: next((s for s in ros.states.items if s.seq > state.seq and s.deployment_id == ""), None))
    # the 21st state without a command is the safe state, echoing no deployment, and the 20 before are not
    # (states are dropped rather than queued under load: one this test's subscription lost is only missing here)
    seen = [(s.seq - state.seq, s.deployment_id) for s in ros.states.items if s.seq >= state.seq]
    assert all((dep == "") == (after >= 21) and dep in ("", "d-watchdog") for after, dep in seen), seen
    assert "no valid command for 20 control periods" in _log(ros)
    model = build_model(load_assembly("paper-1"))
    mj = mujoco.MjModel.from_xml_string(mjcf_string(model))
    data = mujoco.MjData(mj)
    data.qpos[:] = [STATE_Q[n] for n in ASSEMBLY_ORDER]
    mujoco.mj_forward(mj, data)  # at rest qfrc_bias is the gravity torque
    gravity = dict(zip(ASSEMBLY_ORDER, data.qfrc_bias))
    holds = wait_for(lambda: ros.efforts.items[commanded:])
    try:
        holds = wait_for(lambda: len(ros.efforts.items) >= commanded + 5 and ros.efforts.items[commanded:], timeout_s=2.0)
    except AssertionError:  # (one lost to this test's subscription)
        holds = ros.efforts.items[commanded:]
    assert 1 <= len(holds) <= 5, holds
    for hold in holds:  # one per state from the 21st on, none for the 20 before
        np.testing.assert_allclose(hold, [gravity[n] for n in CONTROLLER_ORDER], rtol=0, atol=1e-9)


def test_bad_ros_states_give_a_clear_error_and_no_state(ros):
    _deploy(ros, "d2")
    _publish_until_state(ros, valid_state, "d2")
    ros.sec += 1
    bad = ros.sec
    missing = [n for n in STATE_NAMES if n != "elbow"]
    ros.session.put("joint_states", ros_joint_state(missing, [STATE_Q[n] for n in missing],
                                                    [STATE_QD[n] for n in missing], bad))
    ros.session.put("joint_states", ros_joint_state(STATE_NAMES, [0.0] * 4, [0.0] * 5, bad))
    ros.session.put("joint_states", b"\x00\x01\x00\x00\x07")
    _publish_until_state(ros, valid_state, "d2")  # the adapter has read the bad ones by now
    assert not [s for s in ros.states.items if s.time == bad]
    log = _log(ros)
    assert "joint(s) ['elbow'] missing" in log
    assert "5 names but 4 positions and 5 velocities" in log
    assert "not valid CDR" in log


def test_bad_commands_and_unmappable_deployments_send_nothing(ros):
    _deploy(ros, "d3")
    state = _publish_until_state(ros, valid_state, "d3")
    before = len(ros.efforts.items)
    ros.session.put(ros.keys.command, encode(TorqueCommand(state.seq, np.ones(3), "d3")))  # 3 torques, 4 joints
    ros.session.put(ros.keys.command, encode(TorqueCommand(state.seq, np.ones(4), "not-deployed")))
    ros.session.put(ros.keys.command, encode(TorqueCommand(state.seq, np.full(4, 2.0), "d3")))
    wait_for(lambda: len(ros.efforts.items) > before)
    assert len(ros.efforts.items) == before + 1
    np.testing.assert_array_equal(ros.efforts.items[-1], [2.0] * 4)
    _deploy(ros, "six-joints", assembly="paper-2")
    wait_for(lambda: "deployment refused" in _log(ros))
    assert "4 ROS joint names ['shoulder', 'upper', 'elbow', 'wrist'] for the assembly's 6 joints" in _log(ros)
    _publish_until_state(ros, valid_state, "d3")  # still running the deployment it could map


def test_the_configured_module_list_is_the_robots_topology(ros):
    box = Mailbox()
    fetch_into(ros.session, ros.keys.topology, box)  # a late joiner's query
    topology = decode(wait_for(lambda: box.take(0.1), "the topology answer"), Topology)
    assert (topology.seq, topology.library, topology.modules, topology.source) == (1, "improv", PAPER_1, "ros2")


def test_joint_maps_and_arguments_name_what_is_wrong(tmp_path, capsys):
    joints = ("a_1", "a_2")
    assert JointMap(by_joint={"a_1": "j1", "a_2": "j2"}).resolve(joints) == ("j1", "j2")
    assert JointMap().resolve(joints) == joints  # the assembly's (URDF) names
    with pytest.raises(InputError, match=r"no ROS name for the assembly joint\(s\) \['a_2'\]"):
        JointMap(by_joint={"a_1": "j1"}).resolve(joints)
    assert main(["--robot", ROBOT, "--joints", "a,b,c", "--command-joints", "a,b"]) == 2
    assert "must be the mapped joints ['a', 'b', 'c']" in capsys.readouterr().err
    assert main(["--robot", ROBOT, "--joints", "a,b,a"]) == 2
    assert "['a'] appear more than once" in capsys.readouterr().err
    bad_map = tmp_path / "map.json"
    bad_map.write_text(json.dumps({"a_1": "j1", "a_2": "j1"}))
    assert main(["--robot", ROBOT, "--joint-map", str(bad_map)]) == 2
    assert "['j1'] appear more than once" in capsys.readouterr().err
    assert main(["--robot", ROBOT, "--state-topic", "/joint states"]) == 2
    assert "not a ROS 2 topic name" in capsys.readouterr().err
    assert main(["--robot", ROBOT, "--modules", "1,21"]) == 2
    assert "--modules and --library go together" in capsys.readouterr().err
    assert main(["--robot", ROBOT, "--library", "improv", "--modules", "1,,21"]) == 2
    assert "has an empty module ID" in capsys.readouterr().err
