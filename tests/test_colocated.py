"""The co-located stack (``mrrctl up --co-located``): plant_sim running the control cycle in its own
process, and config_api, as real processes on a private Zenoh bus, driven over HTTP and the bus."""
from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest

from services.compose import stack_services
from services.config_api.client import deploy_and_wait
from services.compose import Stack
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, TorqueCommand, TrajectoryRequest, encode
from stacks import ROOT, STALL_TOLERANT, PrivateBus, free_port, wait_gone
from test_services_loop import _first_of, _limits_by_dof, _offline_error, _trajectory_start
from waiting import Recorder, wait_for

ROBOT = "colo"
SCENARIO_JSON = json.loads((ROOT / "deploy" / "scenarios" / "paper-assemblies.json").read_text())


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    bus = PrivateBus()
    port = free_port()
    services = stack_services(ROBOT, "lockstep", port, tmp_path_factory.mktemp("colo") / "colo.sqlite3",
                              co_located=True)
    out = io.StringIO()
    stack = Stack(services, env=bus.env, out=out, colour=False, session=bus.session)
    keys = robot_keys(ROBOT)
    recorders = {name: Recorder(bus.session, key, cls) for name, key, cls in
                 (("states", keys.state, JointState), ("commands", keys.command, TorqueCommand),
                  ("diagnostics", keys.diagnostics, Diagnostics))}
    pids = []
    try:
        stack.start()
        pids += stack.pids
        yield {"api": f"http://127.0.0.1:{port}", "bus": bus, "out": out, "keys": keys, "services": services,
               **recorders}
    finally:
        for recorder in recorders.values():
            recorder.close()
        stack.stop()
        bus.close()
        assert wait_gone(pids), out.getvalue()[-3000:]


def _deploy(system, name: str) -> dict:
    body = {**json.loads((ROOT / "deploy" / "assemblies" / f"{name}.json").read_text()),
            "settings": {**SCENARIO_JSON["control"], **STALL_TOLERANT},
            "plant": {**SCENARIO_JSON["plant"], **STALL_TOLERANT}}
    return deploy_and_wait(system["api"], body, 60.0, "test")


def _diagnostics(system, dep_id: str, mode: str | None = None, min_time: float = -1.0) -> Diagnostics:
    return wait_for(lambda: system["diagnostics"].last(
        lambda d: d.deployment_id == dep_id and (mode is None or d.mode == mode) and d.time >= min_time),
        f"diagnostics of {dep_id!r} in mode {mode!r} at t >= {min_time}")


def test_the_stack_has_no_controller_service(system):
    assert [s.name for s in system["services"]] == ["plant", "config_api"]
    plant = next(s for s in system["services"] if s.name == "plant")
    assert plant.command[-2:] == ("--control", "co-located")
    assert all("controller" not in s.depends_on for s in system["services"])


def test_tracks_the_paper_trajectory_and_publishes_on_the_usual_keys(system):
    dep = _deploy(system, "paper-5")["id"]
    httpx.post(f"{system['api']}/trajectory", json={"kind": "named", "name": "paper"}).raise_for_status()
    _diagnostics(system, dep, "trajectory")
    t0 = _trajectory_start(_first_of(system["diagnostics"], dep, "trajectory"), "paper-5")
    _diagnostics(system, dep, "trajectory", min_time=t0 + 3.0)
    errors = [d.error_norm for d in system["diagnostics"].items
              if d.deployment_id == dep and d.mode == "trajectory" and t0 + 1.0 <= d.time <= t0 + 3.0]
    assert len(errors) >= 5
    service, offline = float(np.mean(errors)), _offline_error("paper-5", 1.0, 3.0)
    assert service < 0.02 and 0.5 * offline < service < 1.5 * offline + 1e-3, (service, offline)
    # states and commands on the bus (several kHz here: this test's subscribers may lose some under
    # load): every command answers a state of its deployment, in the limits
    states = {s.seq for s in system["states"].items if s.deployment_id == dep}
    commands = [c for c in system["commands"].items if c.deployment_id == dep]
    assert len(commands) > 500
    lowest, highest = min(states), max(states)
    seen = [c for c in commands if lowest <= c.seq <= highest]
    assert len({c.seq for c in seen} - states) <= 0.05 * len(seen)
    assert all(b.seq > a.seq for a, b in zip(commands, commands[1:]))  # one command per state, in order
    for c in commands:
        assert c.tau.shape == (6,) and np.all(np.isfinite(c.tau)) and np.all(np.abs(c.tau) <= _limits_by_dof[6])
    # no state of another joint count while tracking (a switch from another robot may drop a few of its last)
    tracking = _first_of(system["diagnostics"], dep, "trajectory").dropped.get("dof", 0)
    assert system["diagnostics"].last(lambda d: d.deployment_id == dep).dropped.get("dof", 0) == tracking


def test_redeploy_and_trajectory_requests_over_the_bus(system):
    active = httpx.get(f"{system['api']}/deployment").json()["active"]  # (what another test left, if any)
    if active is None or active["assembly_name"] != "paper-5":
        active = {"id": _deploy(system, "paper-5")["id"]}
    httpx.post(f"{system['api']}/trajectory", json={"kind": "named", "name": "paper"}).raise_for_status()
    _diagnostics(system, active["id"], "trajectory")
    dep = _deploy(system, "paper-1")["id"]  # another robot: the plant rebuilds, the cycle switches
    first = _diagnostics(system, dep)
    assert first.dof == 4
    wait_for(lambda: system["commands"].last(lambda c: c.deployment_id == dep and c.tau.size == 4), "4-joint commands")
    system["bus"].session.put(system["keys"].trajectory, encode(TrajectoryRequest("hold")))  # whatever ran before
    held = _diagnostics(system, dep, "hold", min_time=first.time + 0.2)
    goal = np.array(held.q_d) + np.array([0.1, -0.05, 0.05, 0.1])
    system["bus"].session.put(system["keys"].trajectory,
                              encode(TrajectoryRequest("move", target=goal.tolist(), duration_s=1.0)))
    moving = _diagnostics(system, dep, "move")
    arrived = _diagnostics(system, dep, "hold", min_time=moving.time + 1.0)
    np.testing.assert_allclose(arrived.q_d, goal, atol=1e-12)
    settled = _diagnostics(system, dep, "hold", min_time=arrived.time + 0.5)
    assert np.max(np.abs(np.array(settled.q) - goal)) < 5e-3
    assert "controller: deployment" in system["out"].getvalue()  # the cycle's log, from the plant process
