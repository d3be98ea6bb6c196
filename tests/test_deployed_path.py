"""The controller that runs on the bus is the controller of the offline runs: the same seeded states,
fed to the control cycle in this process and to a running controller service (a real process, in
lockstep), give the same commands."""
from __future__ import annotations

import numpy as np

from services import bus
from shared.model.assembly import load_assembly
from shared.model.robot import rest_configuration
from shared.runtime.cycle import ControlCycle, prepare
from shared.runtime.deployment import build_deployment, deployment_spec, designed
from shared.runtime.motion import scenario_trajectories
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, JointState, TorqueCommand, encode
from stacks import PANDA_BAND, service_processes
from waiting import Recorder, wait_for

STATES = 400


def test_the_service_commands_what_the_offline_cycle_commands(tmp_path):
    robot = "same-path"
    keys = robot_keys(robot)
    # the Panda at 1 kHz: its torque-rate limit binds; the tuner runs on every batch (no pause); a
    # watchdog of 100 s, since a recovery after a machine stall would reset the service's controller only
    settings = {"rate_hz": 1000.0, "mc_samples": 200, "tuner_window": 64, "tuner_pause_speed": 0.0,
                "seed": 3, "watchdog_periods": 100_000, **PANDA_BAND}
    raw = DeploymentMsg("same-1", load_assembly("panda").to_dict(), settings)
    _, design = designed(deployment_spec(raw))
    msg = DeploymentMsg(raw.id, raw.assembly, raw.settings, design=design)  # as config_api publishes it
    offline = ControlCycle(scenario_trajectories(), "lockstep")
    spec = deployment_spec(msg)
    offline.deploy(prepare(spec, build_deployment(spec)))
    rng = np.random.default_rng(11)
    q0 = rest_configuration(spec.model.limits)
    with service_processes(tmp_path) as s:
        s.controller(robot, "lockstep")
        assert bus.wait_alive(s.session, keys.alive("controller"), 40.0)
        commands = Recorder(s.session, keys.command, TorqueCommand)
        try:
            s.session.put(keys.deployment, encode(msg))
            first = JointState(1, 0.001, q0, np.zeros(7), msg.id)
            # the service answers once the deployment is built (states before that are dropped)
            wait_for(lambda: s.session.put(keys.state, encode(first)) or commands.last(lambda c: c.seq == 1),
                     "the first command")
            expected = [offline.on_state(first, 0.001)]
            received = [commands.last(lambda c: c.seq == 1)]
            for seq in range(2, STATES + 1):
                state = JointState(seq, seq * 0.001, q0 + 0.02 * rng.standard_normal(7),
                                   0.05 * rng.standard_normal(7), msg.id)
                expected.append(offline.on_state(state, seq * 0.001))
                s.session.put(keys.state, encode(state))
                received.append(wait_for(lambda seq=seq: commands.last(lambda c: c.seq == seq),
                                         f"the command for state {seq}"))
        finally:
            commands.close()
    assert offline.rate_limited > 0 and offline.step.diagnostics.psd_max is not None  # limiter and tuner ran
    for e, r in zip(expected, received):
        assert r.deployment_id == e.deployment_id and r.seq == e.seq
        np.testing.assert_allclose(r.tau, e.tau, rtol=0.0, atol=1e-9, err_msg=f"command {e.seq}")
    assert "design received" in s.log(f"controller-{robot}")
