"""The Franka adapter up to the robot: the real pylibfranka module and a real bus; the robot itself
is a stand-in for ``FrankaIO`` serving synthetic robot states (pylibfranka's RobotState has no
constructor without a robot), which is the hardware boundary."""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from types import SimpleNamespace

import msgpack
import numpy as np
import pylibfranka
import pytest

from services.adapters import franka
from services.adapters.franka import FrankaAdapter, franka_torque, robot_state
from services.bus import Mailbox, fetch_into
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.wire.messages import (Diagnostics, DeploymentMsg, JointState, ResumeRequest, Topology, TorqueCommand,
                                  decode, encode)
from stacks import PANDA_BAND, PrivateBus
from waiting import Recorder, wait_for

PANDA_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # N m, the Panda's datasheet
RATE = np.full(7, 1000.0)  # N m/s
STEP = 0.999999  # libfranka kMaxTorqueRate (1000 - 1e-3 N m/s) times 1 ms


@dataclass
class Duration:
    seconds: float

    def to_sec(self) -> float:
        return self.seconds


@dataclass
class SyntheticState:
    """The pylibfranka RobotState attributes the adapter reads."""

    q: list
    dq: list
    tau_J_d: list
    time: Duration


@dataclass
class SyntheticFranka:
    """Stand-in for FrankaIO: one state per read (1 ms apart); records what the adapter sends."""

    gravity_vector: np.ndarray
    state: SyntheticState
    torque_control: bool = False
    sent: list = field(default_factory=list)
    events: list = field(default_factory=list)
    fail_with: Exception | None = None

    def read(self):
        if self.fail_with is not None:
            raise self.fail_with
        self.state.time.seconds += 1e-3
        return self.state

    def gravity(self, state) -> np.ndarray:
        return self.gravity_vector

    def start_torque_control(self) -> None:
        self.torque_control = True
        self.events.append("start")

    def write(self, tau: np.ndarray) -> None:
        assert self.torque_control
        self.sent.append(np.array(tau))

    def finish(self) -> None:
        self.torque_control = False
        self.events.append("finish")

    def stop(self) -> None:
        self.events.append("stop")


GRAVITY = np.array([0.0, -20.0, 0.0, 5.0, 0.0, 0.0, 0.0])
Q = [0.1, -0.4, 0.2, -2.0, 0.3, 1.6, 0.7]
DQ = [0.01, -0.02, 0.0, 0.03, 0.0, 0.0, -0.01]


@pytest.fixture
def rig():
    """(bus, stand-in robot, adapter, states seen on the bus); the bus session is the anchor, so it
    closes first."""
    bus = PrivateBus()
    io = SyntheticFranka(GRAVITY.copy(), SyntheticState(list(Q), list(DQ), [0, 0, 0, 0, 0, 0, 0.5], Duration(0.0)))
    log = []
    adapter = FrankaAdapter("fr1", io, control="networked", zenoh_port=bus.port, log=log.append)
    keys = adapter.plant.keys
    states = Recorder(bus.session, keys.state, JointState)
    pubs = SimpleNamespace(deployment=bus.session.declare_publisher(keys.deployment),
                           command=bus.session.declare_publisher(keys.command))
    wait_for(lambda: pubs.deployment.matching_status.matching and pubs.command.matching_status.matching)

    def first_state():  # until the adapter knows of our subscriber, its states go nowhere
        adapter.cycle()
        return states.items
    wait_for(first_state, poll_s=0.02)
    wait_for(lambda: states.items[-1].seq == adapter.plant.status()["seq"])  # the latest one is in
    rig = SimpleNamespace(bus=bus, io=io, adapter=adapter, states=states, pubs=pubs, log=log, keys=keys)
    yield rig
    states.close()
    bus.close()
    adapter.close()


def _deploy(rig, deployment_id: str, assembly: str = "panda", rate_hz: float = 1000.0) -> None:
    rig.pubs.deployment.put(encode(DeploymentMsg(deployment_id, load_assembly(assembly).to_dict(),
                                                 {"rate_hz": rate_hz})))


