"""Topology discovery (#17): the Topology and ReconfigureRequest messages, the pure chain rules, and the
whole stack as real processes (plant_sim in lockstep, controller, config_api on uvicorn with SQLite)
on a private bus: the simulated robot reconfigured live, redeployed by policy auto, by confirm only
after the accept, and an invalid or malformed topology refused with paper-5 left running; the live
view (services.view, as ``mrrctl up --view`` starts it) and ``mrrctl watch`` show the pending one."""
from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest

from websockets.sync.client import connect

from cli.main import main as mrrctl
from services.telemetry.live_view import TOPOLOGY
from services.view import view_services
from shared.core.errors import InputError
from shared.model.topology import chain_of, remounted, shipped_name
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, ReconfigureRequest, Topology, TorqueCommand, decode, encode
from stacks import ROOT, STALL_TOLERANT, PrivateBus, free_port, shipped_stack, wait_gone
from test_view import SUBPROTOCOL, FoxgloveClient
from waiting import TIMEOUT_S, Collector, Recorder, first, wait_for

ROBOT = "topo"
SCENARIO_JSON = json.loads((ROOT / "deploy" / "scenarios" / "paper-assemblies.json").read_text())
PAPER_2 = ["1", "21", "4", "22", "5", "23"]
PAPER_5 = ["1", "21", "4", "22", "8", "5", "23", "16"]
OVERRIDE = {"description": "heavier payload tolerance", "relative": {"mass": 0.2, "inertia": 0.2, "com": 0.05,
                                                                    "friction": 0.15, "motor_inertia": 0.05}}


# ---------------------------------------------------------------------------------------------
# The messages and the pure rules
# ---------------------------------------------------------------------------------------------
def test_topology_round_trip_and_bad_fields_named():
    msg = Topology(3, 1.7e9, "improv", PAPER_2, "plant_sim")
    assert decode(encode(msg), Topology) == msg
    for bad, words in ((Topology(1, 1.7e9, "../etc", PAPER_2), "library: must be a library name"),
                       (Topology(1, 1.7e9, "improv", []), "modules: must be a list of 1 to 200"),
                       (Topology(1, 1.7e9, "improv", ["1", ""]), "modules[1]: must not be empty"),
                       (Topology(1, -1.0, "improv", PAPER_2), "time: must be a positive Unix time")):
        with pytest.raises(InputError, match=words.replace("[", r"\[")):
            decode(encode(bad), Topology)


def test_a_new_chain_keeps_the_mounting_and_takes_the_shipped_name():
    mounted = {"name": "x", "library": "improv", "modules": PAPER_5, "gravity": [0.0, 0.0, -9.81],
               "base_pose": np.eye(4).tolist()}
    body = remounted(mounted, "improv", PAPER_2, "fallback")
    assert body["name"] == "paper-2" and body["gravity"] == mounted["gravity"] and chain_of(body) == (
        "improv", tuple(PAPER_2))
    assert remounted(None, "improv", ["1", "21"], "topology-4") == {"name": "topology-4", "library": "improv",
                                                                   "modules": ["1", "21"]}
    assert shipped_name("panda", PAPER_2) is None


# ---------------------------------------------------------------------------------------------
# The stack
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def system(tmp_path_factory):
    bus = PrivateBus()
    port, view_port = free_port(), free_port()
    stack, out = shipped_stack(bus, ROBOT, tmp_path_factory.mktemp("topo") / "topo.sqlite3", port,
                               extra=view_services(ROBOT, view_port, api_port=port))
    keys = robot_keys(ROBOT)
    recorders, pids = [], []
    try:
        stack.start()
        pids += stack.pids
        recorders += [Recorder(bus.session, keys.diagnostics, Diagnostics), Recorder(bus.session, keys.state, JointState),
                      Recorder(bus.session, keys.topology, Topology),
                      Collector(bus.session, keys.command, lambda data: (time.time(), decode(data, TorqueCommand)))]
        api = f"http://127.0.0.1:{port}"
        body = {**json.loads((ROOT / "deploy" / "assemblies" / "paper-5.json").read_text()),
                "settings": {**SCENARIO_JSON["control"], **STALL_TOLERANT},
                "plant": {**SCENARIO_JSON["plant"], **STALL_TOLERANT}}
        assert httpx.post(f"{api}/assemblies", json=body, timeout=60).status_code == 202
        wait_for(lambda: (httpx.get(f"{api}/deployment").json()["active"] or {}).get("assembly_name") == "paper-5",
                 "paper-5 active")
        assert httpx.post(f"{api}/trajectory", json={"kind": "named", "name": "paper"}).status_code == 202
        assert httpx.get(f"{api}/topology").json()["policy"] == "confirm"  # the default
        diagnostics, states, topologies, commands = recorders
        yield {"api": api, "bus": bus, "out": out, "diagnostics": diagnostics, "states": states,
               "topologies": topologies, "commands": commands, "view": f"ws://127.0.0.1:{view_port}"}
    finally:
        for r in recorders:
            r.close()
        stack.stop()
        bus.close()
        assert wait_gone(pids), out.getvalue()[-3000:]


