"""The controller service's paths around its cycle (tests/test_cycle.py has the cycle's own logic):
a real ControllerService with its builder, watchdog and diagnostics threads on a private bus, this
test as the plant. Its state watchdog trips and the named trajectory resumes after the recovery; an
exception in the cycle faults the service (no command, diagnostics and log say so) until the next
deployment; the watchdog pauses while another robot is built; missed deadlines are counted on the
realtime clock only."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services import bus, cycle_host as host
from services.controller.loop import ControllerService
from shared.model.assembly import load_assembly
from shared.model.robot import build_model, rest_configuration
from shared.runtime.cycle import SETTLE_S
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, TorqueCommand, TrajectoryRequest, encode, flags_raised
from stacks import STALL_TOLERANT, PrivateBus, scenario_deployment
from waiting import Recorder, wait_for

FAST = {"mc_samples": 50}
PERIOD_S = 1.0 / 500.0  # the scenario's rate
TIMEOUT_S = STALL_TOLERANT["watchdog_periods"] * PERIOD_S  # the controller's state watchdog: 0.5 s


class Rig:
    """A ControllerService on a private bus and this test as its plant (states in, commands out)."""

    def __init__(self, robot: str, clock: str):
        self.bus = PrivateBus()
        self.keys = robot_keys(robot)
        self.service = ControllerService(self.bus.session, robot, clock)
        self.service.start()
        self.commands = Recorder(self.bus.session, self.keys.command, TorqueCommand)
        self.diagnostics = Recorder(self.bus.session, self.keys.diagnostics, Diagnostics)
        self.seq, self.t, self.q, self.dep_id = 0, 0.0, None, ""

    def deploy(self, dep_id: str, assembly: str = "paper-1") -> None:
        """Built as the builder thread builds it, then a plant of that robot from seq 1."""
        self.service.build(encode(scenario_deployment(dep_id, assembly, FAST)))
        self.restart_plant(dep_id, assembly)

    def restart_plant(self, dep_id: str, assembly: str = "paper-1") -> None:
        self.seq, self.t, self.dep_id = 0, 0.0, dep_id
        self.q = rest_configuration(build_model(load_assembly(assembly)).limits)

    def publish(self) -> int:
        self.seq += 1
        self.t += PERIOD_S
        n = self.q.size
        self.put_at = time.perf_counter()
        self.bus.session.put(self.keys.state, encode(JointState(self.seq, self.t, self.q, np.zeros(n), self.dep_id)))
        return self.seq

    def answered(self) -> TorqueCommand:
        """One state, and the command answering it."""
        mark = len(self.commands.timed())  # (a restarted plant's seqs repeat the earlier ones)
        seq, dep_id = self.publish(), self.dep_id
        return wait_for(lambda: next((c for c in self.commands.items[mark:] if c.seq == seq
                                      and c.deployment_id == dep_id), None), f"the command for state {seq} of {dep_id!r}")

    def fault(self, after: float) -> tuple[float, Diagnostics]:
        """(arrival, the first diagnostics in fault that arrived after perf_counter time ``after``)."""
        return wait_for(lambda: next(((t, d) for t, d in self.diagnostics.timed() if t > after and d.mode == "fault"),
                                     None), "diagnostics in fault")

    def close(self) -> None:
        self.service.join()
        bus.close_session(self.bus.session, self.commands.sub, self.diagnostics.sub, *self.service.entities())
        self.bus.session = None
        self.bus.close()


@pytest.fixture
def rig(request):
    r = Rig(f"cp-{request.node.name[5:25].replace('_', '-')}", getattr(request, "param", "lockstep"))
    try:
        yield r
    finally:
        r.close()


def answered_unless_stalled(rig) -> str | None:
    """One state answered: the cycle's mode then, or None if this test (the plant) stalled past the
    watchdog (the trip is then right: checked)."""
    rig.answered()
    mode = rig.service.cycle.mode
    if mode == "fault":
        assert time.perf_counter() - rig.put_at >= TIMEOUT_S, "a watchdog trip without a stall of its plant"
        return None
    return mode


def recovered_and_resumed(rig, dep_id: str) -> bool:
    """A restarted plant: held for SETTLE_S of plant time, then the trajectory again; False if a stall of
    this test tripped the watchdog on the way."""
    rig.restart_plant(dep_id)
    while rig.t < SETTLE_S:
        mode = answered_unless_stalled(rig)
        if mode is None:
            return False
        assert mode == "hold"
    while (mode := answered_unless_stalled(rig)) != "trajectory":
        if mode is None:
            return False
        assert mode == "hold" and rig.t < SETTLE_S + 1.0, (mode, rig.t)
    return True


def test_after_the_watchdog_recovers_the_named_trajectory_runs_again(rig):
    rig.deploy("dep-w")
    rig.answered()
    rig.bus.session.put(rig.keys.trajectory, encode(TrajectoryRequest("named", "paper")))
    wait_for(lambda: rig.answered() and rig.service.cycle.mode == "trajectory", "the named trajectory running")
    silent = rig.put_at  # no more states: the watchdog thread trips TIMEOUT_S after the last one arrived
    at, fault = rig.fault(silent)
    assert fault.flag_counts["state_timeout"] == 1 and fault.deployment_id == "dep-w"
    assert at - silent >= TIMEOUT_S
    # a restarted plant: seq and time from the start again; it holds for SETTLE_S of plant time, then
    # resumes what ran (again from a restart if this test, the plant, stalled past the watchdog meanwhile)
    assert any(recovered_and_resumed(rig, "dep-w") for _ in range(3)), "three stalls in a row tripped the watchdog"
    assert rig.service.cycle.request == TrajectoryRequest("named", "paper")
    wait_for(lambda: rig.diagnostics.last(lambda d: flags_raised(fault, d).get("state_recovered")), "the recovery flag")


def test_an_exception_in_the_cycle_faults_the_service_until_the_next_deployment(rig, capsys):
    rig.deploy("dep-x")
    rig.answered()

    def broken(*_):
        raise ZeroDivisionError("a bug")
    with rig.service.lock:
        rig.service.cycle.active.controller.step = broken
    before = time.perf_counter()
    seq = rig.publish()
    _, fault = rig.fault(before)
    assert fault.deployment_id == "dep-x"
    rig.publish()  # still in fault: no command for this one either
    n = rig.q.size  # a state of the wrong joint count after it: once it is counted, the one before was taken
    rig.bus.session.put(rig.keys.state, encode(JointState(rig.seq + 1, rig.t, np.zeros(n + 1), np.zeros(n + 1),
                                                          "dep-x")))
    wait_for(lambda: rig.service.cycle.dropped.get("dof") == 1, "the states after the fault taken")
    assert not [c for c in rig.commands.items if c.seq >= seq] and rig.service.cycle.mode == "fault"
    assert "controller: fault in the control cycle: ZeroDivisionError: a bug" in capsys.readouterr().err
    rig.deploy("dep-y")  # a new deployment builds a new controller: commands again
    assert rig.answered().deployment_id == "dep-y" and rig.service.cycle.mode == "hold"


def test_the_watchdog_pauses_while_another_robot_is_built(rig, monkeypatch):
    rig.deploy("dep-a")
    rig.answered()
    started, release = threading.Event(), threading.Event()
    real_build = host.build_deployment

    def slow_build(spec):  # the plant reloads meanwhile: no states
        started.set()
        assert release.wait(30)
        return real_build(spec)
    monkeypatch.setattr(host, "build_deployment", slow_build)
    looked, check = [], rig.service.cycle.check_watchdog

    def check_and_note(now):  # the times the watchdog thread looked at
        result = check(now)
        looked.append(now)
        return result
    monkeypatch.setattr(rig.service.cycle, "check_watchdog", check_and_note)
    builder = threading.Thread(target=rig.service.build, args=(encode(scenario_deployment("dep-b", "paper-2", FAST)),))
    builder.start()
    try:
        assert started.wait(30)
        rig.answered()  # the cycle has taken the announcement (the inbox is applied at each cycle)
        quiet_from = rig.put_at  # no state from here on
        wait_for(lambda: looked and looked[-1] > quiet_from + 3 * TIMEOUT_S, "the watchdog looking 3 watchdog times on")
        assert rig.service.cycle.trips == 0 and rig.service.cycle.mode == "hold"
    finally:
        release.set()
        builder.join(60)
    rig.restart_plant("dep-b", "paper-2")
    assert rig.answered().tau.size == 6
    at, fault = rig.fault(rig.put_at)  # the new robot's states stop: the watchdog is armed again
    assert fault.flag_counts["state_timeout"] == 1 and at - rig.put_at >= TIMEOUT_S and rig.service.cycle.trips == 1


@pytest.mark.parametrize("rig", ["realtime", "lockstep"], indirect=True)
def test_missed_deadlines_are_counted_by_the_realtime_service_only(rig):
    rig.deploy("dep-d")
    for _ in range(5):
        rig.answered()
    time.sleep(25 * PERIOD_S)  # on purpose: the next state comes 25 periods late
    rig.answered()
    missed = rig.service.cycle.missed_deadlines
    if rig.service.cycle.realtime:
        assert missed >= 1
    else:
        assert missed == 0
    assert wait_for(lambda: rig.diagnostics.last(lambda d: d.cycles == 6)).missed_deadlines == missed
