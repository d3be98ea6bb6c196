"""The plant contract's command side (shared/runtime/safety.py, services/plant_adapter.py,
docs/plant-contract.md): the torque guard, command validity (seq echo, deployment id, joint
count), the watchdogs (per published state, on a wall clock) and the safe state, restarts, and the
safe state's hold torque against MuJoCo's gravity. tests/test_plant_contract.py runs the bus side
against every plant."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from dataclasses import replace

from services.plant_adapter import Accepted, plant_deployment
from shared.control.controller import ControlSettings
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.robot import build_model
from shared.runtime.safety import (DEFAULT_WATCHDOG_PERIODS, HOLD_DAMPING_FRACTION, CommandGate, PlantDeployment,
                                   guard_torque)
from shared.sim.mjcf import mjcf_string
from shared.wire.messages import DeploymentMsg, TorqueCommand


def _deployment(name: str, deployment_id: str, rate_hz: float = 500.0) -> PlantDeployment:
    model = build_model(load_assembly(name))
    return PlantDeployment(deployment_id, model, 1.0 / rate_hz, pinocchio_model(model))


@pytest.fixture(scope="module")
def paper1():
    return _deployment("paper-1", "p1")


@pytest.fixture(scope="module")
def panda():
    return _deployment("panda", "pa")


def _cmd(seq, tau, deployment_id="p1"):
    return TorqueCommand(seq, np.asarray(tau, dtype=float), deployment_id)


def _running(deployment) -> CommandGate:
    gate = CommandGate()
    gate.deploy(deployment)
    gate.state_published(1)
    tau, reason = gate.offer(_cmd(1, np.zeros(deployment.model.dof), deployment.id))
    assert reason is None and gate.mode == "running"
    return gate


def test_guard_clips_value_then_rate_and_the_limit_wins():
    limit = np.array([10.0, 10.0, 10.0, 10.0])
    last = np.array([0.0, 9.5, 12.0, 0.0])
    step = np.array([1.0, 1.0, 1.0, math.inf])
    # joint 1 rate-limited up, joint 2 value-limited, joint 3 last beyond the limit: the limit wins,
    # joint 4 unlimited rate, value-limited
    u = guard_torque(np.array([3.0, 11.0, 12.0, -25.0]), last, limit, step)
    np.testing.assert_array_equal(u, [1.0, 10.0, 10.0, -10.0])
    with pytest.raises(InputError, match="not finite"):
        guard_torque(np.array([np.nan, 0, 0, 0]), last, limit, step)
    with pytest.raises(InputError):
        guard_torque(np.zeros(3), last, limit, step)


def test_commands_are_refused_before_a_deployment_and_for_bad_seq_id_or_length(paper1):
    gate = CommandGate()
    gate.state_published(1)
    assert gate.offer(_cmd(1, [0, 0, 0, 0])) == (None, "no_deployment")
    assert gate.echo_id == ""
    gate.deploy(paper1)
    assert gate.mode == "waiting" and (gate.echo_id, gate.status) == ("p1", "waiting")
    n = DEFAULT_WATCHDOG_PERIODS
    gate.state_published(1 + n)
    assert gate.offer(_cmd(1, [0, 0, 0, 0]))[1] == "stale"  # n periods old
    seq = 2 + n
    gate.state_published(seq)
    assert gate.offer(_cmd(seq + 1, [0, 0, 0, 0]))[1] == "seq_ahead"
    assert gate.offer(_cmd(seq, [0, 0, 0, 0], "other"))[1] == "deployment_id"
    assert gate.offer(_cmd(seq, [0, 0, 0]))[1] == "dof"
    assert gate.mode == "waiting"
    tau, reason = gate.offer(_cmd(seq, [1.0, -2.0, 100.0, -100.0]))
    assert reason is None and gate.mode == "running" and gate.status == "ok"
    np.testing.assert_array_equal(tau, [1.0, -2.0, 75.504, -75.504])  # paper-1: 75.504 N m on every joint
    assert gate.offer(_cmd(seq, [0, 0, 0, 0]))[1] == "seq_repeated"
    assert gate.dropped == {"no_deployment": 1, "seq_ahead": 1, "deployment_id": 1, "dof": 1, "seq_repeated": 1,
                            "stale": 1}


def test_nan_command_is_refused_and_the_last_torque_kept(paper1):
    gate = _running(paper1)
    gate.state_published(2)
    gate.offer(_cmd(2, [1.0, 2.0, 3.0, 4.0]))
    gate.state_published(3)
    assert gate.offer(_cmd(3, [np.nan, 0, 0, 0])) == (None, "not_finite")
    np.testing.assert_array_equal(gate.torque(), [1.0, 2.0, 3.0, 4.0])


def test_watchdog_trips_after_n_periods_and_only_a_fresh_deployment_or_resume_leaves_it(paper1):
    gate = _running(paper1)
    n = DEFAULT_WATCHDOG_PERIODS
    for seq in range(2, 2 + n):  # n periods without a command: still the zero-order hold
        assert gate.state_published(seq) is None
    assert gate.mode == "running" and gate.torque() is not None
    assert "20 control periods" in gate.state_published(2 + n)
    assert gate.mode == "safe" and gate.torque() is None and (gate.echo_id, gate.status) == ("", "safe_stop")
    seq = 3 + n
    gate.state_published(seq)
    assert gate.offer(_cmd(seq, [0, 0, 0, 0]))[1] == "safe_state"
    assert gate.resume() and gate.mode == "waiting" and gate.echo_id == "p1"
    gate.trip("robot error")
    gate.deploy(_deployment("paper-1", "p1-again"))
    assert gate.mode == "waiting" and gate.echo_id == "p1-again" and gate.trips == 2
    assert not gate.resume()  # not in the safe state


def test_previous_deployment_keeps_commanding_until_the_new_one_does(paper1):
    gate = _running(paper1)
    gate.deploy(_deployment("paper-1", "p1-new"))
    assert gate.mode == "running" and gate.echo_id == "p1-new"
    gate.state_published(2)
    assert gate.offer(_cmd(2, [0, 0, 0, 0], "p1"))[1] is None  # the old controller, still valid
    gate.state_published(3)
    assert gate.offer(_cmd(3, [0, 0, 0, 0], "p1-new"))[1] is None
    gate.state_published(4)
    assert gate.offer(_cmd(4, [0, 0, 0, 0], "p1"))[1] == "deployment_id"
    gate.deploy(_deployment("paper-2", "six-joints"))  # other joints: no hand-over
    assert gate.mode == "waiting"
    np.testing.assert_array_equal(gate.applied, np.zeros(6))


def test_rate_limit_uses_the_deployment_period(panda):
    gate = CommandGate()
    gate.deploy(panda)  # 1000 N m/s at 500 Hz: 2 N m per period
    gate.state_published(1)
    tau, _ = gate.offer(TorqueCommand(1, np.array([5.0, -5.0, 1.0, 0, 0, 0, 0]), "pa"))
    np.testing.assert_allclose(tau, [2.0, -2.0, 1.0, 0, 0, 0, 0], rtol=0, atol=1e-12)
    unlimited = CommandGate(limit_rate=False)
    unlimited.deploy(panda)
    unlimited.state_published(1)
    tau, _ = unlimited.offer(TorqueCommand(1, np.array([5.0, -5.0, 1.0, 0, 0, 0, 20.0]), "pa"))
    np.testing.assert_array_equal(tau, [5.0, -5.0, 1.0, 0, 0, 0, 12.0])


def test_hold_torque_is_gravity_minus_damping(paper1):
    gate = _running(paper1)
    gate.trip("test")
    q = np.array([0.3, -1.1, 0.7, 0.4])
    mj = mujoco.MjModel.from_xml_string(mjcf_string(paper1.model))
    data = mujoco.MjData(mj)
    data.qpos[:] = q
    mujoco.mj_forward(mj, data)  # at zero velocity qfrc_bias is the gravity torque
    np.testing.assert_allclose(gate.hold_torque(q, np.zeros(4)), data.qfrc_bias, rtol=0, atol=1e-9)
    qd = np.array([0.1, -0.2, 0.0, 0.05])
    damping = HOLD_DAMPING_FRACTION * 75.504 / 1.2566  # paper-1 torque and velocity limits
    np.testing.assert_allclose(gate.hold_torque(q, qd), data.qfrc_bias - damping * qd, rtol=0, atol=1e-9)


def test_watchdog_periods_must_be_positive():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(InputError, match="watchdog_periods"):
            CommandGate(bad)


def test_rate_limit_is_the_modules_own_and_unlimited_where_they_give_none(paper1):
    """No fallback rate: IMPROV modules give no torque_rate, so only the torque limit applies."""
    assert np.all(np.isinf(paper1.model.limits.torque_rate))
    gate = CommandGate()
    gate.deploy(paper1)
    assert np.all(np.isinf(gate.max_step))
    gate.state_published(1)
    tau, _ = gate.offer(_cmd(1, [70.0, -70.0, 500.0, 0.0]))
    np.testing.assert_array_equal(tau, [70.0, -70.0, 75.504, 0.0])


def test_wall_clock_watchdog_needs_n_periods_and_the_minimum_time(paper1):
    gate = CommandGate(watchdog_periods=20)  # 20 periods at 500 Hz: 40 ms
    gate.deploy(paper1)
    gate.state_published(1)
    assert gate.wall_clock_watchdog(100.0) is None  # waiting: not armed
    gate.offer(_cmd(1, np.zeros(4)), now=10.0)
    assert gate.wall_clock_watchdog(10.04) is None
    assert gate.wall_clock_watchdog(10.3, min_s=0.5) is None  # beyond 40 ms, not yet the minimum
    assert gate.mode == "running"
    reason = gate.wall_clock_watchdog(10.51, min_s=0.5)
    assert "no valid command for 20 control periods (wall clock, 0.5 s)" == reason
    assert gate.mode == "safe" and gate.trips == 1
    assert gate.wall_clock_watchdog(20.0) is None  # already safe
    gate.resume()
    gate.state_published(2)
    gate.offer(_cmd(2, np.zeros(4)), now=30.0)
    assert gate.wall_clock_watchdog(30.041) is not None  # without a minimum: the 20 periods


def test_restart_waits_from_zero_torque_and_refuses_the_old_robots_states(paper1):
    gate = _running(paper1)
    gate.state_published(2)
    gate.offer(_cmd(2, [5.0, 5.0, 5.0, 5.0]))
    rebuilt = replace(_deployment("paper-1", "p1-rebuilt"), restart=True, watchdog_periods=7)
    gate.deploy(rebuilt)
    assert gate.mode == "waiting" and gate.torque() is None and gate.watchdog_periods == 7
    np.testing.assert_array_equal(gate.applied, np.zeros(4))
    assert gate.offer(_cmd(2, np.zeros(4), "p1"))[1] == "deployment_id"  # no hand-over
    assert gate.offer(_cmd(2, np.zeros(4), "p1-rebuilt"))[1] == "seq_repeated"  # the old robot's state
    gate.state_published(3)
    assert gate.offer(_cmd(3, np.zeros(4), "p1-rebuilt"))[1] is None
    gate.deploy(_deployment("paper-1", "p1-default"))  # no watchdog of its own: the gate's default
    assert gate.watchdog_periods == DEFAULT_WATCHDOG_PERIODS
    with pytest.raises(InputError, match="watchdog_periods"):
        gate.deploy(replace(paper1, watchdog_periods=0))


def test_plant_deployment_builds_the_spec_once_and_asks_the_adapter():
    msg = DeploymentMsg("d1", load_assembly("paper-1").to_dict(), ControlSettings(rate_hz=250.0).to_dict())
    seen = []

    def accept(spec):
        seen.append((spec.id, spec.assembly.name, spec.model.dof, spec.settings.rate_hz, spec.plant))
        return "ctx"
    d = plant_deployment(msg, accept)
    assert seen == [("d1", "paper-1", 4, 250.0, None)] and d.context == "ctx" and d.period_s == pytest.approx(1 / 250)
    assert not d.restart and d.watchdog_periods is None
    d = plant_deployment(msg, lambda spec: Accepted("sim", restart=True, watchdog_periods=5))
    assert (d.context, d.restart, d.watchdog_periods) == ("sim", True, 5)

    def refuse(spec):
        raise InputError("adapter", "not this robot")
    with pytest.raises(InputError, match="not this robot"):
        plant_deployment(msg, refuse)
    bad = DeploymentMsg("d2", {**load_assembly("paper-1").to_dict(), "library": "no-such-library"}, {})
    with pytest.raises(InputError):
        plant_deployment(bad, lambda spec: None)
