"""Faults with real processes on a real Zenoh bus: kill -9 of each service, the watchdogs on both sides
of the bus, safe stop and resume, torque-rate limits across recoveries, and a deployment whose
build fails half-way."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from bench.stalls import StallProbe
from services import bus
from services.compose import free_port
from services.controller.loop import ControllerService
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, DeploymentMsg, JointState, TorqueCommand, encode, flags_raised
from stacks import ROOT, SERVICE_RT_PRIORITY, STALL_TOLERANT, anchored_session, scenario_deployment, service_processes
from waiting import Collector, Recorder, wait_for, wait_http

RATE_HZ = 500.0  # the paper's rate (and the default)
PERIOD_S = 1.0 / RATE_HZ
PLANT_WATCHDOG_PERIODS = 20  # the default (the Franka Control Interface's 20 lost packets)
CONTROLLER_WATCHDOG_PERIODS = 15  # the controller's watchdog: 30 ms
# the controller reports a lost plant within its watchdog time, plus the longest stall of this machine
# (bench/stalls.py, run beside the test) in that time, plus the probe's threshold and the report's hop;
# seen by this test, whose subscriber stamps the arrivals under the normal scheduler, also plus the
# longest stall of a normal process (a second probe, at this test's priority) around them
PROBE_THRESHOLD_S = 0.005
REPORT_SLACK_S = 0.005
ASSEMBLY = "panda"  # its modules limit the torque rate (IMPROV modules give no rate limit)
RATE_LIMIT = 1000.0  # N m/s, the Panda library's dtau_max on every joint (Franka's)


def _deployment(dep_id: str) -> DeploymentMsg:
    return scenario_deployment(dep_id, ASSEMBLY, {"rate_hz": RATE_HZ, "watchdog_periods": CONTROLLER_WATCHDOG_PERIODS},
                               {"rate_hz": RATE_HZ, "watchdog_periods": PLANT_WATCHDOG_PERIODS})


@pytest.fixture
def stack(tmp_path):
    with service_processes(tmp_path) as s:
        yield s


@pytest.fixture
def probe():
    """The machine's stalls while the test runs: above the services' scheduling, and at this test's."""
    probes = StallProbe(SERVICE_RT_PRIORITY["services.controller"], PROBE_THRESHOLD_S), StallProbe(0, PROBE_THRESHOLD_S)
    try:
        yield probes
    finally:
        for p in probes:
            p.stop()


def _serve_deployment(stack, keys, msg: DeploymentMsg) -> tuple:
    """What config_api does for (re)starting services: a liveliness token and answers to deployment
    queries; the deployment is also published once the services are up."""
    data = encode(msg)
    queryable = stack.session.declare_queryable(keys.deployment, lambda q: q.reply(keys.deployment, data))
    token = stack.session.liveliness().declare_token(keys.alive("config_api"))
    for service in ("plant", "controller"):
        assert bus.wait_alive(stack.session, keys.alive(service), 40.0), f"{service} never came alive"
    stack.session.put(keys.deployment, data)
    return queryable, token


def _check_rate_limited(commands: list, dep_id: str) -> int:
    """Consecutive commands (arrival order) change each joint torque by at most rate x period per
    state seq between them (a command lost to this subscriber allows one more step); across a plant
    restart (seq back to 1) by at most one step. Returns the number of pairs checked."""
    mine = [c for _, c in commands if c.deployment_id == dep_id]
    step = RATE_LIMIT * PERIOD_S
    for a, b in zip(mine, mine[1:]):
        periods = b.seq - a.seq if b.seq > a.seq else 1
        assert np.all(np.abs(b.tau - a.tau) <= periods * step + 1e-9), (a.seq, b.seq, np.abs(b.tau - a.tau).max())
    return len(mine) - 1


