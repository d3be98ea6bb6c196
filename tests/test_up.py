"""The start-up as a user meets it (real processes on a private bus, port and SQLite file): ``mrrctl up``
deploys, says the named trajectory runs only once the controller confirms it, stops on SIGINT; on
the TLS bus every service runs with its own identity. A motion requested before the controller has
any state waits for the first one and starts there. In a module of its own: no other stack runs
beside these."""
from __future__ import annotations

import json
import re
import signal

import httpx
import numpy as np

from services.bus import close_session, open_session
from cli.main import main as mrrctl
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.runtime.motion import named_trajectory, scenario_trajectories
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, TorqueCommand, motion_outcome
from stacks import ROOT, STALL_TOLERANT, PrivateBus, free_port, mrrctl_up, shipped_stack, started_stack, wait_gone
from waiting import Recorder, first, wait_for


def test_mrrctl_up_lockstep_deploys_and_stops_on_sigint(tmp_path):
    bus = PrivateBus()
    port = free_port()
    try:
        with mrrctl_up(bus, "e2e-up", port, tmp_path / "up.sqlite3") as (up, lines, services):
            diagnostics = Recorder(bus.session, robot_keys("e2e-up").diagnostics, Diagnostics)
            assert len(services) == 3
            active = httpx.get(f"http://127.0.0.1:{port}/deployment").json()["active"]
            assert active["assembly_name"] == "paper-5"
            seen = first(diagnostics, lambda d: d.deployment_id == active["id"] and d.cycles > 100, 30.0)
            assert seen.dof == 6
            # it said the motion started only with the controller's word for it (config_api waits for that)
            said = next(line for line in lines if "following the named trajectory 'paper'" in line)
            request_id = re.search(r"\(request (\w+), started by the controller\)", said).group(1)
            assert motion_outcome(first(diagnostics, lambda d: motion_outcome(d, request_id), 30.0),
                                  request_id) == ("started", "")
            assert first(diagnostics, lambda d: d.mode == "trajectory", 30.0).deployment_id == active["id"]
            diagnostics.close()
            up.send_signal(signal.SIGINT)
            assert up.wait(30) == 0, "".join(lines)
    finally:
        bus.close()
    assert "stopped" in lines[-1]


def test_mrrctl_up_secure_runs_every_service_with_its_identity_on_the_tls_bus(tmp_path):
    bus = PrivateBus(session=False)  # the secure stack takes the anchor port, over TLS
    port, certdir, keys = free_port(), tmp_path / "pki", robot_keys("e2e-secure")
    try:
        with mrrctl_up(bus, "e2e-secure", port, tmp_path / "secure.sqlite3", "--secure", str(certdir)) \
                as (up, lines, services):
            assert any(f"secure bus: identities created in {certdir}" in line for line in lines), "".join(lines)
            configs = {}
            for pid in services:
                with open(f"/proc/{pid}/environ", "rb") as f:
                    env = dict(v.split(b"=", 1) for v in f.read().split(b"\0") if b"=" in v)
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    name = f.read().split(b"\0")[2].decode().rsplit(".", 1)[1]  # python -m services.<name>
                configs[name] = env[b"MRRCTL_ZENOH_CONFIG"].decode()
            assert configs == {"plant_sim": str(certdir / "plant.json5"),
                               "controller": str(certdir / "controller.json5"),
                               "config_api": str(certdir / "config_api.json5")}
            client = open_session(certdir / "client.json5", port=bus.port)
            plain_session = open_session(port=bus.port)  # a plain-TCP peer on the same port
            try:
                diagnostics = Recorder(client, keys.diagnostics, Diagnostics)
                plain = Recorder(plain_session, keys.diagnostics, Diagnostics)
                seen = first(diagnostics, lambda d: d.mode == "trajectory" and d.cycles > 100, 30.0)
                assert seen.dof == 6 and seen.deployment_id
                assert plain.items == [] and list(plain_session.info.peers_zid()) == []
                diagnostics.close()
                plain.close()
            finally:
                close_session(client)
                close_session(plain_session)
            up.send_signal(signal.SIGINT)
            assert up.wait(30) == 0, "".join(lines)
        # the second start reads the identities made by the first
        with mrrctl_up(bus, "e2e-secure", port, tmp_path / "secure.sqlite3", "--secure", str(certdir),
                       "--assembly", "none") as (up, lines, _):
            assert any(f"secure bus: identities read from {certdir}" in line for line in lines), "".join(lines)
            up.send_signal(signal.SIGINT)
            assert up.wait(30) == 0, "".join(lines)
    finally:
        bus.close()


