"""The whole system as separate processes on a private Zenoh bus: plant_sim (lockstep), controller and
config_api of deploy/compose.yaml, driven over HTTP and watched on the bus; then ``mrrctl up``."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import httpx
import numpy as np
import pytest

from services.bus import close_session, open_session
from services.cli.deploy import deploy_and_wait
from services.cli.main import main as mrrctl
from shared.assembly import load_assembly
from shared.keys import robot_keys
from shared.messages import Diagnostics, JointState
from shared.model import build_model
from shared.motion import named_trajectory, scenario_trajectories
from shared.simulation import load_scenario, run
from stacks import ROOT, STALL_TOLERANT, PrivateBus, free_port, started_stack, wait_gone
from waiting import Recorder, wait_for

ROBOT = "e2e"
SCENARIO = load_scenario("paper-assemblies")  # the paper's Sec. IV conditions: plant and control settings
SCENARIO_JSON = json.loads((ROOT / "deploy" / "scenarios" / "paper-assemblies.json").read_text())
TRACK_S = 4.0  # simulated seconds of the named trajectory compared with the offline run


def first(collector: Recorder, predicate, timeout_s: float, start: int = 0):
    """The first message from index ``start`` on that satisfies ``predicate``."""
    return wait_for(lambda: next((m for m in collector.items[start:] if predicate(m)), None), timeout_s=timeout_s)


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    bus = PrivateBus()
    stack, out, port = started_stack(bus, ROBOT, tmp_path_factory.mktemp("e2e") / "e2e.sqlite3")
    keys = robot_keys(ROBOT)
    diagnostics, states, pids = Recorder(bus.session, keys.diagnostics, Diagnostics), None, []
    try:
        pids += stack.pids
        states = Recorder(bus.session, keys.state, JointState)
        yield {"api": f"http://127.0.0.1:{port}", "bus": bus, "out": out, "diagnostics": diagnostics,
               "states": states}
    finally:
        for collector in (diagnostics, states):
            if collector is not None:
                collector.close()
        stack.stop()
        bus.close()
        assert wait_gone(pids), out.getvalue()[-3000:]


def deploy(system, name: str) -> dict:
    """POST a shipped assembly with the scenario's settings (stall-tolerant watchdogs) until active."""
    body = {**json.loads((ROOT / "deploy" / "assemblies" / f"{name}.json").read_text()),
            "settings": {**SCENARIO_JSON["control"], **STALL_TOLERANT},
            "plant": {**SCENARIO_JSON["plant"], **STALL_TOLERANT}}
    return deploy_and_wait(system["api"], body, 60.0, "test")


def controlling(system, deployment_id: str, timeout_s: float) -> bool:
    """Whether diagnostics of ``deployment_id`` arrive within ``timeout_s`` from now showing its loop
    running (not in fault: the plant may have gone to its safe state in a stall of a loaded machine,
    which only a fresh deployment or a resume leaves)."""
    diagnostics, mark = system["diagnostics"], len(system["diagnostics"].items)
    try:
        first(diagnostics, lambda d: d.deployment_id == deployment_id and d.dof == 6 and d.mode != "fault",
              timeout_s, mark)
    except AssertionError:
        return False
    return True


@pytest.fixture
def deployed(system) -> dict:
    """The system controlling a 6-joint robot: the active deployment (paper-5 deployed if none is, or
    if its loop does not run, so that a test runs alone and in any order)."""
    active = httpx.get(f"{system['api']}/deployment").json()["active"]
    if active is None or not controlling(system, active["id"], 5.0):
        deploy(system, "paper-5")
        active = httpx.get(f"{system['api']}/deployment").json()["active"]
    assert controlling(system, active["id"], 60.0), active
    return active


def tracking(system, deployment_id: str, seconds: float) -> tuple[list, np.ndarray]:
    """Diagnostics of ``seconds`` simulated seconds of the named trajectory on this deployment."""
    diagnostics = system["diagnostics"]
    begin = first(diagnostics, lambda d: d.deployment_id == deployment_id and d.mode == "trajectory", 60.0)
    first(diagnostics, lambda d: d.deployment_id == deployment_id and d.time >= begin.time + seconds, 120.0)
    window = [d for d in diagnostics.items if d.deployment_id == deployment_id and d.mode == "trajectory"
              and begin.time <= d.time <= begin.time + seconds]
    return window, np.array([d.error_norm for d in window])


