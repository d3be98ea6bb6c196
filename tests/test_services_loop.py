"""plant_sim and controller as real processes on a real Zenoh bus (loopback, a private port per test)."""
from __future__ import annotations

import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest

from services import bus
from stacks import ROOT, SCENARIO, ServiceProcesses, free_port, scenario_deployment, stop_and_check
from waiting import RECORDERS, TIMEOUT_S, Recorder, wait_for
from shared.model.assembly import load_assembly
from shared.model.robot import build_model, rest_configuration
from shared.runtime.motion import named_trajectory, scenario_trajectories
from shared.sim.simulation import run as simulate
from shared.wire.keys import robot_keys
from shared.wire.messages import (Diagnostics, DeploymentMsg, JointState, ReferenceSetpoint, TorqueCommand,
                                  TrajectoryRequest, encode, flags_raised)



def _model(name: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # IMPROV module 7's inertia warning
        return build_model(load_assembly(name))


@pytest.fixture(autouse=True)
def every_message_decodes():
    RECORDERS.clear()
    yield
    errors = [e for r in RECORDERS for e in r.errors]
    assert not errors, f"undecodable messages from the services: {errors[:3]}"


@pytest.fixture
def port():
    return free_port()


@pytest.fixture
def stack(port, tmp_path):
    s = ServiceProcesses(port, tmp_path)
    try:
        yield s
    finally:
        stop_and_check(s)


@pytest.fixture
def session(port):
    sess = bus.open_session(port=port)
    try:
        yield sess
    finally:
        bus.close_session(sess)


def _alive(session, robot: str, *services: str):
    keys = robot_keys(robot)
    for service in services:
        assert bus.wait_alive(session, keys.alive(service), TIMEOUT_S), f"{service} of {robot!r} never came alive"


def _diag_of(diags: Recorder, dep_id: str, mode: str | None = None, min_time: float = -1.0):
    return wait_for(lambda: diags.last(lambda d: d.deployment_id == dep_id and (mode is None or d.mode == mode)
                                       and d.time >= min_time),
                    f"diagnostics of {dep_id!r} in mode {mode!r} at t >= {min_time}")


def _first_of(diags: Recorder, dep_id: str, mode: str) -> Diagnostics:
    """The first diagnostics received of ``dep_id`` in ``mode``."""
    return next(d for d in diags.items if d.deployment_id == dep_id and d.mode == mode)


def _mean_error(diags: Recorder, dep_id: str, t_from: float, t_to: float) -> float:
    errors = [d.error_norm for d in diags.items if d.deployment_id == dep_id and d.mode == "trajectory"
              and t_from <= d.time <= t_to]
    assert len(errors) >= 5, f"only {len(errors)} diagnostics between t = {t_from} and {t_to}"
    return float(np.mean(errors))


def _trajectory_start(diag: Diagnostics, assembly: str) -> float:
    """The plant time at which the named trajectory began: ``diag``'s time less the trajectory time
    whose q_d it reports (diagnostics come at a wall-clock rate, so a lockstep plant that runs several
    times real time has advanced by up to a few tenths of a second between two of them)."""
    model = _model(assembly)
    trajectory = named_trajectory("paper", model, rest_configuration(model.limits), scenario_trajectories())
    taus = np.arange(0.0, 2.0, 1e-3)
    gaps = np.linalg.norm(trajectory.sample_many(taus).q - np.asarray(diag.q_d), axis=-1)
    return diag.time - float(taus[int(np.argmin(gaps))])


def _offline_error(assembly: str, t_from: float, t_to: float) -> float:
    """Mean tracking error norm of the same setup simulated in one process (shared.sim.simulation)."""
    model = _model(assembly)
    trajectory = named_trajectory("paper", model, rest_configuration(model.limits), scenario_trajectories())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = simulate(load_assembly(assembly), SCENARIO.plant, SCENARIO.control, trajectory, t_to, "robust")
    window = (result.t >= t_from) & (result.t <= t_to)
    return float(result.error_norm[window].mean())


def _check_commands_echo_states(states: Recorder, commands: Recorder, dep_id: str, dof: int):
    """Lockstep: every command echoes the seq of a state of its deployment, and every state but the
    newest was answered (the plant advances only on the answer). 1 % slack for samples lost to us."""
    state_seqs = {s.seq for s in states.items if s.deployment_id == dep_id}
    mine = [c for c in commands.items if c.deployment_id == dep_id]
    command_seqs = {c.seq for c in mine}
    assert len(command_seqs) > 50
    assert len(command_seqs - state_seqs) <= 0.01 * len(command_seqs), "commands answering no state"
    assert len(state_seqs - command_seqs - {max(state_seqs)}) <= 0.01 * len(state_seqs), "unanswered states"
    limit = _limits_by_dof[dof]
    for c in mine:
        assert c.tau.shape == (dof,) and np.all(np.isfinite(c.tau)) and np.all(np.abs(c.tau) <= limit)


_limits_by_dof = {6: _model("paper-5").limits.torque, 4: _model("paper-1").limits.torque}


def test_lockstep_tracking_then_redeploy_to_fewer_joints(stack, session):
    robot, keys = "solo", robot_keys("solo")
    stack.plant(robot)
    stack.controller(robot)
    states, commands = Recorder(session, keys.state, JointState), Recorder(session, keys.command, TorqueCommand)
    diags = Recorder(session, keys.diagnostics, Diagnostics)
    _alive(session, robot, "plant", "controller")
    assert wait_for(lambda: diags.last(), "idle diagnostics").mode == "idle"

    session.put(keys.deployment, encode(scenario_deployment("dep-5", "paper-5")))
    held = _diag_of(diags, "dep-5", "hold", min_time=0.3)
    assert held.dof == 6 and len(held.q) == 6
    _check_commands_echo_states(states, commands, "dep-5", 6)

    session.put(keys.trajectory, encode(TrajectoryRequest("named", name="paper")))
    _diag_of(diags, "dep-5", "trajectory")
    t0 = _trajectory_start(_first_of(diags, "dep-5", "trajectory"), "paper-5")
    _diag_of(diags, "dep-5", "trajectory", min_time=t0 + 3.0)
    service = _mean_error(diags, "dep-5", t0 + 1.0, t0 + 3.0)
    offline = _offline_error("paper-5", 1.0, 3.0)
    # the service measures ||q_d - q|| on noisy q (sigma_q = 4e-4 rad on 6 joints: ~1e-3 rad)
    assert service < 0.02
    assert 0.5 * offline < service < 1.5 * offline + 1e-3, (service, offline)

    session.put(keys.deployment, encode(scenario_deployment("dep-1", "paper-1")))
    first = _diag_of(diags, "dep-1")
    assert first.dof == 4
    assert wait_for(lambda: states.last(lambda s: s.deployment_id == "dep-1"), "states of dep-1").q.shape == (4,)
    # hold at the new robot's position, then the named trajectory resumes on it
    resumed = _diag_of(diags, "dep-1", "trajectory")
    _diag_of(diags, "dep-1", "trajectory", min_time=resumed.time + 2.0)
    assert _mean_error(diags, "dep-1", resumed.time + 0.5, resumed.time + 2.0) < 0.01
    _check_commands_echo_states(states, commands, "dep-1", 4)
    assert not [c for c in commands.items if c.deployment_id == "dep-1" and c.tau.size != 4]


def test_two_robots_share_one_bus_without_crosstalk(stack, session):
    # robot "a" on the realtime clock, robot "b" in lockstep, both under their own keys
    stack.plant("a", "realtime")
    stack.controller("a", "realtime")
    stack.plant("b", "lockstep")
    stack.controller("b", "lockstep")
    ka, kb = robot_keys("a"), robot_keys("b")
    cmd_a, cmd_b = Recorder(session, ka.command, TorqueCommand), Recorder(session, kb.command, TorqueCommand)
    diag_a, diag_b = Recorder(session, ka.diagnostics, Diagnostics), Recorder(session, kb.diagnostics, Diagnostics)
    _alive(session, "a", "plant", "controller")
    _alive(session, "b", "plant", "controller")
    session.put(ka.deployment, encode(scenario_deployment("dep-a", "paper-1")))
    session.put(kb.deployment, encode(scenario_deployment("dep-b", "paper-5")))
    wait_for(lambda: diag_a.last(lambda d: d.deployment_id == "dep-a" and d.cycles > 300), "robot a running")
    wait_for(lambda: diag_b.last(lambda d: d.deployment_id == "dep-b" and d.cycles > 300), "robot b running")
    assert {c.deployment_id for c in cmd_a.items} == {"dep-a"}
    assert {c.tau.size for c in cmd_a.items} == {4}
    assert {c.deployment_id for c in cmd_b.items} == {"dep-b"}
    assert {c.tau.size for c in cmd_b.items} == {6}
    for d in (diag_a.last(), diag_b.last()):
        # no state of the other robot ever reached this controller
        assert "dof" not in d.dropped and "deployment" not in d.dropped, d.dropped
        assert d.mode == "hold" and d.error_norm < 0.01
    assert diag_a.last().loop_us_p50 > 0
    # re-tune robot b (same assembly, new settings): its plant relabels without a rebuild
    retuned = scenario_deployment("dep-b2", "paper-5")
    retuned = DeploymentMsg(retuned.id, retuned.assembly, {**retuned.settings, "kappa_init": 60.0}, retuned.plant,
                            0.0)
    cycles_b = diag_b.last().cycles
    session.put(kb.deployment, encode(retuned))
    wait_for(lambda: diag_b.last(lambda d: d.deployment_id == "dep-b2" and d.cycles > cycles_b + 300),
             "robot b running the re-tuned deployment")
    assert "relabelled" in stack.log("plant-b") and stack.log("plant-b").count("running 'paper-5'") == 1
    assert diag_a.last().deployment_id == "dep-a"


def test_streamed_reference_followed_and_out_of_limit_refused(stack, session):
    robot, keys = "stream", robot_keys("stream")
    stack.plant(robot)
    stack.controller(robot)
    diags = Recorder(session, keys.diagnostics, Diagnostics)
    _alive(session, robot, "plant", "controller")
    session.put(keys.deployment, encode(scenario_deployment("dep-s", "paper-1")))
    held = _diag_of(diags, "dep-s", "hold", min_time=0.5)
    limits = _model("paper-1").limits
    target = np.array(held.q_d)
    target[0] += 0.05  # rad: a small step of joint 1
    zero = np.zeros(4)
    publisher = session.declare_publisher(keys.reference)
    stop = threading.Event()

    def stream():
        seq = 0
        while not stop.is_set():
            publisher.put(encode(ReferenceSetpoint(seq, target, zero, zero)))
            seq += 1
            time.sleep(0.005)

    streamer = threading.Thread(target=stream)
    streamer.start()
    try:
        first = _diag_of(diags, "dep-s", "stream")
        followed = _diag_of(diags, "dep-s", "stream", min_time=first.time + 1.5)
    finally:
        stop.set()
        streamer.join()
    np.testing.assert_allclose(followed.q_d, target, atol=1e-12)
    assert abs(followed.q[0] - target[0]) < 5e-3, (followed.q[0], target[0])
    # the stream stopped: back to holding where it ended
    fallback = _diag_of(diags, "dep-s", "hold", min_time=followed.time)
    np.testing.assert_allclose(fallback.q_d, target, atol=1e-12)
    assert flags_raised(followed, fallback).get("stream_timeout")

    beyond = target.copy()
    beyond[1] = limits.position_upper[1] + 0.1
    for seq in range(5):
        publisher.put(encode(ReferenceSetpoint(seq, beyond, zero, zero)))
    refused = wait_for(lambda: diags.last(lambda d: flags_raised(fallback, d).get("reference_out_of_limits")),
                       "the refusal flag")
    later = _diag_of(diags, "dep-s", min_time=refused.time + 0.2)
    assert later.mode == "hold"
    np.testing.assert_allclose(later.q_d, target, atol=1e-12)  # the refused setpoint was not applied

    # a point-to-point move within the limits, then holding at its goal
    goal = target + np.array([-0.1, 0.05, 0.1, -0.05])
    session.put(keys.trajectory, encode(TrajectoryRequest("move", target=goal.tolist(), duration_s=1.0)))
    moving = _diag_of(diags, "dep-s", "move")
    arrived = _diag_of(diags, "dep-s", "hold", min_time=moving.time + 1.0)
    np.testing.assert_allclose(arrived.q_d, goal, atol=1e-12)
    settled = _diag_of(diags, "dep-s", "hold", min_time=arrived.time + 0.5)
    assert np.max(np.abs(np.array(settled.q) - goal)) < 5e-3
    # a move out of the joint range and a broken deployment are refused; the robot keeps holding
    outside = goal.copy()
    outside[2] = limits.position_lower[2] - 0.2
    session.put(keys.trajectory, encode(TrajectoryRequest("move", target=outside.tolist())))
    wait_for(lambda: diags.last(lambda d: flags_raised(settled, d).get("trajectory_refused")), "the refused move")
    broken = scenario_deployment("dep-broken", "paper-1")
    broken = DeploymentMsg(broken.id, broken.assembly, {**broken.settings, "rate_hz": -5.0}, broken.plant, 0.0)
    session.put(keys.deployment, encode(broken))
    rejected = wait_for(lambda: diags.last(lambda d: flags_raised(settled, d).get("deployment_rejected")),
                        "the rejected deployment")
    still = _diag_of(diags, "dep-s", "hold", min_time=rejected.time + 0.2)
    assert still.cycles > rejected.cycles and still.deployment_id == "dep-s"
    np.testing.assert_allclose(still.q_d, goal, atol=1e-12)


def test_bus_survives_the_anchor_peer_dying_and_restarting(stack, port):
    robot, keys = "phoenix", robot_keys("phoenix")
    # the plant starts first and alone, so it is the one holding the bus's anchor port
    plant = stack.plant(robot, "lockstep", "--assembly", "paper-1", name="plant-1")
    wait_for(lambda: "running 'paper-1'" in stack.log("plant-1"), "the first plant")
    stack.controller(robot)
    sess = bus.open_session(port=port)
    deployment = encode(scenario_deployment("dep-p", "paper-1"))
    # what config_api does for late joiners: a liveliness token, and answers to deployment queries
    queryable = sess.declare_queryable(keys.deployment, lambda query: query.reply(keys.deployment, deployment))
    token = sess.liveliness().declare_token(keys.alive("config_api"))
    try:
        diags = Recorder(sess, keys.diagnostics, Diagnostics)
        _alive(sess, robot, "plant", "controller")
        sess.put(keys.deployment, deployment)
        before = _diag_of(diags, "dep-p", "hold", min_time=0.2)
        wait_for(lambda: diags.last().cycles > before.cycles, "the loop cycling on")  # (slowly, on a busy machine)
        stack.kill(plant)
        wait_for(lambda: not bus.wait_alive(sess, keys.alive("plant"), 0.1), "the plant's token to vanish")
        frozen = diags.last().cycles
        n = len(diags.items)
        # the controller still reaches us (its link to this session does not pass through the anchor)
        wait_for(lambda: len(diags.items) > n + 10, "diagnostics without the anchor holder")
        assert diags.last().cycles == frozen > before.cycles  # and no cycle ran without a plant
        # a new plant without --assembly gets the deployment by querying, then the loop resumes
        stack.plant(robot, "lockstep", name="plant-2")
        wait_for(lambda: "deployment 'dep-p'" in stack.log("plant-2"), "the new plant to fetch the deployment")
        wait_for(lambda: diags.last().cycles > frozen + 200, "cycles with the restarted plant")
        assert diags.last().deployment_id == "dep-p" and diags.last().mode == "hold"
    finally:
        bus.close_session(sess, queryable, token)


def test_cli_subcommands_and_bad_input(tmp_path):
    from cli.main import main
    for command in ("controller", "plant"):
        with pytest.raises(SystemExit) as e:
            main([command, "--help"])
        assert e.value.code == 0
    assert main(["controller", "--robot", "no/slash"]) == 2
    assert main(["plant", "--robot", "r", "--plant-spec", str(tmp_path / "missing.json")]) == 2
    result = subprocess.run([sys.executable, "-m", "services.controller", "--robot", "a b"], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "robot name" in result.stderr
