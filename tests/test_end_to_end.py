"""The whole system as separate processes on a private Zenoh bus: plant_sim (lockstep), controller and
config_api of deploy/compose.yaml, driven over HTTP and watched on the bus (``mrrctl up``: test_up.py)."""
from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from services.config_api.client import deploy_and_wait
from cli.main import main as mrrctl
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.runtime.motion import named_trajectory, scenario_trajectories
from shared.sim.simulation import load_scenario, run
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState
from stacks import ROOT, STALL_TOLERANT, PrivateBus, started_stack, wait_gone
from waiting import Recorder, first

ROBOT = "e2e"
SCENARIO = load_scenario("paper-assemblies")  # the paper's Sec. IV conditions: plant and control settings
SCENARIO_JSON = json.loads((ROOT / "deploy" / "scenarios" / "paper-assemblies.json").read_text())
TRACK_S = 4.0  # simulated seconds of the named trajectory compared with the offline run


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