def _deployed(rig, deployment_id: str) -> None:
    _deploy(rig, deployment_id)
    wait_for(lambda: rig.adapter.plant.deployment is not None and rig.adapter.plant.deployment.id == deployment_id)


def _command(rig, tau, deployment_id: str) -> None:
    """Send a command for the latest state, as the controller would, and wait until it is taken."""
    rig.adapter.cycle()
    state = wait_for(lambda: rig.states.items and rig.states.items[-1].seq == rig.adapter.plant.status()["seq"]
                     and rig.states.items[-1])
    before = rig.adapter.plant.gate.last_command_seq
    rig.pubs.command.put(encode(TorqueCommand(state.seq, np.asarray(tau, float), deployment_id)))
    wait_for(lambda: rig.adapter.plant.gate.last_command_seq > before)


def test_the_arm_reports_its_fixed_seven_joint_chain(rig):
    """Its topology, answered to a late joiner's query: the panda assembly's modules."""
    box = Mailbox()
    fetch_into(rig.bus.session, rig.keys.topology, box)
    topology = decode(wait_for(lambda: box.take(0.1), "the topology answer"), Topology)
    panda = load_assembly("panda")
    assert (topology.seq, topology.library, topology.modules, topology.source) == (
        1, "panda", list(panda.modules), "franka")
    assert build_model(panda).dof == 7


def test_state_is_published_with_the_deployment_echo(rig):
    first = rig.states.items[-1]  # published before any deployment
    _deployed(rig, "panda-1")
    rig.adapter.cycle()
    second = wait_for(lambda: rig.states.items[-1].seq > first.seq and rig.states.items[-1])
    assert (first.deployment_id, first.status) == ("", "waiting")
    assert (second.seq, second.deployment_id, second.status) == (first.seq + 1, "panda-1", "waiting")
    np.testing.assert_array_equal(second.q, Q)
    np.testing.assert_array_equal(second.qd, DQ)
    assert second.time == pytest.approx(second.seq * 1e-3)  # one synthetic state per millisecond
    assert rig.io.events == [] and rig.io.sent == []  # no command yet: the robot is left alone


def test_command_goes_out_without_gravity_and_rate_limited(rig):
    _deployed(rig, "panda-1")
    _command(rig, [0.3, -19.6, 2.0, 5.5, 20.0, -0.2, 0.0], "panda-1")
    rig.adapter.cycle()
    assert rig.io.events == ["start"] and rig.io.sent == []  # torque control starts, commands next period
    rig.adapter.cycle()
    # joint 5: 20 clipped to 12 N m; then minus gravity, then within 1 N m of tau_J_d (0, ..., 0.5)
    np.testing.assert_allclose(rig.io.sent[0], [0.3, 0.4, STEP, 0.5, STEP, -0.2, 0.0], rtol=0, atol=1e-12)


def test_stale_command_ends_torque_control_and_only_a_fresh_deployment_resumes(rig):
    _deployed(rig, "panda-1")
    _command(rig, np.zeros(7), "panda-1")
    for _ in range(franka.DEFAULT_WATCHDOG_PERIODS):  # 20 periods since the command: still held
        rig.adapter.cycle()
    assert rig.io.torque_control and rig.adapter.plant.mode == "running"
    assert wait_for(lambda: rig.states.items[-1].seq == rig.adapter.plant.status()["seq"]
                    and rig.states.items[-1]).status == "ok"
    writes = len(rig.io.sent)
    rig.adapter.cycle()  # the 21st period without a command
    assert rig.adapter.plant.mode == "safe" and rig.io.events == ["start", "finish"]
    assert len(rig.io.sent) == writes  # the stale command was not written again
    for _ in range(5):
        rig.adapter.cycle()
    assert len(rig.io.sent) == writes and rig.io.events == ["start", "finish"]
    assert any("safe state" in line for line in rig.log)
    try:
        last = wait_for(lambda: rig.states.items[-1].seq == rig.adapter.plant.status()["seq"] and rig.states.items[-1], timeout_s=3)
    except AssertionError:
        raise AssertionError(([s.seq for s in rig.states.items], rig.adapter.plant.status()))
    assert (last.deployment_id, last.status) == ("", "safe_stop")  # the safe state runs no deployment
    rig.pubs.command.put(encode(TorqueCommand(last.seq, np.zeros(7), "panda-1")))
    wait_for(lambda: rig.adapter.plant.status()["dropped"].get("safe_state"))
    _deployed(rig, "panda-2")
    assert rig.adapter.plant.mode == "waiting"
    _command(rig, np.zeros(7), "panda-2")
    rig.adapter.cycle()
    rig.adapter.cycle()
    assert rig.io.events == ["start", "finish", "start"] and len(rig.io.sent) == writes + 1


