"""A multi-host cell (issue 15): plant, controller and config_api on three hosts (Linux network
namespaces made here, bench.multihost.Cell), each a Zenoh client of one router over TLS with mutual
authentication and the router's access-control policy. The test runs in the router's namespace:
it deploys over HTTP, sees the tracking, kills the router (both watchdogs act), restarts it and
resumes the stack with ``mrrctl resume``, with nothing lost in config_api's store.

Skipped, with the reason, where network namespaces cannot be made (not root, ``ip netns`` refused)."""
from __future__ import annotations

import json
import secrets
import subprocess
import sys

import httpx
import pytest

from bench.multihost import HOSTS, Cell, unavailable
from services.bus import close_session, wait_alive
from services.config_api.client import deploy_and_wait
from services.compose import free_port
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, TorqueCommand
from stacks import ROOT, STALL_TOLERANT
from waiting import Recorder, wait_for

# identifiable (`-m multihost` / `-m "not multihost"`); a Zenoh call blocked in native code never
# returns to Python for a signal: end the run from a thread
# thread: a hang in native Zenoh code takes no signal; the limit is far above the test's own waits (a loaded
# machine has taken over 120 s), since it ends the whole run
pytestmark = [pytest.mark.multihost, pytest.mark.timeout(400, method="thread")]
ROBOT = "cell"
SCENARIO_JSON = json.loads((ROOT / "deploy" / "scenarios" / "paper-assemblies.json").read_text())


@pytest.fixture
def cell(tmp_path, monkeypatch):
    reason = unavailable()
    if reason is not None:
        print(f"multi-host test skipped: {reason}")
        pytest.skip(reason)
    token = secrets.token_urlsafe(16)
    monkeypatch.setenv("MRRCTL_TOKEN", token)  # the test's requests to config_api carry it
    with Cell(tmp_path, token) as c:
        yield c
        procs = c.stop()
        unclean = [(host, p.returncode) for p, host in procs.items() if p.returncode != 0]
        assert not unclean, f"services that did not shut down cleanly on SIGINT: {unclean}"


def test_cell_tracks_survives_a_router_restart_and_resumes(cell):
    keys = robot_keys(ROBOT)
    cell.start_router()
    api = cell.start_stack(ROBOT, "realtime", free_port())
    session = cell.session()
    recorders = []
    try:
        for service in HOSTS:
            wait_for(lambda: wait_alive(session, keys.alive(service), 0.2) or cell.ended(),
                     f"{service} coming up")
            assert not cell.ended(), f"a service ended: {cell.ended()}"
        diagnostics, states, commands = recorders[:] = [Recorder(session, keys.diagnostics, Diagnostics),
                                                        Recorder(session, keys.state, JointState),
                                                        Recorder(session, keys.command, TorqueCommand)]
        body = {**json.loads((ROOT / "deploy" / "assemblies" / "paper-5.json").read_text()),
                "settings": {**SCENARIO_JSON["control"], **STALL_TOLERANT},
                "plant": {**SCENARIO_JSON["plant"], **STALL_TOLERANT}}
        deployment = deploy_and_wait(api, body, 60.0, "test_multihost")["id"]
        headers = {"Authorization": f"Bearer {cell.token}"}
        httpx.post(f"{api}/trajectory", json={"kind": "named", "name": "paper"}, headers=headers).raise_for_status()
        try:
            wait_for(lambda: diagnostics.last(lambda d: d.deployment_id == deployment
                                              and d.mode == "trajectory" and d.cycles > 500), "tracking on the plant host")
        except AssertionError as e:  # what each host said, and what the test saw last
            raise AssertionError(f"{e}; last diagnostics {diagnostics.last()}; last state "
                                 f"{states.last()}; logs: " + " | ".join(
                                     f"{h}: {cell.log(h)[-1200:]}" for h in HOSTS)) from None
        wait_for(lambda: sum(c.deployment_id == deployment for c in commands.items) > 500, "commands arriving")
        stored = httpx.get(f"{api}/deployments", headers=headers).raise_for_status().json()

        cell.kill_router()  # both watchdogs act: the plant stops safely, the controller reports the fault
        wait_for(lambda: "safe state" in cell.log("plant"), "the plant's safe stop (its log)")
        wait_for(lambda: "fault: no valid state" in cell.log("controller"), "the controller's fault (its log)")
        assert all(p.poll() is None for p in cell.procs), "a service ended when the router went"

        mark = len(states.items)
        cell.start_router()
        safe = wait_for(lambda: next((s for s in states.items[mark:] if s.status == "safe_stop"), None),
                        "the plant's state after the restart")
        assert safe.deployment_id == ""  # it stays stopped until the operator resumes
        faulted = len(diagnostics.items), diagnostics.last().cycles  # (the cycles stop in the fault)
        resume = subprocess.run([sys.executable, "-m", "cli.main", "resume", "--robot", ROBOT, "--zenoh",
                                 str(cell.configs["client"])], cwd=ROOT, env=cell.env(), capture_output=True,
                                text=True, timeout=60)
        assert resume.returncode == 0, resume.stdout + resume.stderr
        after = len(states.items)
        ok = wait_for(lambda: next((s for s in states.items[after:] if s.status == "ok"
                                    and s.deployment_id == deployment), None), "control again after the resume")
        wait_for(lambda: any(c.seq > ok.seq and c.deployment_id == deployment for c in commands.items),
                 "a command answering the resumed plant")
        wait_for(lambda: next((d for d in diagnostics.items[faulted[0]:] if d.deployment_id == deployment and
                               d.mode in ("hold", "trajectory") and d.cycles > faulted[1] + 500), None),
                 "the controller cycling again")  # (after the resume: not the tracking before the router went)
        assert "resumed from the safe state" in cell.log("plant")
        assert httpx.get(f"{api}/deployments", headers=headers).raise_for_status().json() == stored
    finally:
        for r in recorders:
            r.close()
        close_session(session)
