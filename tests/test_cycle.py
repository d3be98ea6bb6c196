"""The control cycle's logic with no bus and no threads (shared.runtime.cycle): state filters, watchdog and
recovery, redeploys, references, the rate limit, faults. Time is passed in."""
from __future__ import annotations

import numpy as np
import pytest

from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.robot import rest_configuration
from shared.runtime.cycle import SETTLE_S, STREAM_TIMEOUT_S, ControlCycle, prepare
from shared.runtime.deployment import build_deployment, deployment_spec
from shared.runtime.motion import named_trajectory, scenario_trajectories
from shared.wire.messages import (MAX_MOTIONS, DeploymentMsg, JointState, ReferenceSetpoint, TrajectoryRequest,
                                  flags_raised, motion_outcome)
from stacks import PANDA_BAND

FAST = {"mc_samples": 50, "watchdog_periods": 10}


def message(name: str, deployment_id: str, **settings) -> DeploymentMsg:
    return DeploymentMsg(id=deployment_id, assembly=load_assembly(name).to_dict(), settings={**FAST, **settings})


def ready(msg: DeploymentMsg):
    spec = deployment_spec(msg)
    return prepare(spec, build_deployment(spec))


@pytest.fixture(scope="module")
def named():
    return scenario_trajectories()


@pytest.fixture(scope="module")
def paper5():
    return ready(message("paper-5", "p5"))


@pytest.fixture(scope="module")
def panda():
    return ready(message("panda", "pa", rate_hz=1000.0, **PANDA_BAND))


class Run:
    """A cycle fed states of one robot at its control rate, the plant standing at ``q``."""

    def __init__(self, active, named, clock="realtime"):
        self.cycle = ControlCycle(named, clock)
        self.cycle.deploy(active)
        self.active, self.seq, self.t = active, 0, 0.0
        self.q = rest_configuration(active.model.limits)

    def state(self, deployment_id=None, status="ok", seq=None, q=None):
        if seq is None:
            self.seq += 1
            self.t += self.active.period
        n = self.active.model.dof
        return JointState(self.seq if seq is None else seq, self.t, self.q if q is None else q, np.zeros(n),
                          self.active.id if deployment_id is None else deployment_id, status)

    def cycle_once(self, **kw):
        return self.cycle.on_state(self.state(**kw), self.t)


def fresh(active):
    """A new controller of the same deployment (the module fixtures are shared by the tests)."""
    return prepare(active.spec, active.deployment)


def test_the_first_state_is_answered_with_its_seq_and_a_hold_at_its_position(paper5, named):
    run = Run(fresh(paper5), named)
    cmd = run.cycle_once()
    assert cmd.seq == 1 and cmd.deployment_id == "p5" and cmd.tau.shape == (paper5.model.dof,)
    assert run.cycle.mode == "hold"
    np.testing.assert_array_equal(run.cycle.q_d, run.q)
    d = run.cycle.diagnostics()
    assert d.mode == "hold" and d.cycles == 1 and d.deployment_id == "p5"


def test_states_the_deployment_does_not_serve_are_dropped_by_reason(paper5, named):
    cycle = ControlCycle(named)
    n = paper5.model.dof
    assert cycle.on_state(JointState(1, 0.0, np.zeros(n), np.zeros(n), "p5"), 0.0) is None
    assert cycle.dropped == {"no_deployment": 1}
    run = Run(fresh(paper5), named)
    assert run.cycle_once() is not None
    assert run.cycle_once(q=np.zeros(n + 1)) is None
    assert run.cycle_once(status="safe_stop") is None
    assert run.cycle_once(deployment_id="other") is None
    assert run.cycle_once() is not None  # seq 5
    assert run.cycle.on_state(run.state(seq=3), run.t) is None
    assert run.cycle.dropped == {"dof": 1, "plant_safe_stop": 1, "deployment": 1, "skipped": 3, "out_of_order": 1}


