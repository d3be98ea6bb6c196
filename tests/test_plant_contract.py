"""The plant contract (docs/plant-contract.md), the same checks against every plant: the MuJoCo
simulator (services.plant_sim, both clocks), the ROS 2 adapter (this test plays the Zenoh-ROS 2
bridge: CDR JointState in, CDR Float64MultiArray efforts out, via the rosbags typestore) and the
Franka adapter (a synthetic robot at the FrankaIO boundary). Each plant runs in this process on a
real private Zenoh bus and is driven one control period at a time by the test (no wall-clock pacing,
no sleeps): the torque-rate limit, the watchdog with its safe state and resume, and the refusal of
bad commands, counted by reason. The Panda assembly has finite torque-rate limits (1000 N m/s), so
the rate limit is real: 1 N m per period at 1 kHz."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from services.adapters import franka
from services.adapters.franka import FrankaAdapter
from services.adapters.ros2 import JointMap, Ros2Adapter
from services.plant_sim import loop as plant_sim
from shared.model.assembly import load_assembly
from shared.model.plant_spec import PlantSpec
from shared.model.robot import build_model
from shared.sim.plant import Plant
from shared.wire.messages import DeploymentMsg, JointState, ResumeRequest, TorqueCommand, encode
from stacks import PrivateBus
from waiting import Collector, Recorder, wait_for

RATE_HZ = 1000.0  # a Franka arm runs at 1 kHz only
PANDA = load_assembly("panda")
MODEL = build_model(PANDA)
LIMIT = MODEL.limits.torque  # 87 N m (joints 1-4), 12 N m (5-7)
RATE_STEP = MODEL.limits.torque_rate / RATE_HZ  # 1 N m per period
N = franka.DEFAULT_WATCHDOG_PERIODS
Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])  # the Panda's ready posture
ROS = get_typestore(Stores.ROS2_HUMBLE)
FAST_POLL_S = 0.002
CLOCKS = ("sim-realtime", "sim-lockstep", "ros2", "franka")


# --- the robots behind the adapters --------------------------------------------------------------
class RecordingPlant(Plant):
    """The MuJoCo plant, recording the torque each step really applied."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.applied: list[np.ndarray] = []

    def step(self, tau):
        super().step(tau)
        self.applied.append(np.array(self.applied_torque))


@dataclass
class Duration:
    seconds: float

    def to_sec(self) -> float:
        return self.seconds


@dataclass
class SyntheticState:
    q: list
    dq: list
    tau_J_d: list
    time: Duration


@dataclass
class SyntheticFranka:
    """Stand-in for FrankaIO: one state per read (1 ms apart); ``tau_J_d`` is the last torque written,
    as the robot reports it; gravity is libfranka's (added by the robot)."""

    gravity_vector: np.ndarray
    state: SyntheticState
    torque_control: bool = False
    sent: list = field(default_factory=list)

    def read(self):
        self.state.time.seconds += 1e-3
        return self.state

    def gravity(self, state) -> np.ndarray:
        return self.gravity_vector

    def start_torque_control(self) -> None:
        self.torque_control = True

    def write(self, tau: np.ndarray) -> None:
        self.sent.append(np.array(tau))
        self.state.tau_J_d = list(tau)

    def finish(self) -> None:
        self.torque_control = False

    def stop(self) -> None:
        pass


FRANKA_GRAVITY = np.array([0.0, -20.0, 0.0, 5.0, 0.0, 0.5, 0.0])