def topology_state(system) -> dict:
    return httpx.get(f"{system['api']}/topology").json()


def active(system) -> dict:
    return httpx.get(f"{system['api']}/deployment").json()["active"]


def reconfigure(system, monkeypatch, modules, *options: str) -> int:
    monkeypatch.setenv("MRRCTL_ZENOH_PORT", str(system["bus"].port))
    return mrrctl(["plant", "reconfigure", "--robot", ROBOT, *options, *modules])


def plant_topology(t: Topology, modules) -> bool:
    """A topology the plant reported for ``modules`` (not one a test put on the bus)."""
    return t.source == "plant_sim" and t.modules == modules


def reconfigured(system, monkeypatch, modules) -> Topology:
    """The plant reconfigured to ``modules``: the topology it reports for them (waited for)."""
    mark = len(system["topologies"].items)
    assert reconfigure(system, monkeypatch, modules) == 0
    return first(system["topologies"], lambda t: plant_topology(t, modules), TIMEOUT_S, mark)


def set_policy(system, policy: str) -> None:
    answer = httpx.put(f"{system['api']}/topology/policy", json={"policy": policy})
    assert answer.status_code == 200 and answer.json()["policy"] == policy, answer.text


def running(system, monkeypatch, modules) -> dict:
    """The active deployment, once it and the plant run ``modules`` (reconfigured there by policy auto:
    the tests run in any order)."""
    now = active(system)
    last = system["topologies"].last(lambda t: t.source == "plant_sim")  # not the test's own
    if not (last is not None and last.modules == modules and topology_state(system)["pending"] is None and
            httpx.get(f"{system['api']}/assemblies/{now['assembly_id']}").json()["body"]["modules"] == modules):
        set_policy(system, "auto")
        seq = reconfigured(system, monkeypatch, modules).seq
        row = wait_for(lambda: (d := topology_state(system)["detected"])["seq"] == seq and d["status"] == "deployed"
                       and d, "the chain deployed")
        now = wait_for(lambda: (a := active(system))["id"] == row["deployment_id"] and a, f"{modules} active")
    return now


def watch_topology_line(system, capsys) -> str:
    """The topology line of one ``mrrctl watch`` table."""
    capsys.readouterr()
    assert mrrctl(["watch", "--robot", ROBOT, "--count", "1", "--api", system["api"]]) == 0
    out = capsys.readouterr().out
    return next((x for x in out.splitlines() if x.startswith("topology")), out)


def first_command_of(system, deployment_id: str) -> float:
    return wait_for(lambda: next((t for t, c in system["commands"].items if c.deployment_id == deployment_id), None),
                    f"a command of {deployment_id}")


def test_the_plant_reports_its_chain_and_it_is_current(system):
    assert wait_for(lambda: system["topologies"].last(lambda t: plant_topology(t, PAPER_5)), "paper-5's topology")
    first = wait_for(lambda: topology_state(system)["history"][-1:], "the topology at config_api")[0]
    assert first["seq"] == 1 and first["modules"] == PAPER_5 and first["status"] == "current"  # deployed already


def test_auto_redeploys_the_reconfigured_robot(system, monkeypatch):
    before = running(system, monkeypatch, PAPER_5)
    set_policy(system, "auto")
    # the library's stored uncertainty override applies as for a POSTed assembly
    api = system["api"]
    assert httpx.put(f"{api}/libraries/improv/uncertainty", json=OVERRIDE).status_code == 200
    topology = reconfigured(system, monkeypatch, PAPER_2)
    row = wait_for(lambda: (d := topology_state(system)["detected"])["seq"] == topology.seq and
                   d["status"] == "deployed" and d, "the topology deployed")
    # the new chain is commanded after its detection (how soon: bench/discovery.py, target median 1 s)
    assert first_command_of(system, row["deployment_id"]) > topology.time
    now = wait_for(lambda: (a := active(system))["id"] == row["deployment_id"] and a, "the new deployment active")
    assert now["assembly_name"] == "paper-2" and now["requested_by"] == f"topology:{topology.seq}"
    assert topology_state(system)["detected"]["deployment_status"] == "active"  # what became of it, now
    assert now["settings"] == before["settings"] and now["plant"] == before["plant"]  # as the running one
    assert now["uncertainty"] == OVERRIDE and before["uncertainty"] is None
    assert httpx.delete(f"{api}/libraries/improv/uncertainty").status_code == 200
    history = httpx.get(f"{system['api']}/deployments").json()["deployments"]
    assert history[0]["id"] == row["deployment_id"] and history[0]["requested_by"] == f"topology:{topology.seq}"
    assert "reconfigured to improv" in system["out"].getvalue()
    # it tracks the named trajectory on the new chain
    assert httpx.post(f"{system['api']}/trajectory", json={"kind": "named", "name": "paper"}).status_code == 202
    diagnostics = system["diagnostics"]
    begin = wait_for(lambda: diagnostics.last(lambda d: d.deployment_id == now["id"] and d.mode == "trajectory"),
                     "the trajectory on paper-2")
    wait_for(lambda: diagnostics.last(lambda d: d.deployment_id == now["id"] and d.time > begin.time + 2.0),
             "2 s of it")
    errors = [d.error_norm for d in diagnostics.items if d.deployment_id == now["id"] and d.mode == "trajectory"]
    assert float(np.sqrt(np.mean(np.square(errors)))) < 0.05