def offline_rms(name: str, q0: np.ndarray, seconds: float) -> float:
    """RMS of the error norm the in-process simulation gives for the same robot, settings and
    trajectory, with the measurement noise the diagnostics' error (measured q) carries added."""
    assembly = load_assembly(name)
    model = build_model(assembly)
    trajectory = named_trajectory("paper", model, q0, scenario_trajectories())
    result = run(assembly, SCENARIO.plant, SCENARIO.control, trajectory, seconds, "robust")
    true_rms_sq = np.mean(result.error_norm ** 2)
    return float(np.sqrt(true_rms_sq + model.dof * SCENARIO.plant.sigma_q ** 2))


def test_deploy_track_and_redeploy(system):
    api, diagnostics = system["api"], system["diagnostics"]
    initial = deploy(system, "paper-5")
    assert initial["status"] == "active" and initial["summary"]["dof"] == 6
    hold = first(diagnostics, lambda d: d.deployment_id == initial["id"] and d.mode == "hold" and d.q_d, 30.0)
    answer = httpx.post(f"{api}/trajectory", json={"kind": "named", "name": "paper"})
    assert answer.status_code == 202, answer.text
    window, errors = tracking(system, initial["id"], TRACK_S)
    assert len(window) >= 10  # diagnostics come at ~50 Hz of wall time
    networked = float(np.sqrt(np.mean(errors ** 2)))
    offline = offline_rms("paper-5", np.asarray(hold.q_d), TRACK_S)
    print(f"tracking error RMS: networked {networked:.4g} rad, offline {offline:.4g} rad")
    assert 0.5 * offline < networked < 2.0 * offline, (networked, offline)
    assert max(d.missed_deadlines for d in window) == 0  # lockstep: no deadlines to miss

    # reconfigure: the plant reloads with paper-2's joints and the named trajectory resumes on it
    start = len(system["states"].items)
    second = deploy(system, "paper-2")
    assert second["status"] == "active" and second["id"] != initial["id"]
    assert httpx.get(f"{api}/deployments/{initial['id']}").json()["status"] == "superseded"
    state = first(system["states"], lambda s: s.deployment_id == second["id"], 30.0, start)
    assert state.q.size == build_model(load_assembly("paper-2")).dof
    assert "running 'paper-2' (6 joints)" in system["out"].getvalue()
    window, errors = tracking(system, second["id"], 2.0)
    assert window and float(np.sqrt(np.mean(errors ** 2))) < 2.0 * networked + 0.01


def test_invalid_assembly_leaves_the_running_loop_alone(system, deployed):
    api, diagnostics = system["api"], system["diagnostics"]
    before = httpx.get(f"{api}/deployment").json()
    active = before["active"]["id"]
    bad = {"name": "bad", "library": "improv", "modules": ["1", "21", "4", "22", "5", "23", "16", "4"]}
    answer = httpx.post(f"{api}/assemblies", json=bad)
    assert answer.status_code == 422
    assert answer.json()["detail"]["where"] == "assembly.modules[7] (module '4')"
    assert "connector" in answer.json()["detail"]["reason"]
    mark = len(diagnostics.items)
    latest = first(diagnostics, lambda d: True, 5.0, mark)
    later = first(diagnostics, lambda d: d.cycles > latest.cycles + 200, 30.0, mark)
    assert {d.deployment_id for d in diagnostics.items[mark:]} == {active}
    assert later.mode in ("trajectory", "hold")
    after = httpx.get(f"{api}/deployment").json()
    assert after["active"] == before["active"] and after["latest"] == before["latest"]