def ros_joint_state(sec: int) -> bytes:
    msg = ROS.types["sensor_msgs/msg/JointState"](
        header=ROS.types["std_msgs/msg/Header"](stamp=ROS.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=0),
                                                frame_id=""),
        name=list(MODEL.joint_names), position=Q.copy(), velocity=np.zeros(7), effort=np.array([], dtype=float))
    return bytes(ROS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


# --- one rig per plant: the same driver interface -------------------------------------------------
class Rig:
    """A plant on a private bus, the test as its controller. ``period()``: one control period of the
    robot; ``applied``: the torques the robot got, in the assembly's order; ``before``: what it applied
    before any command; ``max_step``: the rate limit per period the plant applies."""

    lockstep = False  # publishes a state only in answer to a command
    advances_while_waiting = True  # a new state every period before the first command, too
    before = np.zeros(7)
    max_step = RATE_STEP

    def __init__(self, bus: PrivateBus, adapter):
        self.bus, self.adapter, self.keys = bus, adapter, adapter.keys
        self.states = Recorder(bus.session, self.keys.state, JointState)
        s = bus.session
        self.pubs = SimpleNamespace(deployment=s.declare_publisher(self.keys.deployment),
                                    command=s.declare_publisher(self.keys.command),
                                    resume=s.declare_publisher(self.keys.resume))
        wait_for(lambda: all(p.matching_status.matching for p in vars(self.pubs).values())
                 and adapter._state_pub.matching_status.matching, "the adapter and the test to meet")

    def close(self) -> None:
        self.states.close()

    def period(self) -> None:
        raise NotImplementedError

    @property
    def applied(self) -> list:
        raise NotImplementedError

    def deploy(self, deployment_id: str) -> None:
        self.pubs.deployment.put(encode(DeploymentMsg(deployment_id, PANDA.to_dict(), {"rate_hz": RATE_HZ})))
        wait_for(lambda: (d := self.adapter.deployment) is not None and d.id == deployment_id, "the deployment")

    def _arrived(self) -> JointState | None:
        last, got = self.adapter.last_state, self.states.last()
        same = (last is not None and got is not None and got.seq == last.seq
                and (got.deployment_id, got.status) == (last.deployment_id, last.status))
        return got if same else None

    def seen(self) -> JointState | None:
        """The latest state the plant published as it arrived on the bus (None if it was lost)."""
        try:
            return wait_for(self._arrived, "the latest state on the bus", timeout_s=1.0, poll_s=FAST_POLL_S)
        except AssertionError:
            return None

    def fresh_state(self) -> JointState:
        """One period, then the latest state the plant published, as it arrived on the bus (a sample
        lost on a loaded machine: one more period)."""
        for _ in range(5):
            self.period()
            state = self.seen()
            if state is not None:
                return state
        raise AssertionError("no state of the plant arrives on the bus")

    def send(self, seq: int, tau, deployment_id: str) -> None:
        self.pubs.command.put(encode(TorqueCommand(seq, np.asarray(tau, dtype=float), deployment_id)))

    def command(self, seq: int, tau, deployment_id: str) -> None:
        """A valid command, and wait until the plant took it."""
        self.send(seq, tau, deployment_id)
        wait_for(lambda: self.adapter.gate.last_command_seq == seq, "the command taken", timeout_s=5.0,
                 poll_s=FAST_POLL_S)

    def applied_after(self, count: int) -> np.ndarray:
        """Drive the robot until it applied a torque beyond the first ``count``; that torque."""
        wait_for(lambda: len(self.applied) > count, "the torque applied", timeout_s=5.0, poll_s=FAST_POLL_S)
        return self.applied[-1]


class SimRig(Rig):
    advances_while_waiting = False  # the physics waits for the first command; the state is re-published

    def __init__(self, bus, clock: str, monkeypatch):
        monkeypatch.setattr(plant_sim, "Plant", RecordingPlant)
        self.lockstep = clock == "lockstep"
        self.log: list[str] = []
        self.sim = plant_sim.SimPlant("sim-arm", clock, PlantSpec(), zenoh_port=bus.port, log=self.log.append)
        super().__init__(bus, self.sim.adapter)

    def period(self) -> None:
        self.sim.cycle()

    @property
    def applied(self) -> list:
        robot = self.sim.robot
        return [] if robot is None else robot.plant.applied

    def applied_after(self, count: int) -> np.ndarray:
        if not self.lockstep:
            self.period()  # the next period applies the command (zero-order hold)
        return super().applied_after(count)

    def close(self) -> None:
        super().close()
        self.sim.close()


class RosRig(Rig):
    def __init__(self, bus):
        self.log: list[str] = []
        self.ros = Ros2Adapter("ros-arm", JointMap(), zenoh_port=bus.port, log=self.log.append)
        self.efforts = Collector(bus.session, "effort_controller/commands",
                                 lambda data: np.array(ROS.deserialize_cdr(data, "std_msgs/msg/Float64MultiArray").data))
        self.joint_states = bus.session.declare_publisher("joint_states")
        self.sec = 0
        super().__init__(bus, self.ros.plant)
        wait_for(lambda: self.joint_states.matching_status.matching and self.ros._command_pub.matching_status.matching,
                 "the bridge's topics")

    def period(self) -> None:
        """The bridge delivers one ROS joint state; the adapter publishes it (a sample lost on a
        loaded machine: the next one)."""
        for _ in range(5):
            self.sec += 1
            sec = self.sec
            self.joint_states.put(ros_joint_state(sec))
            try:
                wait_for(lambda: (s := self.adapter.last_state) is not None and s.time == sec, "the ROS state taken",
                         timeout_s=1.0, poll_s=FAST_POLL_S)
                return
            except AssertionError:
                continue
        raise AssertionError("the ROS adapter takes no joint state")

    @property
    def applied(self) -> list:
        return self.efforts.items

    def close(self) -> None:
        super().close()
        self.efforts.close()
        self.ros.close()


class FrankaRig(Rig):
    before = FRANKA_GRAVITY  # the robot compensates gravity itself before torque control starts
    max_step = np.minimum(RATE_STEP, franka.FRANKA_MAX_TORQUE_RATE * franka.FRANKA_PERIOD_S)  # libfranka's

    def __init__(self, bus):
        self.log: list[str] = []
        self.io = SyntheticFranka(FRANKA_GRAVITY.copy(), SyntheticState(list(Q), [0.0] * 7, [0.0] * 7, Duration(0.0)))
        self.franka = FrankaAdapter("fr-arm", self.io, control="networked", zenoh_port=bus.port, log=self.log.append)
        super().__init__(bus, self.franka.plant)

    def period(self) -> None:
        self.franka.cycle()

    @property
    def applied(self) -> list:
        return [sent + FRANKA_GRAVITY for sent in self.io.sent]  # the robot adds its gravity

    def applied_after(self, count: int) -> np.ndarray:
        for _ in range(3):  # the first command starts torque control, and is written the period after
            if len(self.applied) > count:
                break
            self.period()
        return super().applied_after(count)

    def close(self) -> None:
        super().close()
        self.franka.close()


@pytest.fixture(params=CLOCKS)
def rig(request, monkeypatch):
    bus = PrivateBus()
    kind = request.param
    if kind.startswith("sim-"):
        r = SimRig(bus, kind.removeprefix("sim-"), monkeypatch)
    elif kind == "ros2":
        r = RosRig(bus)
    else:
        r = FrankaRig(bus)
    try:
        yield r
    finally:
        r.close()
        bus.close()


# --- the contract ----------------------------------------------------------------------------------
def test_torque_rate_limit_and_torque_limit_hold(rig):
    assert np.all(rig.max_step <= RATE_STEP) and np.all(rig.max_step >= RATE_STEP * (1 - 1e-5))
    rig.deploy("d-rate")
    far = 3.0 * LIMIT
    steps = int(np.ceil(LIMIT.min() / rig.max_step.min())) + 2  # long enough for the wrist to reach its limit
    for target in [far] * steps + [-far]:
        state = rig.fresh_state()
        count = len(rig.applied)
        last = rig.applied[-1] if count else np.array(rig.before, dtype=float)  # when the command arrives
        rig.command(state.seq, target, "d-rate")
        u = rig.applied_after(count)
        expected = np.clip(target, last - rig.max_step, last + rig.max_step)  # the rate limit ...
        expected = np.clip(expected, -LIMIT, LIMIT)  # ... and the torque limit
        np.testing.assert_allclose(u, expected, rtol=0, atol=1e-9)
    applied = np.array([rig.before, *rig.applied])
    assert np.all(np.abs(applied) <= LIMIT + 1e-9)  # every period: within the limits ...
    assert np.all(np.abs(np.diff(applied, axis=0)) <= rig.max_step + 1e-9)  # ... and the rate limit
    assert np.any(np.all(applied[:, 4:] == LIMIT[4:], axis=1))  # the wrist held at its torque limit
    np.testing.assert_allclose(applied[-1] - applied[-2], -rig.max_step, rtol=0, atol=1e-9)  # then back


def test_watchdog_takes_the_plant_to_its_safe_state_and_a_resume_leaves_it(rig):
    rig.deploy("d-wd")
    state = rig.fresh_state()
    count = len(rig.applied)
    rig.command(state.seq, rig.before, "d-wd")
    rig.applied_after(count)
    if rig.lockstep:  # no state goes out without a command: the wall-clock watchdog
        wait_for(lambda: rig.period() or rig.adapter.mode == "safe", "the wall-clock watchdog", timeout_s=5.0)
        # (the command's arrival, on the clock the adapter stamps commands with)
        assert time.monotonic() - rig.adapter.gate.last_command_time >= plant_sim.LOCKSTEP_WATCHDOG_MIN_S
    else:
        while rig.adapter.status()["seq"] - state.seq < N:  # N periods without a command: still running
            assert rig.adapter.mode == "running"
            rig.period()
            rig.seen()  # one at a time, as a robot does
        assert rig.adapter.mode == "running"
        rig.period()  # one too many
    assert rig.adapter.mode == "safe" and rig.adapter.status()["trips"] == 1
    first_safe = rig.adapter.status()["seq"]  # the state published as it tripped (lockstep: the first brake)
    assert first_safe - state.seq <= N + 1
    if not rig.lockstep:
        assert first_safe - state.seq == N + 1
    safe = rig.fresh_state()
    seen = {s.seq: s for s in rig.states.items}
    assert first_safe in seen or safe.seq > first_safe
    assert all((s.deployment_id, s.status) == ("d-wd", "ok") for seq, s in seen.items() if state.seq < seq < first_safe)
    assert all((s.deployment_id, s.status) == ("", "safe_stop") for seq, s in seen.items() if seq >= first_safe)
    assert (safe.deployment_id, safe.status) == ("", "safe_stop")
    assert any("safe state: no valid command" in line for line in rig.log)
    for _ in range(N):  # the plant keeps publishing (and braking or holding) in the safe state
        rig.period()
    assert rig.adapter.mode == "safe"
    rig.send(safe.seq, rig.before, "d-wd")
    wait_for(lambda: rig.adapter.status()["dropped"].get("safe_state") == 1, "the refusal in the safe state")
    rig.pubs.resume.put(encode(ResumeRequest("contract test")))
    wait_for(lambda: rig.adapter.mode == "waiting", "the resume")
    resumed = rig.fresh_state()
    assert (resumed.deployment_id, resumed.status) == ("d-wd", "waiting")
    rig.send(state.seq + 1, rig.before, "d-wd")  # answers a state from before the trip: stale
    rig.command(resumed.seq, rig.before, "d-wd")
    assert rig.adapter.mode == "running"
    assert rig.adapter.status()["dropped"] == {"safe_state": 1, "stale": 1}
    assert any("resumed from the safe state by the operator (contract test)" in line for line in rig.log)


def test_bad_commands_are_refused_and_counted_by_reason(rig):
    rig.deploy("d-bad")
    first = rig.fresh_state()
    expected = {"deployment_id": 1, "dof": 1, "seq_ahead": 1, "invalid": 1, "seq_repeated": 1}
    if rig.advances_while_waiting:  # (the simulator waits in place: its stale case is in the watchdog test)
        for _ in range(N):  # waiting: the watchdog is not armed
            rig.period()
            rig.seen()
        rig.send(first.seq, rig.before, "d-bad")  # N periods old
        expected["stale"] = 1
    state = rig.fresh_state()
    rig.send(state.seq, rig.before, "another-deployment")
    rig.send(state.seq, np.zeros(6), "d-bad")
    rig.send(state.seq + 1, rig.before, "d-bad")
    rig.pubs.command.put(msgpack.packb({"v": 1, "type": "torque_command", "seq": state.seq, "deployment_id": "d-bad",
                                        "tau": [float("nan")] + [0.0] * 6}))
    assert rig.adapter.mode == "waiting" and rig.applied == []
    rig.command(state.seq, rig.before, "d-bad")
    rig.send(state.seq, rig.before, "d-bad")
    wait_for(lambda: rig.adapter.status()["dropped"] == expected,
             f"the refusals counted as {expected}, got {rig.adapter.status()['dropped']}", timeout_s=5.0)
    assert rig.adapter.mode == "running" and rig.adapter.gate.last_command_seq == state.seq