def test_confirm_waits_for_the_accept(system, monkeypatch, capsys):
    before = running(system, monkeypatch, PAPER_2)
    set_policy(system, "confirm")
    topology = reconfigured(system, monkeypatch, PAPER_5)
    pending = wait_for(lambda: topology_state(system)["pending"], "the pending topology")
    assert pending["seq"] == topology.seq and pending["modules"] == PAPER_5
    # shown by mrrctl watch and by the live view
    line = watch_topology_line(system, capsys)
    assert line.startswith(f"topology {topology.seq} improv {PAPER_5} pending   pending {topology.seq} {PAPER_5} "
                           f"(POST /topology/{topology.seq}/accept)   policy confirm   dropped "), line
    with connect(system["view"], subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=TIMEOUT_S) as ws:
        client = FoxgloveClient(ws)
        client.subscribe({TOPOLOGY.topic})
        client.until(lambda ms: any(m["seq"] == topology.seq and m["modules"] == PAPER_5
                                    and m.get("status") == "pending" and m.get("pending_seq") == topology.seq
                                    and m.get("policy") == "confirm"
                                    for _, _, m in ms), "the pending topology in the live view")
    states = system["states"]
    mark = len(states.items)
    wait_for(lambda: len(states.items) > mark + 200, "200 more states")  # the plant waits in its safe state
    assert {s.status for s in states.items[mark:]} == {"safe_stop"}
    assert active(system)["id"] == before["id"]
    assert httpx.post(f"{system['api']}/topology/{topology.seq + 7}/accept").status_code == 404
    answer = httpx.post(f"{system['api']}/topology/{topology.seq}/accept", timeout=60)
    assert answer.status_code == 202, answer.text
    deployment_id = answer.json()["deployment_id"]
    now = wait_for(lambda: (a := active(system))["id"] == deployment_id and a, "the accepted deployment active")
    assert now["assembly_name"] == "paper-5" and now["requested_by"] == f"topology:{topology.seq}"
    assert topology_state(system)["detected"]["status"] == "deployed"


def test_an_invalid_topology_is_refused_and_paper_5_runs_on(system, monkeypatch, capsys):
    before = running(system, monkeypatch, PAPER_5)
    set_policy(system, "auto")
    bus, key = system["bus"], robot_keys(ROBOT).topology
    # a chain that cannot be built: mrrctl names the module and sends nothing; the plant itself refuses
    # such a request (from another client), and keeps running
    capsys.readouterr()
    assert reconfigure(system, monkeypatch, ["1", "21", "99"]) == 2
    assert "assembly.modules[2]: unknown module ID '99'" in capsys.readouterr().err
    assert reconfigure(system, monkeypatch, PAPER_5) == 0  # the running chain: nothing to do
    assert "runs this chain already" in capsys.readouterr().out
    bus.session.put(robot_keys(ROBOT).reconfigure, encode(ReconfigureRequest(["1", "21", "99"])))
    wait_for(lambda: "reconfiguration refused, keeping the running chain: assembly.modules[2]: unknown module ID "
                     "'99'" in system["out"].getvalue(), "the plant's refusal")
    # a robot reporting an unknown module or a broken chain (what real hardware may detect)
    for k, (modules, words) in enumerate(((["1", "21", "99"], "unknown module ID '99'"),
                                          (["1", "21", "4", "22", "5", "23", "16", "4"], "connector"))):
        bus.session.put(key, encode(Topology(100 + k, time.time(), "improv", modules, "test")))
        row = wait_for(lambda: (d := topology_state(system)["detected"])["seq"] == 100 + k and
                       d["status"] == "refused" and d, "the refusal")
        assert words in row["reason"], row
    # policy off: a valid chain is only shown
    set_policy(system, "off")
    bus.session.put(key, encode(Topology(102, time.time(), "improv", PAPER_2, "test")))
    row = wait_for(lambda: (d := topology_state(system)["detected"])["seq"] == 102 and d, "the ignored topology")
    assert (row["status"], row["reason"], row["deployment_id"]) == ("ignored", "policy off", None)
    # malformed ones are dropped and counted
    for payload in (b"\xc1garbage", encode(Topology(1, time.time() + 3600, "improv", PAPER_2))):
        bus.session.put(key, payload)
    wait_for(lambda: topology_state(system)["dropped"] == {"invalid": 1, "future": 1}, "the drops counted")
    line = watch_topology_line(system, capsys)
    assert "invalid 1" in line.split("dropped ")[-1] and "future 1" in line.split("dropped ")[-1], line
    states = system["states"]
    mark = len(states.items)
    wait_for(lambda: len(states.items) > mark + 200, "200 more states")
    assert {s.deployment_id for s in states.items[mark:]} == {before["id"]}
    assert active(system)["id"] == before["id"]