def test_mrrctl_up_secure_refuses_a_service_without_a_bus_identity(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MRRCTL_TOKEN_FILE", str(tmp_path / "token"))
    compose = tmp_path / "compose.yaml"
    compose.write_text("services:\n  plant: {command: [x]}\n  logger: {command: [x]}\n")
    assert mrrctl(["up", "--compose", str(compose), "--secure", str(tmp_path / "pki"), "--assembly", "none"]) == 2
    assert "--secure: service(s) ['logger'] have no bus identity" in capsys.readouterr().err
    assert not (tmp_path / "pki").exists()


def test_a_motion_requested_before_the_first_state_starts_at_that_state(tmp_path):
    """The controller and config_api run, the plant not yet: the request waits, then starts at the
    plant's first state, from its position."""
    robot = "early"
    keys = robot_keys(robot)
    bus = PrivateBus()
    stacks, pids = [], []
    try:
        stack, out, port = started_stack(bus, robot, tmp_path / "early.sqlite3", only=("controller", "config_api"))
        stacks.append(stack)
        api = f"http://127.0.0.1:{port}"
        diagnostics = Recorder(bus.session, keys.diagnostics, Diagnostics)
        states, commands = Recorder(bus.session, keys.state, JointState), Recorder(bus.session, keys.command,
                                                                                    TorqueCommand)
        body = {**json.loads((ROOT / "deploy" / "assemblies" / "paper-2.json").read_text()),
                "settings": {"mc_samples": 200, **STALL_TOLERANT}, "plant": STALL_TOLERANT}
        deployment_id = httpx.post(f"{api}/assemblies", json=body, timeout=60).json()["deployment_id"]
        wait_for(lambda: (httpx.get(f"{api}/deployment").json()["active"] or {}).get("id") == deployment_id,
                 "the deployment active (the controller took it, with no plant)")
        answer = httpx.post(f"{api}/trajectory", json={"kind": "named", "name": "paper", "wait_s": 1.0}, timeout=30)
        assert answer.status_code == 504, answer.text  # not started, and said so with the controller's reason
        assert answer.json()["detail"] == {"where": "controller", "reason": "the motion did not start within 1 s: "
                                           "waiting for the first state"}
        waiting = first(diagnostics, lambda d: d.motions, 30.0)
        request_id = waiting.motions[-1]["id"]
        assert motion_outcome(waiting, request_id) == ("waiting", "waiting for the first state")
        assert "trajectory_refused" not in waiting.flag_counts and waiting.mode == "hold"

        plant, plant_out = shipped_stack(bus, robot, tmp_path / "early.sqlite3", port, only=("plant",))
        stacks.append(plant)
        plant.start()
        pids += plant.pids + stack.pids
        started = first(diagnostics, lambda d: motion_outcome(d, request_id) == ("started", ""), 60.0)
        assert started.deployment_id == deployment_id
        # it started at the first state answered, from that state's position
        answered = first(commands, lambda c: c.deployment_id == deployment_id, 30.0)
        at = first(states, lambda s: s.seq == answered.seq and s.deployment_id == deployment_id, 30.0)
        tracking = first(diagnostics, lambda d: d.mode == "trajectory" and d.time > at.time, 30.0)
        expected = named_trajectory("paper", build_model(load_assembly("paper-2")), at.q, scenario_trajectories())
        np.testing.assert_allclose(tracking.q_d, expected.sample(tracking.time - at.time).q, atol=1e-9)
        for recorder in (diagnostics, states, commands):
            recorder.close()
    finally:
        for stack in reversed(stacks):
            stack.stop()
        bus.close()
    assert wait_gone(pids)