def test_the_newest_waiting_state_is_answered_and_the_others_count_as_skipped(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    states = [run.state() for _ in range(3)]
    cmd = run.cycle.on_states([states[1], states[2], states[0]], run.t)
    assert cmd.seq == states[2].seq == 4
    assert run.cycle.dropped == {"skipped": 2}


def test_a_repeated_state_gets_the_same_command_again(paper5, named):
    run = Run(fresh(paper5), named, "lockstep")
    first = run.cycle_once()
    again = run.cycle.on_state(run.state(seq=1), run.t)
    assert again is first and run.cycle.cycles == 1


def test_missed_deadlines_are_counted_on_the_realtime_clock_only(paper5, named):
    for clock, expected in (("realtime", 1), ("lockstep", 0)):
        run = Run(fresh(paper5), named, clock)
        run.cycle_once()
        run.cycle_once()
        run.t += 2 * paper5.period  # this state comes 3 periods after the last one
        run.cycle_once()
        run.cycle_once()
        assert run.cycle.missed_deadlines == expected, clock


def test_the_watchdog_fires_without_states_and_the_next_state_recovers_then_resumes(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    run.cycle.on_trajectory(TrajectoryRequest("named", "paper"))
    run.cycle_once()
    assert run.cycle.mode == "trajectory"
    fired, wait = run.cycle.check_watchdog(run.t)
    assert not fired and wait == pytest.approx(paper5.state_timeout_s)
    fired, _ = run.cycle.check_watchdog(run.t + paper5.state_timeout_s)
    assert fired and run.cycle.mode == "fault" and run.cycle.trips == 1
    assert "state_timeout" in run.cycle.diagnostics().flags
    assert not run.cycle.check_watchdog(run.t + 10.0)[0]  # fires once
    # the plant is back (restarted: seq from 1): hold at its position, then the trajectory again
    run.seq, run.t = 0, 5.0
    cmd = run.cycle_once()
    assert cmd is not None and cmd.seq == 1 and run.cycle.mode == "hold"
    assert "state_recovered" in run.cycle.diagnostics().flags
    while run.t < 5.0 + SETTLE_S + paper5.period:
        run.cycle_once()
    assert run.cycle.mode == "trajectory" and run.cycle.request.name == "paper"


def test_a_flag_listed_by_a_lost_diagnostics_sample_is_counted_in_the_next(paper5, named):
    """A sample lists the flags raised since the previous one, once; its counts since start show them to an
    observer that lost that sample (the bus may drop one under load) in any later one."""
    run = Run(fresh(paper5), named)
    run.cycle_once()
    seen = run.cycle.diagnostics()  # the last sample the observer received
    for _ in range(2):
        assert run.cycle.check_watchdog(run.t + paper5.state_timeout_s)[0]
        run.seq, run.t = 0, run.t + 1.0  # the plant is back
        run.cycle_once()
    lost = run.cycle.diagnostics()  # dropped on the bus
    assert {"state_timeout", "state_recovered"} <= set(lost.flags)
    run.cycle_once()
    received = run.cycle.diagnostics()
    assert not {"state_timeout", "state_recovered"} & set(received.flags)  # listed once, in the lost one
    raised = flags_raised(seen, received)
    assert raised["state_timeout"] == raised["state_recovered"] == 2 == received.flag_counts["state_timeout"]
    assert flags_raised(lost, received).get("state_timeout") is None


def test_the_watchdog_pauses_while_another_robot_loads_and_rearms_when_it_is_refused(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    assert run.cycle.announce(message("paper-2", "p2"))
    assert not run.cycle.check_watchdog(run.t + 100.0)[0]
    run.cycle.refuse("p2", "bad design", run.t + 100.0)
    assert "deployment_rejected" in run.cycle.diagnostics().flags
    assert not run.cycle.check_watchdog(run.t + 100.0 + 0.5 * paper5.state_timeout_s)[0]
    assert run.cycle.check_watchdog(run.t + 100.0 + paper5.state_timeout_s)[0]


def test_a_repeated_deployment_is_not_built_again(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    assert not run.cycle.announce(paper5.spec.msg)


def test_a_same_robot_redeploy_serves_the_new_id_at_once_and_switches_bumplessly(panda, named):
    run = Run(fresh(panda), named)
    run.cycle.on_reference(ReferenceSetpoint(1, run.q + 0.05, np.zeros(7), np.zeros(7)))
    for _ in range(5):
        last = run.cycle_once()
    new = message("panda", "pa2", rate_hz=1000.0, **PANDA_BAND)
    assert run.cycle.announce(new)
    assert run.cycle_once(deployment_id="pa2") is not None  # relabelled states are served before the switch
    last = run.cycle.last_command
    run.cycle.deploy(ready(new))
    cmd = run.cycle_once(deployment_id="pa2")
    assert cmd.deployment_id == "pa2" and run.cycle.mode == "hold"
    assert np.all(np.abs(cmd.tau - last.tau) <= run.cycle.active.max_step + 1e-12)
    assert run.cycle_once(deployment_id="pa") is None and run.cycle.dropped["deployment"] == 1


def test_another_robot_starts_from_zero_torque_within_the_rate(panda, paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    run.active, run.seq, run.q = fresh(panda), 0, rest_configuration(panda.model.limits)
    run.cycle.deploy(run.active)
    cmd = run.cycle_once()
    assert cmd.deployment_id == "pa"
    assert np.all(np.abs(cmd.tau) <= panda.max_step + 1e-12)  # 1 N m per ms from zero


def test_the_torque_rate_limit_binds_is_counted_and_reaches_the_tuner(panda, named):
    run = Run(fresh(panda), named)
    tuner = run.active.controller.tuner
    pushed, push = [], tuner.push
    tuner.push = lambda u_r, *a: pushed.append(u_r.copy()) or push(u_r, *a)
    run.cycle.on_reference(ReferenceSetpoint(1, run.q + 0.2, np.zeros(7), np.zeros(7)))
    previous = np.zeros(7)
    for _ in range(20):
        cmd = run.cycle_once()
        assert np.all(np.abs(cmd.tau - previous) <= panda.max_step + 1e-12)
        assert np.all(np.abs(cmd.tau) <= panda.model.limits.torque)
        previous = cmd.tau
    d = run.cycle.diagnostics()
    assert d.rate_limited == run.cycle.rate_limited == d.flag_counts["rate_limited"] > 0 and "rate_limited" in d.flags
    step = run.cycle.step
    assert "rate_limited" in step.diagnostics.flags
    np.testing.assert_array_equal(step.tau, cmd.tau)
    # the robust torque reported is the part of the command applied; the tuner got the one commanded, kappa_eff z
    # before the rate limit (eq. 29), and the bound is void on this cycle
    ctl = run.active.controller
    np.testing.assert_array_equal(pushed[-1], step.tau_robust_commanded)
    assert np.abs(step.tau_robust_commanded - step.tau_robust).max() > 0.0
    g = ctl.deployment.gains
    z = g.q_diag * (ctl._p3 @ ctl._xi)  # B^T P xi of the last cycle, eq. 16
    np.testing.assert_allclose(step.tau_robust_commanded, step.diagnostics.kappa_eff * z, rtol=1e-12)
    assert "xi_bound_void" in step.diagnostics.flags and np.isnan(step.diagnostics.xi_bound)


def test_streamed_setpoints_are_followed_and_hold_when_they_stop(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    target = run.q + 0.01
    run.cycle.on_reference(ReferenceSetpoint(1, target, np.zeros(6), np.zeros(6)))
    run.cycle_once()
    assert run.cycle.mode == "stream"
    np.testing.assert_array_equal(run.cycle.q_d, target)
    for _ in range(round(STREAM_TIMEOUT_S / paper5.period) + 1):
        run.cycle_once()
    assert run.cycle.mode == "hold" and "stream_timeout" in run.cycle.diagnostics().flags
    np.testing.assert_array_equal(run.cycle.q_d, target)
    run.cycle.on_reference(ReferenceSetpoint(2, run.q + 100.0, np.zeros(6), np.zeros(6)))
    run.cycle_once()
    assert run.cycle.mode == "hold" and "reference_out_of_limits" in run.cycle.diagnostics().flags


def test_a_move_reaches_its_target_then_holds(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    target = list(run.q + 0.05)
    run.cycle.on_trajectory(TrajectoryRequest("move", target=target))
    run.cycle_once()
    assert run.cycle.mode == "move"
    duration = run.cycle.trajectory.duration
    while run.cycle.mode == "move":
        run.cycle_once()
    assert run.t >= duration and run.cycle.mode == "hold"
    np.testing.assert_allclose(run.cycle.q_d, target, atol=1e-12)


def test_a_request_that_cannot_run_is_refused_flagged_and_reported(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle_once()
    with pytest.raises(InputError, match="unknown trajectory"):
        run.cycle.on_trajectory(TrajectoryRequest("named", "nonesuch", id="a"))
    with pytest.raises(InputError, match="joint positions"):
        run.cycle.on_trajectory(TrajectoryRequest("move", target=[0.0], id="b"))
    diagnostics = run.cycle.diagnostics()
    assert "trajectory_refused" in diagnostics.flags and diagnostics.flag_counts["trajectory_refused"] == 2
    assert motion_outcome(diagnostics, "a")[0] == "refused" and "unknown trajectory 'nonesuch'" in \
        motion_outcome(diagnostics, "a")[1]
    assert motion_outcome(diagnostics, "b")[0] == "refused" and "joint positions" in motion_outcome(diagnostics, "b")[1]
    assert run.cycle.mode == "hold"


def test_a_request_before_the_first_state_starts_at_that_state(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle.on_trajectory(TrajectoryRequest("named", "paper", id="early"))  # no state yet: it waits
    assert motion_outcome(run.cycle.diagnostics(), "early") == ("waiting", "waiting for the first state")
    first = run.state(q=run.q + 0.01)
    run.cycle.on_state(first, run.t)
    assert run.cycle.mode == "trajectory" and run.cycle.t0 == first.time
    assert motion_outcome(run.cycle.diagnostics(), "early") == ("started", "")
    expected = named_trajectory("paper", paper5.model, first.q, named)  # made from that state's position
    np.testing.assert_array_equal(run.cycle.q_d, expected.sample(0.0).q)
    assert "trajectory_refused" not in run.cycle.flag_counts


def test_a_waiting_request_is_superseded_by_a_later_one_or_a_new_deployment(paper5, named):
    run = Run(fresh(paper5), named)
    run.cycle.on_trajectory(TrajectoryRequest("named", "paper", id="one"))
    run.cycle.on_trajectory(TrajectoryRequest("hold", id="two"))
    run.cycle.deploy(fresh(paper5))  # built for the active one: a new deployment takes over before it starts
    run.cycle_once()
    diagnostics = run.cycle.diagnostics()
    assert motion_outcome(diagnostics, "one")[0] == "superseded"
    assert motion_outcome(diagnostics, "two") == ("superseded", "deployment 'p5' took over before it started")
    assert run.cycle.mode == "hold"
    for k in range(12):  # the diagnostics report the latest few only
        run.cycle.on_trajectory(TrajectoryRequest("hold", id=f"h{k}"))
    assert [m["id"] for m in run.cycle.diagnostics().motions] == [f"h{k}" for k in range(12 - MAX_MOTIONS, 12)]


def test_an_exception_in_the_cycle_faults_until_the_next_deployment(paper5, named):
    active = fresh(paper5)
    run = Run(active, named)
    run.cycle_once()

    def broken(*_):
        raise ZeroDivisionError("a bug")
    active.controller.step = broken
    assert run.cycle_once() is None and run.cycle.mode == "fault"
    assert run.cycle.notes[-1] == ("fault", "fault in the control cycle: ZeroDivisionError: a bug")
    del active.controller.step
    assert run.cycle_once() is None and run.cycle.mode == "fault"
    run.cycle.deploy(fresh(paper5))
    assert run.cycle_once() is not None and run.cycle.mode == "hold"


def test_a_non_finite_torque_is_never_returned(paper5, named):
    active = fresh(paper5)
    run = Run(active, named)
    run.cycle_once()
    real = active.controller.step

    def nan_torque(*args):
        result = real(*args)
        result.tau[0] = np.nan
        return result
    active.controller.step = nan_torque
    assert run.cycle_once() is None and run.cycle.mode == "fault"
    assert "invalid torque" in run.cycle.notes[-1][1]


def test_paper_names_the_papers_motion_of_the_assembly_not_an_excitation(paper5, panda, named):
    for active, scenario, excitation in ((paper5, "paper-assemblies", "excitation"), (panda, "panda", "excitation-panda")):
        assert active.model.name in named[excitation][0]  # an identification scenario runs this robot too, listed first
        assert list(named).index(excitation) < list(named).index(scenario)
        q0 = rest_configuration(active.model.limits)
        paper, own = (named_trajectory(name, active.model, q0, named) for name in ("paper", scenario))
        np.testing.assert_array_equal(paper.sample(1.3).q, own.sample(1.3).q)