def test_plant_killed_then_restarted(stack, probe):
    robot, keys = "f-plant", robot_keys("f-plant")
    plant = stack.plant(robot, "realtime", name="plant-1")
    stack.controller(robot, "realtime")
    states, diags = Recorder(stack.session, keys.state, JointState), Recorder(stack.session, keys.diagnostics, Diagnostics)
    commands = Recorder(stack.session, keys.command, TorqueCommand)
    entities = _serve_deployment(stack, keys, _deployment("dep-f"))
    try:
        before = wait_for(lambda: diags.last(lambda d: d.deployment_id == "dep-f" and d.mode == "hold"
                                             and d.cycles > 500), "control running")
        killed = time.perf_counter()
        stack.kill(plant)

        def faults_after_kill():  # a load stall before the kill may have tripped the watchdog already
            return [(t, d) for t, d in diags.timed() if d.mode == "fault" and t > killed]
        wait_for(faults_after_kill, "the fault")
        last_state = max(t for t, s in states.timed() if s.deployment_id == "dep-f")
        first_fault, fault = next((t, d) for t, d in faults_after_kill() if t >= last_state)
        assert flags_raised(before, fault).get("state_timeout") and fault.deployment_id == "dep-f"
        detection = first_fault - last_state
        above, beside = probe
        above.stop()
        beside.stop()
        watchdog = CONTROLLER_WATCHDOG_PERIODS * PERIOD_S
        stall = above.worst_within(last_state, first_fault)
        stamping = beside.worst_within(last_state - watchdog, first_fault) + PROBE_THRESHOLD_S  # this test's own
        limit = watchdog + stall + PROBE_THRESHOLD_S + REPORT_SLACK_S + stamping
        print(f"fault reported {detection * 1e3:.1f} ms after the last state (limit {limit * 1e3:.1f} ms: "
              f"the watchdog, a stall of {stall * 1e3:.1f} ms, this test's of {stamping * 1e3:.1f} ms, slack)")
        assert watchdog <= detection + REPORT_SLACK_S + stamping and detection <= limit, (detection, limit)
        # no command while the plant is gone
        silent_from = first_fault + 0.01
        wait_for(lambda: diags.timed()[-1][0] > silent_from + 0.3, "0.3 s of diagnostics without a plant")
        assert not [t for t, _ in commands.timed() if t > silent_from]
        assert diags.last().mode == "fault" and diags.last().cycles == fault.cycles

        restarted = time.perf_counter()
        stack.plant(robot, "realtime", name="plant-2")  # fetches the deployment from our queryable
        # back to holding within 0.01 rad: with the Panda's own torque-noise band (PANDA_BAND) its PID poles are at
        # 2.1 rad/s, so this takes a few seconds, not the 500 cycles it took at the IMPROV band's 7.4 rad/s
        recovered = wait_for(lambda: diags.last(lambda d: d.mode == "hold" and d.cycles > fault.cycles + 500
                                                and d.error_norm < 0.01), "control with the restarted plant")
        assert recovered.deployment_id == "dep-f"
        assert flags_raised(fault, recovered).get("state_recovered")
        assert _check_rate_limited(commands.timed(), "dep-f") > before.cycles
        # the command stream around the restart: the first commands ramp (no spike from the old posture)
        after = [c for t, c in commands.timed() if t > restarted]
        assert after[0].seq < 50  # the new plant counts from 1
    finally:
        for e in entities:
            e.undeclare()