def test_explicit_resume_leaves_the_safe_state(rig):
    _deployed(rig, "panda-1")
    _command(rig, np.zeros(7), "panda-1")
    for _ in range(franka.DEFAULT_WATCHDOG_PERIODS + 1):
        rig.adapter.cycle()
    assert rig.adapter.plant.mode == "safe" and not rig.io.torque_control
    rig.bus.session.put(rig.keys.resume, encode(ResumeRequest("checked the arm")))
    wait_for(lambda: rig.adapter.plant.mode == "waiting")
    assert any("resumed from the safe state by the operator (checked the arm)" in line for line in rig.log)
    assert not rig.adapter.plant.resume()  # not in the safe state any more
    _command(rig, np.zeros(7), "panda-1")  # the same deployment again
    assert (rig.states.items[-1].deployment_id, rig.states.items[-1].status) == ("panda-1", "waiting")
    rig.adapter.cycle()
    assert rig.adapter.plant.mode == "running" and rig.io.events == ["start", "finish", "start"]


def test_nan_command_is_refused_on_decode(rig):
    _deployed(rig, "panda-1")
    rig.adapter.cycle()
    seq = rig.adapter.plant.status()["seq"]
    raw = msgpack.packb({"v": 1, "type": "torque_command", "seq": seq, "tau": [float("nan")] + [0.0] * 6,
                         "deployment_id": "panda-1"})
    rig.pubs.command.put(raw)
    wait_for(lambda: rig.adapter.plant.status()["dropped"].get("invalid") == 1)
    for _ in range(3):
        rig.adapter.cycle()
    assert rig.adapter.plant.mode == "waiting" and rig.io.events == [] and rig.io.sent == []
    assert any("tau[0]" in line for line in rig.log)


def test_deployments_the_arm_cannot_run_are_refused(rig):
    _deploy(rig, "six-joints", assembly="paper-5", rate_hz=1000.0)
    wait_for(lambda: sum("deployment refused" in line for line in rig.log) == 1)
    _deploy(rig, "slow", rate_hz=500.0)
    wait_for(lambda: sum("deployment refused" in line for line in rig.log) == 2)
    assert "6 joints" in " ".join(rig.log) and "500 Hz" in " ".join(rig.log)
    assert rig.adapter.plant.deployment is None and rig.adapter.plant.mode == "idle"


def test_robot_error_stops_the_robot_and_sends_nothing_more(rig):
    _deployed(rig, "panda-1")
    _command(rig, np.zeros(7), "panda-1")
    rig.adapter.cycle()
    rig.adapter.cycle()
    writes = len(rig.io.sent)
    rig.io.fail_with = pylibfranka.NetworkException("libfranka: UDP receive: Timeout")
    assert rig.adapter.run(threading.Event()) == 1
    assert rig.io.events[-1] == "stop" and len(rig.io.sent) == writes
    assert any("NetworkException" in line and "Timeout" in line for line in rig.log)


