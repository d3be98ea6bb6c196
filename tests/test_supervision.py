"""A crash is not the end of the cell: under ``mrrctl up`` (real processes on a private bus, port and
SQLite file) a service killed with SIGKILL is restarted; after the plant's restart the controller
re-syncs to its new states, after the controller's the plant holds in its safe stop until ``mrrctl
resume``, after config_api's the store has lost nothing; a service crashing in a loop stops the stack
with exit code 1; the controller and the plant killed during the first deploy, while running and
during a redeploy are back within their stated bounds. And the re-sync itself, in the pure cycle: a
plant that restarts faster than the controller's watchdog."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import yaml

from bench.stalls import StallProbe
from services.compose import COMPOSE_FILE, stack_services
from services.config_api.auth import auth_headers
from shared.model.robot import rest_configuration
from shared.runtime.cycle import ControlCycle, prepare
from shared.runtime.deployment import build_deployment, deployment_spec
from shared.runtime.motion import scenario_trajectories
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, Diagnostics, JointState, TorqueCommand, flags_raised
from stacks import ROOT, PrivateBus, free_port, launched, mrrctl_up, service_pid
from waiting import Recorder, wait_for

PAPER_2 = json.loads((ROOT / "deploy" / "assemblies" / "paper-2.json").read_text())
PAPER_5 = json.loads((ROOT / "deploy" / "assemblies" / "paper-5.json").read_text())
SUPERVISE_SLACK_S = 0.3  # the supervisor looks every 0.1 s (services.compose), its line comes through a pipe
TOLERANT = {"watchdog_periods": 250}  # this machine stalls for 30-180 ms now and then: no spurious trips


def kill(up: subprocess.Popen, module: str) -> None:
    """SIGKILL to the service running ``module`` (never to pid 0: that is our own process group)."""
    os.kill(wait_for(lambda: service_pid(up.pid, module), f"{module} running"), signal.SIGKILL)


def said(lines: list[str], text: str, after: int = 0) -> bool:
    return any(text in line for line in lines[after:])


def test_each_killed_service_is_restarted_and_the_cell_goes_on(tmp_path, monkeypatch):
    robot, keys = "sup", robot_keys("sup")
    assembly = tmp_path / "paper-2.json"
    assembly.write_text(json.dumps({**PAPER_2, "settings": {**TOLERANT, "mc_samples": 200}, "plant": TOLERANT}))
    bus, port = PrivateBus(), free_port()
    api = f"http://127.0.0.1:{port}"
    try:
        with mrrctl_up(bus, robot, port, tmp_path / "sup.sqlite3", "--assembly", str(assembly)) as (up, lines, _):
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
            resumed = subprocess.run([sys.executable, "-m", "cli.main", "resume", "--robot", robot],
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
        with mrrctl_up(bus, "loop", port, tmp_path / "loop.sqlite3", "--assembly", "none",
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


def test_a_service_killed_at_any_moment_is_back_within_its_bound(tmp_path, monkeypatch):
    """The controller, then the plant, killed with SIGKILL during the first deploy, while running and
    during a redeploy: each restart comes within the backoff the compose file states (doubled per
    restart within a minute) plus the time the machine's stalls took meanwhile (bench/stalls.py), each service is
    ready (and answering) again within its stated ready timeout, the deploys complete, and the store
    keeps every assembly and deployment."""
    robot, keys = "moments", robot_keys("moments")
    specs = {spec.name: spec for spec in stack_services(robot, "lockstep", 0, tmp_path / "x")}
    assembly = tmp_path / "paper-2.json"
    assembly.write_text(json.dumps({**PAPER_2, "settings": {**TOLERANT, "mc_samples": 200}, "plant": TOLERANT}))
    bus, port = PrivateBus(), free_port()
    api, db = f"http://127.0.0.1:{port}", tmp_path / "moments.sqlite3"
    monkeypatch.setenv("MRRCTL_TOKEN_FILE", bus.env["MRRCTL_TOKEN_FILE"])  # the token `mrrctl up` makes
    diags = Recorder(bus.session, keys.diagnostics, Diagnostics)
    states = Recorder(bus.session, keys.state, JointState)
    commands = Recorder(bus.session, keys.command, TorqueCommand)
    probe = StallProbe(0)  # the launcher's supervisor runs under the normal scheduler
    kills = []  # (service, killed at (monotonic, the probe's clock), index of the launcher's next line)

    def kill_both(launcher) -> float:
        """SIGKILL to the controller, then the plant: when (perf_counter, the recorders' clock)."""
        since = time.perf_counter()
        for service, module in (("controller", "services.controller"), ("plant", "services.plant_sim")):
            pid = wait_for(lambda: launcher.service_pid(module), f"{module} running")
            kills.append((service, time.monotonic(), len(launcher.lines)))
            os.kill(pid, signal.SIGKILL)
        return since

    def back(launcher, since: float) -> None:
        """Both killed services ready again, and answering: the new plant publishes from seq 1 again
        (it does not advance without commands), and a command answers one of its first states."""
        for service, _, mark in kills[-2:]:
            launcher.wait_said(f"{service} is ready again", mark)
        wait_for(lambda: [s for t, s in states.timed() if t > since and s.seq == 1], "the new plant's first state")
        wait_for(lambda: [c for t, c in commands.timed() if t > since and c.seq <= 50], "the new plant answered")

    try:
        with launched(bus, robot, port, db, "--assembly", str(assembly)) as launcher:
            # 1. during the first deploy: config_api answers, the POST is on its way
            launcher.wait_said("deploying paper-2 through")
            killed = kill_both(launcher)
            launcher.wait_said("running; Ctrl-C stops everything")  # deployed and the motion started all the same
            assert launcher.when("following the named trajectory 'paper'") is not None
            first_id = httpx.get(f"{api}/deployment").json()["active"]["id"]
            back(launcher, killed)

            # 2. while running
            wait_for(lambda: diags.last(lambda d: d.deployment_id == first_id and d.cycles > 300), "control running")
            killed = kill_both(launcher)
            back(launcher, killed)
            wait_for(lambda: diags.last(lambda d: d.deployment_id == first_id and d.cycles > 300), "control again")

            # 3. during a redeploy: the POST answered, the design on its way to the services
            answer = httpx.post(f"{api}/assemblies", json={**PAPER_5, "settings": {**TOLERANT, "mc_samples": 200},
                                                           "plant": TOLERANT}, headers=auth_headers(), timeout=60)
            second_id = answer.raise_for_status().json()["deployment_id"]
            killed = kill_both(launcher)
            wait_for(lambda: httpx.get(f"{api}/deployments/{second_id}").json()["status"] == "active",
                     "the redeploy active", timeout_s=90.0)
            back(launcher, killed)
            wait_for(lambda: diags.last(lambda d: d.deployment_id == second_id and d.cycles > 300), "paper-5 runs")

            # nothing lost from the store
            listed = httpx.get(f"{api}/deployments").json()
            assert [(d["id"], d["status"]) for d in listed["deployments"]] == [(second_id, "active"),
                                                                                (first_id, "superseded")]
            assert not launcher.when("stopping the stack")
            lines = launcher.lines
        assert launcher.up.returncode == 0, "".join(lines)
    finally:
        for recorder in (diags, states, commands):
            recorder.close()
        probe.stop()
        bus.close()

    # each restart within its stated backoff plus the machine's stalls; ready within the stated timeout
    restarts: dict[str, int] = {}
    for service, killed_at, mark in kills:
        spec = specs[service]
        restarts[service] = restarts.get(service, 0) + 1
        backoff = spec.restart_backoff_s * 2 ** (restarts[service] - 1)
        assert launcher.when(f"{service} exited with code -9 (SIGKILL); restart {restarts[service]} within a "
                             f"minute (limit {spec.restart_limit_per_minute}) in {backoff:g} s", mark), lines[mark:]
        restarted = launcher.when(f"restarting {service}:", mark)
        stall = probe.lost_within(killed_at, restarted)
        assert restarted - killed_at <= backoff + stall + SUPERVISE_SLACK_S, (service, restarted - killed_at, stall)
        assert launcher.when(f"{service} is ready again", mark) - restarted <= spec.ready.timeout_s