def test_controller_killed_plant_stops_safely_and_resumes(stack):
    robot, keys = "f-ctrl", robot_keys("f-ctrl")
    stack.plant(robot, "realtime")
    controller = stack.controller(robot, "realtime", name="controller-1")
    states, commands = Recorder(stack.session, keys.state, JointState), Recorder(stack.session, keys.command, TorqueCommand)
    diags = Recorder(stack.session, keys.diagnostics, Diagnostics)
    entities = _serve_deployment(stack, keys, _deployment("dep-c"))
    try:
        wait_for(lambda: diags.last(lambda d: d.deployment_id == "dep-c" and d.cycles > 500), "control running")
        stack.kill(controller)
        safe = wait_for(lambda: states.last(lambda s: s.status == "safe_stop"), "the plant's safe stop")
        snapshot = states.timed()
        last_at, last_command = max((t, c.seq) for t, c in commands.timed() if c.deployment_id == "dep-c")
        first_safe_t, first_safe = next((t, s) for t, s in snapshot if s.status == "safe_stop")
        # the stale command was applied for at most 20 control periods after it arrived (the state after
        # them is safe); it may have arrived a period or two after its state, so count from the newest
        # state seen before it arrived
        arrived_after = max([s.seq for t, s in snapshot if t <= last_at] + [last_command])
        print(f"safe stop {first_safe.seq - last_command} periods after the last command's state, "
              f"{first_safe.seq - arrived_after} after its arrival")
        assert first_safe.seq - arrived_after <= PLANT_WATCHDOG_PERIODS + 1, (first_safe.seq, last_command,
                                                                             arrived_after)
        assert all(s.status == "ok" for _, s in snapshot if last_command < s.seq < first_safe.seq)
        assert safe.deployment_id == ""  # a safe plant serves no deployment
        # braking: the joints come to rest (measured qd noise sigma = 0.03 rad/s)
        wait_for(lambda: states.timed()[-1][0] > first_safe_t + 0.5, "0.5 s of states in the safe stop")
        late = [s for t, s in states.timed() if t > first_safe_t + 0.3]
        assert late and all(s.status == "safe_stop" for s in late)
        assert float(np.mean([np.abs(s.qd).mean() for s in late])) < 0.05
        # the explicit resume: the plant waits for commands again, and a new controller takes over
        env = {**stack.env}
        result = subprocess.run([sys.executable, "-m", "cli.main", "resume", "--robot", robot], cwd=ROOT,
                                env=env, capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stdout + result.stderr
        waiting = wait_for(lambda: states.last(lambda s: s.status == "waiting"), "the resumed plant waiting")
        assert waiting.deployment_id == "dep-c"
        stack.controller(robot, "realtime", name="controller-2")
        wait_for(lambda: states.last(lambda s: s.status == "ok" and s.seq > waiting.seq + 200), "control again")
        assert "resumed from the safe state" in stack.log(f"plant-{robot}")
    finally:
        for e in entities:
            e.undeclare()


def test_config_api_killed_control_continues(stack, tmp_path):
    robot, keys = "f-api", robot_keys("f-api")
    stack.plant(robot, "realtime")
    stack.controller(robot, "realtime")
    api_port = free_port()
    api = stack.start("config_api", "services.config_api", "--robot", robot, "--port", str(api_port),
                      "--db", str(tmp_path / "api.sqlite3"))
    commands = Recorder(stack.session, keys.command, TorqueCommand)
    diags = Recorder(stack.session, keys.diagnostics, Diagnostics)
    for service in ("plant", "controller", "config_api"):
        assert bus.wait_alive(stack.session, keys.alive(service), 40.0), f"{service} never came alive"
    wait_http(f"http://127.0.0.1:{api_port}/health", "config_api listening")
    # stall-tolerant watchdogs: what is shown is that control goes on, not how a machine stall ends
    tolerant = scenario_deployment("x", ASSEMBLY, {"rate_hz": RATE_HZ}, {"rate_hz": RATE_HZ})
    body = {**json.loads((ROOT / "deploy" / "assemblies" / f"{ASSEMBLY}.json").read_text()),
            "settings": tolerant.settings, "plant": tolerant.plant}
    answer = httpx.post(f"http://127.0.0.1:{api_port}/assemblies", json=body, timeout=60.0,
                        headers={"Authorization": f"Bearer {stack.token}"}).raise_for_status().json()
    dep_id = answer["deployment_id"]
    before = wait_for(lambda: diags.last(lambda d: d.deployment_id == dep_id and d.cycles > 500), "control running")
    stack.kill(api)
    killed = time.perf_counter()
    wait_for(lambda: commands.timed()[-1][0] > killed + 2.0, "commands for 2 s after the kill")
    window = [c for t, c in commands.timed() if killed < t <= killed + 2.0]
    # commands kept coming at the control rate (generous for a loaded machine), for the same deployment
    assert len(window) > 0.5 * 2.0 * RATE_HZ, len(window)
    assert {c.deployment_id for c in window} == {dep_id}
    gaps = np.diff([t for t, c in commands.timed() if killed < t <= killed + 2.0])
    assert gaps.max() < STALL_TOLERANT["watchdog_periods"] * PERIOD_S, gaps.max()
    later = [d for t, d in diags.timed() if t > killed]
    assert later and all(d.mode == "hold" and d.deployment_id == dep_id for d in later)
    at_kill = next(d for t, d in reversed(diags.timed()) if t <= killed)
    assert not flags_raised(at_kill, later[-1]).get("state_timeout")
    assert later[-1].cycles - before.cycles > 0.5 * 2.0 * RATE_HZ  # the loop kept cycling (loaded machine)


def test_failed_build_keeps_the_previous_deployment():
    """The controller keeps running the old deployment when the new one's build raises half-way
    (the model builds, the controller design refuses) or its data is bad: a real ControllerService on a
    real bus, with this test as the plant."""
    session, _ = anchored_session()  # holds its private port (no other test run shares it)
    keys = robot_keys("f-build")
    loop = ControllerService(session, "f-build", "lockstep")
    n = build_model(load_assembly(ASSEMBLY)).dof
    commands = Recorder(session, keys.command, TorqueCommand)
    seq = [0]

    def answered(dep_id: str) -> TorqueCommand:
        seq[0] += 1
        session.put(keys.state, encode(JointState(seq[0], seq[0] * PERIOD_S, np.zeros(n), np.zeros(n), dep_id)))
        return wait_for(lambda: commands.last(lambda c: c.seq == seq[0]), f"the command for state {seq[0]}")

    try:
        good = _deployment("dep-good")
        loop.build(encode(good))
        assert answered("dep-good").deployment_id == "dep-good"
        # disturbance_bound with 3 values for 7 joints: ControlSettings accepts it, make_deployment raises
        half_way = DeploymentMsg("dep-half", good.assembly, {**good.settings, "disturbance_bound": [1.0, 1.0, 1.0]},
                                 good.plant, 0.0)
        bad_data = DeploymentMsg("dep-bad", {**good.assembly, "modules": "none"}, good.settings, good.plant, 0.0)
        for msg in (half_way, bad_data):
            loop.build(encode(msg))
            command = answered("dep-good")
            assert loop.cycle.active.id == "dep-good" and command.deployment_id == "dep-good"
        assert loop.cycle.flag_counts["deployment_rejected"] == 2
        dropped = loop.cycle.dropped.get("deployment", 0)
        session.put(keys.state, encode(JointState(seq[0] + 1, 1.0, np.zeros(n), np.zeros(n), "dep-half")))
        wait_for(lambda: loop.cycle.dropped.get("deployment", 0) == dropped + 1,
                 "the refused deployment's state dropped")
    finally:
        loop.stop.set()
        bus.close_session(session, commands.sub, *loop.entities())


def test_after_a_stall_the_controller_answers_the_newest_state_only():
    """States that queued while the cycle was held up are not worked through: the newest valid
    one is answered, the older ones are counted as skipped and the invalid one as invalid."""
    session, _ = anchored_session()  # holds its private port (no other test run shares it)
    keys = robot_keys("f-stall")
    loop = ControllerService(session, "f-stall", "lockstep")
    n = build_model(load_assembly(ASSEMBLY)).dof
    commands = Recorder(session, keys.command, TorqueCommand)
    sent = Collector(session, keys.state, bytes)  # beside the controller's subscriber, in the same session
    taken, answer = [], loop.answer

    def answer_taken(states, arrival, invalid=0):  # what the cycle thread took, before it waits for the lock
        taken.append([s.seq for s in states])
        return answer(states, arrival, invalid)
    loop.answer = answer_taken

    def state(seq: int) -> bytes:
        return encode(JointState(seq, seq * PERIOD_S, np.zeros(n), np.zeros(n), "dep-s"))

    try:
        loop.build(encode(_deployment("dep-s")))
        session.put(keys.state, state(1))
        wait_for(lambda: commands.last(lambda c: c.seq == 1), "the command for state 1")
        with loop.lock:  # a stalled cycle: the cycle thread takes state 2, then waits
            session.put(keys.state, state(2))
            wait_for(lambda: taken[-1] == [2], "the cycle thread holding state 2")
            for data in (b"\xc1", state(3), state(4), state(5)):
                session.put(keys.state, data)
            wait_for(lambda: len(sent.items) == 6, "the states queued behind it delivered")
        wait_for(lambda: commands.last(lambda c: c.seq == 5), "the command for state 5")
        # (one publisher, in order: a command for 3 or 4 would have come before the one for 5)
        assert sorted({c.seq for _, c in commands.timed()}) == [1, 2, 5] and taken[-1] == [3, 4, 5]
        assert loop.cycle.dropped == {"skipped": 2, "invalid": 1}
    finally:
        loop.stop.set()
        bus.close_session(session, commands.sub, sent.sub, *loop.entities())


@pytest.mark.slow
def test_soak_bench_runs_briefly(tmp_path):
    """bench/soak.py end to end for a few seconds: two stacks, the API burst, the report's fields."""
    from bench.soak import ROBOTS, soak
    result = soak(5.0, tmp_path, watchdog_periods=100)
    assert all(result["alive"].values()), result["alive"]
    assert set(result["robots"]) == {robot for robot, _ in ROBOTS}
    assert all(r["cycles"] > 0 for r in result["robots"].values())
    assert result["watchdog_ms"] == pytest.approx(200.0)  # 100 periods at 500 Hz, both robots
    assert result["host_stalls"]["limit_ms"] == pytest.approx(200.0) and result["host_stalls"]["worst_ms"] >= 0
    a = result["robots"][ROBOTS[0][0]]
    assert a["states"] > 0 and 0 <= a["lost_in_transport_fraction"] <= a["lost_fraction"]
    assert set(result["api"]["post_invalid_assembly"]["status"]) == {"422"}
    assert all(m["growth_mb"] is not None for m in result["memory"].values())
