"""A crash is not the end of the cell: under ``mrrctl up`` (real processes on a private bus, port and
SQLite file) a service killed with SIGKILL is restarted; after the plant's restart the controller
re-syncs to its new states, after the controller's the plant holds in its safe stop until ``mrrctl
resume``, after config_api's the store has lost nothing; a service crashing in a loop stops the stack
with exit code 1. And the re-sync itself, in the pure cycle: a plant that restarts faster than the
controller's watchdog."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import yaml

from services.cli.up import COMPOSE_FILE
from services.config_api.auth import auth_headers
from shared.cycle import ControlCycle, prepare
from shared.deployment import build_deployment, deployment_spec
from shared.keys import robot_keys
from shared.messages import DeploymentMsg, Diagnostics, JointState, TorqueCommand, flags_raised
from shared.motion import scenario_trajectories
from shared.trajectory import rest_configuration
from stacks import ROOT, PrivateBus, free_port
from test_end_to_end import children, mrrctl_up
from waiting import Recorder, wait_for

PAPER_2 = json.loads((ROOT / "deploy" / "assemblies" / "paper-2.json").read_text())
TOLERANT = {"watchdog_periods": 250}  # this machine stalls for 30-180 ms now and then: no spurious trips


def running(up: subprocess.Popen, module: str) -> int:
    """The pid of the launcher's child running ``python -m <module>``, 0 if there is none."""
    for pid in children(up.pid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if module.encode() in f.read().split(b"\0"):
                    return pid
        except FileNotFoundError:
            continue
    return 0


def kill(up: subprocess.Popen, module: str) -> None:
    """SIGKILL to the service running ``module`` (never to pid 0: that is our own process group)."""
    os.kill(wait_for(lambda: running(up, module), f"{module} running"), signal.SIGKILL)


@contextlib.contextmanager
def launcher(bus: PrivateBus, robot: str, port: int, db, *options: str):
    """``mrrctl_up``, stopped with SIGINT on a failure too: the launcher then stops the services it
    restarted, whose pids mrrctl_up's own clean-up (those of the first start) does not know."""
    with mrrctl_up(bus, robot, port, db, *options) as (up, lines, services):
        try:
            yield up, lines, services
        finally:
            if up.poll() is None:
                up.send_signal(signal.SIGINT)
                try:
                    up.wait(30)
                except subprocess.TimeoutExpired:
                    pass


def said(lines: list[str], text: str, after: int = 0) -> bool:
    return any(text in line for line in lines[after:])


def test_each_killed_service_is_restarted_and_the_cell_goes_on(tmp_path, monkeypatch):
    robot, keys = "sup", robot_keys("sup")
    assembly = tmp_path / "paper-2.json"
    assembly.write_text(json.dumps({**PAPER_2, "settings": {**TOLERANT, "mc_samples": 200}, "plant": TOLERANT}))
    bus, port = PrivateBus(), free_port()
    api = f"http://127.0.0.1:{port}"
    try:
        with launcher(bus, robot, port, tmp_path / "sup.sqlite3", "--assembly", str(assembly)) as (up, lines, _):
            diags = Recorder(bus.session, keys.diagnostics, Diagnostics)
            states = Recorder(bus.session, keys.state, JointState)
            commands = Recorder(bus.session, keys.command, TorqueCommand)
            before = httpx.get(f"{api}/deployment").json()
            active = before["active"]["id"]
            history = httpx.get(f"{api}/deployments").json()
            wait_for(lambda: diags.last(lambda d: d.deployment_id == active and d.cycles > 500), "control running")

            # config_api: restarted, the active deployment restored from SQLite, nothing lost
            mark = len(lines)
            kill(up, "services.config_api")
            wait_for(lambda: said(lines, "config_api is ready again", mark), "config_api restarted")
            assert said(lines, "config_api exited with code -9 (SIGKILL); restart 1 within a minute", mark)
            assert httpx.get(f"{api}/deployment").json()["active"]["id"] == active
            assert httpx.get(f"{api}/deployments").json() == history

            # plant: restarted (its seq from 1 again); the controller's watchdog fires, it re-syncs
            mark, killed_at, at_kill, old_seq = len(lines), time.perf_counter(), diags.last(), states.last().seq
            kill(up, "services.plant_sim")
            wait_for(lambda: said(lines, "plant is ready again", mark), "plant restarted")
            new_plant = lambda: [(t, s) for t, s in states.timed() if t > killed_at and s.seq <= 5]  # noqa: E731
            restarted_at = wait_for(new_plant, "the new plant's first states")[0][0]
            wait_for(lambda: states.last(lambda s: s.status == "ok" and s.seq > 200), "the new plant running")
            # the watchdog fired and the plant's states recovered (the counts: a sample may be dropped under load)
            recovered = wait_for(lambda: diags.last(lambda d: flags_raised(at_kill, d).get("state_recovered")),
                                 "the recovery counted")
            assert flags_raised(at_kill, recovered).get("state_timeout") and said(lines, "no valid state for 500 ms", mark)
            assert said(lines, "the plant is back: holding its position", mark)
            # the commands answer the new plant's states (its first ones may carry no deployment yet: not served)
            answered = [c.seq for t, c in commands.timed() if t >= restarted_at and c.deployment_id == active]
            new_seqs = {s.seq for t, s in states.timed() if t >= restarted_at}
            assert answered and answered[0] in new_seqs and answered[0] < old_seq, (answered[:3], old_seq)

            # controller: restarted; the plant is in its safe stop until `mrrctl resume`, then tracks
            mark, killed_at = len(lines), time.perf_counter()
            kill(up, "services.controller")
            wait_for(lambda: said(lines, "controller is ready again", mark), "controller restarted")
            wait_for(lambda: states.last(lambda s: s.status == "safe_stop"), "the plant's safe stop")
            new = wait_for(lambda: diags.last(lambda d: d.deployment_id == active and d.cycles == 0 and
                                              "plant_safe_stop" in d.dropped), "the new controller waiting")
            assert new.mode == "hold"  # it took the deployment from the bus, and serves no safe-stopped plant
            resumed = subprocess.run([sys.executable, "-m", "services.cli.main", "resume", "--robot", robot],
                                     cwd=ROOT, env=bus.env, capture_output=True, text=True, timeout=60)
            assert resumed.returncode == 0, resumed.stdout + resumed.stderr
            wait_for(lambda: diags.last(lambda d: d.deployment_id == active and d.cycles > 200), "control again")
            monkeypatch.setenv("MRRCTL_TOKEN_FILE", bus.env["MRRCTL_TOKEN_FILE"])  # the token `mrrctl up` made
            httpx.post(f"{api}/trajectory", json={"kind": "named", "name": "paper"},
                       headers=auth_headers()).raise_for_status()
            tracking = wait_for(lambda: diags.last(lambda d: d.mode == "trajectory"), "tracking again")
            assert tracking.error_norm < 0.05 and states.last().status == "ok"

            # nothing lost from the store; the launcher ran on and stops cleanly
            assert httpx.get(f"{api}/deployments").json() == history
            assert not said(lines, "stopping the stack")
            for recorder in (diags, states, commands):
                recorder.close()
            up.send_signal(signal.SIGINT)
            assert up.wait(30) == 0, "".join(lines)
    finally:
        bus.close()


def test_a_service_crashing_in_a_loop_stops_the_stack_with_exit_code_1(tmp_path):
    compose = yaml.safe_load(COMPOSE_FILE.read_text())
    compose["services"]["controller"].update(restart_backoff_s=0.1, restart_limit_per_minute=2)
    path = tmp_path / "compose.yaml"
    path.write_text(yaml.safe_dump(compose))
    bus, port = PrivateBus(), free_port()
    try:
        with launcher(bus, "loop", port, tmp_path / "loop.sqlite3", "--assembly", "none",
                       "--compose", str(path)) as (up, lines, _):
            for k in range(3):  # it crashes as soon as it is up, three times within a minute
                if k:
                    wait_for(lambda: said(lines, "controller is ready again", mark), f"controller restart {k}")
                mark = len(lines)
                kill(up, "services.controller")
            assert up.wait(60) == 1, "".join(lines)
    finally:
        bus.close()
    text = "".join(lines)
    assert ("controller exited with code -9 (SIGKILL): it failed 3 times within a minute, beyond its "
            "restart_limit_per_minute of 2; stopping the stack") in text, text
    assert text.count("restarting controller") == 2 and "stopped" in lines[-1]


def test_a_plant_restarting_faster_than_the_watchdog_is_resynced_by_it():
    msg = DeploymentMsg("d", PAPER_2, {"mc_samples": 50, "watchdog_periods": 50})
    spec = deployment_spec(msg)
    active = prepare(spec, build_deployment(spec))
    cycle = ControlCycle(scenario_trajectories(), "lockstep")
    cycle.deploy(active)
    q, qd, period = rest_configuration(active.model.limits), np.zeros(6), active.period
    now = 0.0
    for seq in range(1, 1001):  # the first plant: 1000 states
        now += period
        assert cycle.on_state(JointState(seq, seq * period, q, qd, "d", "ok"), now).seq == seq
    # it dies; a new one counts from 1 again 20 periods later, before the 50-period watchdog: its
    # states are out of order (not answered) until the watchdog fires, 50 periods after state 1000
    last_valid, seq = now, 0
    now += 20 * period
    while not cycle.check_watchdog(now)[0]:
        seq += 1
        now += period
        assert cycle.on_state(JointState(seq, seq * period, q, qd, "d", "waiting"), now) is None
    assert now - last_valid <= active.state_timeout_s + period and cycle.dropped["out_of_order"] == seq > 0
    # the next state of the new plant recovers: the commands answer its own seqs
    command = cycle.on_state(JointState(seq + 1, (seq + 1) * period, q, qd, "d", "waiting"), now + period)
    assert command is not None and command.seq == seq + 1 and "state_recovered" in cycle.diagnostics().flags