def test_cli_deploy_and_watch(system, deployed, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MRRCTL_ZENOH_PORT", str(system["bus"].port))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "bad", "library": "improv", "modules": ["1", "4", "99"]}))
    assert mrrctl(["deploy", str(bad), "--api", system["api"]]) == 2
    assert "assembly.modules[2]: unknown module ID '99'" in capsys.readouterr().err
    assert mrrctl(["watch", "--robot", ROBOT, "--json", "--count", "3"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    active = httpx.get(f"{system['api']}/deployment").json()["active"]["id"]
    assert len(lines) == 3 and all(d["deployment_id"] == active and d["dof"] == 6 for d in lines)


def test_move_ends_at_the_target_and_out_of_limit_is_refused(system, deployed):
    api, diagnostics, active = system["api"], system["diagnostics"], deployed
    model = build_model(load_assembly(active["assembly_name"]))
    lim = model.limits
    answer = httpx.post(f"{api}/trajectory", json={"kind": "move", "target": [lim.position_upper[0] + 0.1] + [0.0] *
                                                   (model.dof - 1)})
    assert answer.status_code == 422 and answer.json()["detail"]["where"] == "trajectory.target[0]"
    answer = httpx.post(f"{api}/trajectory", json={"kind": "move", "target": [0.0] * (model.dof + 1)})
    assert answer.status_code == 422 and answer.json()["detail"]["where"] == "trajectory.target"
    # stop where the robot is, then move from there
    mark = len(diagnostics.items)
    assert httpx.post(f"{api}/trajectory", json={"kind": "hold"}).status_code == 202
    held = first(diagnostics, lambda d: d.mode == "hold", 30.0, mark)
    held = first(diagnostics, lambda d: d.time > held.time + 0.2, 30.0, mark)
    start, target = np.asarray(held.q_d), np.array([0.3, -0.25, 0.2, 0.35, -0.3, 0.25])[:model.dof]
    # shortest rest-to-rest quintic within half the limits: peak velocity 15/8 d/T, acceleration 10/sqrt(3) d/T^2
    d = np.abs(target - start)
    fastest = max(np.max(15 / 8 * d / (0.5 * lim.velocity)),
                  np.max(np.sqrt(10 / np.sqrt(3) * d / (0.5 * lim.acceleration))))
    answer = httpx.post(f"{api}/trajectory", json={"kind": "move", "target": target.tolist(),
                                                   "duration_s": 0.8 * fastest})
    assert answer.status_code == 422 and answer.json()["detail"]["where"] == "trajectory.duration_s"
    mark = len(diagnostics.items)
    duration = 1.25 * fastest
    answer = httpx.post(f"{api}/trajectory", json={"kind": "move", "target": target.tolist(), "duration_s": duration})
    assert answer.status_code == 202, answer.text
    moving = first(diagnostics, lambda d: d.mode == "move", 30.0, mark)
    done = first(diagnostics, lambda d: d.mode == "hold" and d.time > moving.time, 60.0, mark)
    assert duration - 0.2 < done.time - moving.time < duration + 0.5  # diagnostics come every ~0.05 s
    first(diagnostics, lambda d: d.time >= done.time + 1.0, 30.0, mark)
    after = [d for d in diagnostics.items[mark:] if done.time <= d.time <= done.time + 1.0]
    assert all(d.mode == "hold" and np.allclose(d.q_d, target, atol=1e-9) for d in after)  # the reference is the target
    # and so is the robot, within 0.02 rad per joint over the second after the move (the PID with
    # Coulomb friction settles slowly; measurement noise is 4e-4 rad)
    assert np.abs(np.mean([d.q for d in after], axis=0) - target).max() < 0.02


def children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        kids.append(int(entry))
            except (FileNotFoundError, ProcessLookupError):
                pass
    return kids


@contextlib.contextmanager
def mrrctl_up(bus: PrivateBus, robot: str, port: int, db: Path, *options: str):
    """``mrrctl up --lockstep`` on the private bus, running (its services started and the assembly
    deployed): yields the launcher, its output lines so far and its services' pids. On leaving, a
    launcher still running is killed with its services; none of them may be left."""
    up = subprocess.Popen([sys.executable, "-m", "services.cli.main", "up", "--lockstep", "--robot", robot,
                           "--port", str(port), "--db", str(db), *options],
                          env=bus.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(up.stdout), daemon=True)
    reader.start()
    services = []
    try:
        wait_for(lambda: up.poll() is not None or any("running; Ctrl-C stops everything" in line for line in lines),
                 "mrrctl up running", timeout_s=90.0, poll_s=0.1)
        assert up.poll() is None, "".join(lines)
        services = children(up.pid)
        yield up, lines, services
    finally:
        if up.poll() is None:  # the test failed with the launcher running: its services die with it
            services = services or children(up.pid)
            up.kill()
            up.wait()
            for pid in services:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        reader.join(5)
    assert wait_gone(services), "".join(lines)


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