def test_co_located_controller_answers_each_state_within_its_period():
    """The default: the control cycle runs in the adapter; a deployment arrives over the bus, and each
    state read is answered and its torque written in the same period; command and diagnostics are
    published on the usual keys."""
    bus = PrivateBus()
    io = SyntheticFranka(GRAVITY.copy(), SyntheticState(list(Q), list(DQ), [0.0] * 7, Duration(0.0)))
    log = []
    adapter = FrankaAdapter("fr2", io, zenoh_port=bus.port, log=log.append)
    keys = adapter.plant.keys
    commands = Recorder(bus.session, keys.command, TorqueCommand)
    diagnostics = Recorder(bus.session, keys.diagnostics, Diagnostics)
    deployment = bus.session.declare_publisher(keys.deployment)
    try:
        wait_for(lambda: deployment.matching_status.matching)
        deployment.put(encode(DeploymentMsg("panda-c", load_assembly("panda").to_dict(),
                                            {"rate_hz": 1000.0, "watchdog_periods": 250, **PANDA_BAND})))

        def written():
            adapter.cycle()
            return io.sent
        wait_for(written, "the first torque written", poll_s=0.001)
        for _ in range(50):
            writes = len(io.sent)
            adapter.cycle()
            assert len(io.sent) == writes + 1  # read, answered and written in one period
        seq = adapter.plant.status()["seq"]
        assert wait_for(lambda: commands.last(lambda c: c.seq == seq), "the last command on the bus").tau.shape == (7,)
        assert {c.deployment_id for c in commands.items} == {"panda-c"}
        wait_for(lambda: diagnostics.last(lambda d: d.deployment_id == "panda-c" and d.cycles >= 50), "diagnostics")
        assert adapter.plant.status()["dropped"] == {} and adapter.plant.mode == "running"
        for tau in io.sent:
            assert np.all(np.isfinite(tau)) and np.all(np.abs(tau + GRAVITY) <= PANDA_LIMITS + 1e-9)
    finally:
        commands.close()
        diagnostics.close()
        bus.close()
        adapter.close()


def test_franka_torque_keeps_the_total_within_the_limit_first():
    # joint 1 was commanded beyond its limit (tau_J_d + g = 13.5 > 12): the limit wins over the rate
    sent = franka_torque(np.array([12.0]), np.array([11.5]), np.array([2.0]), np.array([12.0]), np.array([1000.0]))
    np.testing.assert_allclose(sent, [0.5], rtol=0, atol=1e-12)
    slow = franka_torque(np.array([5.0]), np.array([0.0]), np.array([0.0]), np.array([12.0]), np.array([200.0]))
    np.testing.assert_allclose(slow, [0.2], rtol=0, atol=1e-12)  # the model's 200 N m/s over 1 ms
    with pytest.raises(InputError, match="franka torque"):
        franka_torque(np.array([np.nan]), np.array([0.0]), np.array([0.0]), np.array([12.0]), np.array([1000.0]))


def test_robot_state_conversion_checks_every_field():
    q, dq, tau_d, t = robot_state(SyntheticState(list(Q), list(DQ), [0.0] * 7, Duration(1.25)))
    np.testing.assert_array_equal(q, Q)
    assert t == 1.25 and dq.shape == tau_d.shape == (7,)
    with pytest.raises(InputError, match="state.dq"):
        robot_state(SyntheticState(list(Q), [np.nan] * 7, [0.0] * 7, Duration(0.0)))
    with pytest.raises(InputError, match="state.q"):
        robot_state(SyntheticState(Q[:6], list(DQ), [0.0] * 7, Duration(0.0)))


def test_without_a_robot_the_real_bindings_fail_cleanly(capsys):
    args = SimpleNamespace(robot="fr1", address="127.0.0.1", no_realtime=True, watchdog=20, zenoh=None)
    assert franka.run(args) == 1  # pylibfranka: connection to the FCI refused
    assert "cannot connect to 127.0.0.1" in capsys.readouterr().err
