"""config_api: the SQLite store, and the real service (uvicorn on a free port, a real SQLite file, a
private Zenoh bus) without a controller: validation as every receiver validates a deployment, nothing
stored for a bad assembly, the DeploymentMsg with its design on the bus and for late joiners,
persistence across a restart (the stored design republished as it was, no new Monte Carlo)."""
from __future__ import annotations

import asyncio
import json
import queue
import sqlite3
from dataclasses import fields

import httpx
import numpy as np
import pytest

import services.config_api.deployer as deployer_module
import shared.control.controller
import shared.runtime.deployment
from cli.deploy import describe
from cli.main import main
from services.config_api.deployer import Deployer
from services.config_api.schemas import AssemblyIn
from services.config_api.store import MIGRATIONS, Store
from shared.control.controller import ControlSettings, Gains, make_deployment
from shared.model.assembly import assembly_from_dict
from shared.runtime.deployment import build_deployment, deployment_spec
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, decode, encode
from stacks import ROOT, PrivateBus, started_stack, wait_gone

ROBOT = "api-test"
IMPROV = json.loads((ROOT / "deploy" / "libraries" / "improv" / "modules.json").read_text())["modules"]
PAPER_2 = json.loads((ROOT / "deploy" / "assemblies" / "paper-2.json").read_text())


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------
def test_store_migrates_once_and_keeps_its_data(tmp_path):
    path = tmp_path / "s.sqlite3"
    store = Store(path)
    assert store.schema_version() == len(MIGRATIONS) == 4
    aid = store.add_assembly("a", {"name": "a"})
    store.close()
    store = Store(path)  # reopening runs no migration again and keeps the rows
    assert store.schema_version() == 4 and store.assembly(aid).body == {"name": "a"}
    store.close()
    with sqlite3.connect(path) as db:
        db.execute("UPDATE schema_version SET version = 99")
    with pytest.raises(RuntimeError, match="schema version 99 is newer"):
        Store(path)


def test_store_deployment_lifecycle(tmp_path):
    store = Store(tmp_path / "s.sqlite3")
    aid = store.add_assembly("a", {})
    first, second, third, fourth = (store.add_deployment(aid, {}, {}, "t") for _ in range(4))
    assert store.deployment(first).status == "computing"
    assert not store.activate(first)  # only a pending (published) deployment can become active
    store.mark_pending(first, {"dof": 1})
    assert store.activate(first) and store.deployment(first).status == "active"
    assert store.deployment(first).activated is not None
    store.mark_pending(second, {})
    assert store.activate(second)
    assert store.deployment(first).status == "superseded" and store.with_status("active").id == second
    assert not store.activate(first)
    store.mark_pending(third, {})
    store.mark_pending(fourth, {})  # overtakes the third before the controller took it
    assert store.deployment(third).status == "superseded" and store.deployment(fourth).status == "pending"
    assert store.with_status("active").id == second
    store.mark_failed(fourth, "bad")
    assert store.deployment(fourth).error == "bad" and store.latest().id == fourth


def test_store_keeps_the_design_and_lists_leave_it_out(tmp_path):
    store = Store(tmp_path / "s.sqlite3")
    aid = store.add_assembly("a", {})
    dep = store.add_deployment(aid, {}, {}, "t")
    assert store.deployment(dep).design is None  # not designed yet
    design = {"version": 1, "digest": "ab" * 32, "gains": {"kp": [0.1, 1 / 3], "mc_curve": [1e-300, 2.5]},
              "classical": None}
    store.mark_pending(dep, {"dof": 2}, design)
    assert store.deployment(dep).design == design and store.with_status("pending").design == design
    assert store.latest().design == design
    # exact floats: the stored JSON gives back the same message bytes
    assert encode(DeploymentMsg("d", {}, {}, design=store.deployment(dep).design)) == \
        encode(DeploymentMsg("d", {}, {}, design=design))
    assert store.history(10)[0].design is None and store.deployment(dep, with_design=False).design is None
    assert store.latest(with_design=False).design is None and store.deployment(dep, with_design=False).summary == \
        {"dof": 2}


# ---------------------------------------------------------------------------------------------
# The service, alone on a private bus
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def api(tmp_path_factory):
    bus = PrivateBus()
    db = tmp_path_factory.mktemp("api") / "api.sqlite3"
    stack, out, port = started_stack(bus, ROBOT, db, only=("config_api",))
    pids = []
    try:
        pids += stack.pids
        yield {"url": f"http://127.0.0.1:{port}", "bus": bus, "db": db, "stack": stack, "pids": pids}
    finally:
        stack.stop()
        bus.close()
        assert wait_gone(pids), out.getvalue()


def rows(db) -> tuple[int, int]:
    with sqlite3.connect(db) as c:
        return (c.execute("SELECT COUNT(*) FROM assemblies").fetchone()[0],
                c.execute("SELECT COUNT(*) FROM deployments").fetchone()[0])


def test_health_and_modules(api):
    health = httpx.get(f"{api['url']}/health").json()
    assert health["status"] == "ok" and health["robot"] == ROBOT and health["alive"]["config_api"]
    libraries = {lib["name"]: lib for lib in httpx.get(f"{api['url']}/modules").json()}
    improv = {m["id"]: m for m in libraries["improv"]["modules"]}
    # independently from the raw Timor file: every module, its name, its number of joints
    assert improv == {m["header"]["ID"]: {"id": m["header"]["ID"], "name": m["header"]["name"],
                                          "dof": len(m["joints"])} for m in IMPROV}
    assert sum(m["dof"] for m in libraries["panda"]["modules"]) == 7
    assert httpx.get(f"{api['url']}/docs").status_code == 200
    assert "/assemblies" in httpx.get(f"{api['url']}/openapi.json").json()["paths"]


BAD = [  # (change to paper-2, where the answer must point, words of the reason)
    ({"modules": ["1", "21", "4", "99"]}, "assembly.modules[3]", "unknown module ID '99'"),
    ({"modules": ["21", "4", "22"]}, "assembly.modules[0]", "not a base"),
    ({"modules": ["1", "21", "4", "22", "5", "23", "16", "4"]}, "assembly.modules[7]", "connector"),
    ({"library": "../../etc"}, "assembly.library", "not a library under deploy/libraries"),
    ({"gravity": [0.0, -9.81]}, "assembly.gravity", "3 finite numbers"),
    ({"base_pose": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "assembly.base_pose", "rotation"),
    ({"modules": "1,21"}, "body.modules", "list"),
    ({"colour": "red"}, "body.colour", "Extra inputs"),
    ({"settings": {"rate_hz": 0}}, "settings.rate_hz", "positive"),
    ({"settings": {"gain": 3}}, "settings", "unknown field"),
    ({"plant": {"sigma_q": -1}}, "plant.sigma_q", "non-negative"),
    ({"plant": {"rate_hz": 1000.0}}, "plant.rate_hz", "control rate"),
]


@pytest.mark.parametrize("change, where, words", BAD, ids=[b[1] for b in BAD])
def test_bad_assembly_is_refused_naming_the_fault_and_nothing_is_stored(api, change, where, words):
    before, stored = httpx.get(f"{api['url']}/deployment").json(), rows(api["db"])
    answer = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, **change})
    assert answer.status_code == 422
    detail = answer.json()["detail"]
    assert detail["where"].startswith(where) and words in detail["reason"], detail
    assert rows(api["db"]) == stored
    assert httpx.get(f"{api['url']}/deployment").json()["latest"] == before["latest"]


def test_valid_assembly_is_published_and_answered_to_late_joiners(api):
    keys = robot_keys(ROBOT)
    inbox: queue.Queue = queue.Queue()
    sub = api["bus"].session.declare_subscriber(keys.deployment, lambda s: inbox.put(s.payload.to_bytes()))
    try:
        answer = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, "settings": {"kappa_init": 30.0}})
        assert answer.status_code == 202, answer.text
        created = answer.json()
        msg = decode(inbox.get(timeout=5), DeploymentMsg)
    finally:
        sub.undeclare()
    # the summary, checked against the raw module data: joints and masses of the listed modules
    by_id = {m["header"]["ID"]: m for m in IMPROV}
    modules = [by_id[i] for i in PAPER_2["modules"]]
    summary = created["summary"]
    assert summary["dof"] == sum(len(m["joints"]) for m in modules) == 6
    assert summary["joint_names"] == [j["ID"] for m in modules for j in m["joints"]]
    assert summary["total_mass_kg"] == pytest.approx(sum(b["mass"] for m in modules for b in m["bodies"]), rel=1e-12)
    assert summary["kappa_init"] == 30.0 <= summary["kappa_max"] and summary["lambda_m_max"] > 0
    assert created["status"] == "pending"  # no controller on this bus to run it
    # the message rebuilds the same assembly and settings on the receiving side
    assert msg.id == created["deployment_id"]
    assert assembly_from_dict(msg.assembly).modules == tuple(PAPER_2["modules"])
    assert ControlSettings.from_dict(msg.settings).kappa_init == 30.0
    assert msg.plant == {}  # the plant's own spec
    # the design travels with it, made from exactly the inputs a receiver reads from the message
    spec = deployment_spec(msg)
    assert msg.design is not None and msg.design["digest"] == spec.digest == summary["design_digest"]
    reference = make_deployment(spec.model, spec.settings, msg.id).gains  # designed here, independently
    shipped = build_deployment(spec).gains  # what the controller runs: the shipped gains
    assert "mc_curve" not in msg.design["gains"] and shipped.mc_curve.size == 0  # Fig. 3's curve stays home
    for f in fields(Gains):
        if f.name == "mc_curve":
            continue
        want = getattr(reference, f.name)
        assert np.array_equal(np.asarray(msg.design["gains"][f.name]), want), f.name  # exact, not approx
        assert np.array_equal(getattr(shipped, f.name), want), f.name
    assert summary["gains"]["kp"] == reference.kp.tolist() and summary["kappa_max"] == reference.kappa_max
    # a late joiner asks for it
    replies = [r.ok for r in api["bus"].session.get(keys.deployment, timeout=2.0) if r.ok is not None]
    assert [decode(r.payload.to_bytes(), DeploymentMsg).id for r in replies] == [created["deployment_id"]]
    record = httpx.get(f"{api['url']}/deployments/{created['deployment_id']}").json()
    assert record["status"] == "pending" and record["assembly_name"] == "paper-2"
    # GET answers stay small: the summary names the design by its digest, the design (with its
    # Monte Carlo curve) is not in them
    state = httpx.get(f"{api['url']}/deployment").json()
    listed = httpx.get(f"{api['url']}/deployments").json()["deployments"][0]
    for answer in (record, state["latest"], listed):
        assert "design" not in answer and answer["summary"]["design_digest"] == spec.digest
        assert "mc_curve" not in json.dumps(answer)
    with sqlite3.connect(api["db"]) as c:  # the design as stored
        stored = c.execute("SELECT design FROM deployments WHERE id = ?", (msg.id,)).fetchone()[0]
    assert json.loads(stored) == msg.design
    body = httpx.get(f"{api['url']}/assemblies/{created['assembly_id']}").json()["body"]
    assert body["modules"] == PAPER_2["modules"] and "settings" not in body
    assert httpx.get(f"{api['url']}/assemblies/99999").status_code == 404
    assert httpx.get(f"{api['url']}/deployments/nope").status_code == 404
    # no deployment is active without a controller: a trajectory has nothing to go to
    answer = httpx.post(f"{api['url']}/trajectory", json={"kind": "hold"})
    assert answer.status_code == 409 and answer.json()["detail"]["where"] == "deployment"

    # after a restart on the same file the pending deployment is answered again
    stack = api["stack"]
    stack.stop()
    stack.start()
    api["pids"] += stack.pids
    replies = [r.ok for r in api["bus"].session.get(keys.deployment, timeout=2.0) if r.ok is not None]
    assert [decode(r.payload.to_bytes(), DeploymentMsg).id for r in replies] == [created["deployment_id"]]
    assert httpx.get(f"{api['url']}/deployment").json()["latest"]["id"] == created["deployment_id"]
    # ... with the stored design as it was: the same bytes as first published
    again = decode(replies[0].payload.to_bytes(), DeploymentMsg)
    assert again.design == json.loads(stored) == msg.design
    assert encode(DeploymentMsg("x", {}, {}, design=again.design)) == encode(DeploymentMsg("x", {}, {},
                                                                                          design=msg.design))


def test_trajectory_body_is_checked_by_the_schema(api):
    for body, where in (({"kind": "jump"}, "body.kind"), ({"kind": "move", "target": [0.1, "x"]}, "body.target[1]"),
                        ({"kind": "move", "target": [0.0], "duration_s": -1.0}, "body.duration_s"),
                        ({"kind": "hold", "speed": 2}, "body.speed")):
        answer = httpx.post(f"{api['url']}/trajectory", json=body)
        assert answer.status_code == 422 and answer.json()["detail"]["where"] == where, answer.text


# ---------------------------------------------------------------------------------------------
# A restart, in process: the Deployer on the stored file, its bus link recorded
# ---------------------------------------------------------------------------------------------
class RecordingLink:
    """What the Deployer needs of a BusLink: the deployments it publishes, recorded."""

    def __init__(self):
        self.on_diagnostics = None
        self.published: list[tuple[bytes, bool]] = []

    def publish_deployment(self, msg: DeploymentMsg, put: bool = True) -> None:
        self.published.append((encode(msg), put))

    def latest_diagnostics(self):
        return None


def deployed(path) -> tuple[Store, bytes, str]:
    """A Store on ``path`` holding one pending deployment of paper-2: (store, published bytes, its id)."""
    store, link = Store(path), RecordingLink()
    _, row = asyncio.run(Deployer(store, link).deploy(AssemblyIn(**PAPER_2, settings={"mc_samples": 200}), "t"))
    assert [put for _, put in link.published] == [True]
    return store, link.published[0][0], row.id


def test_a_restart_republishes_the_stored_design_without_a_new_monte_carlo(tmp_path, monkeypatch):
    store, first, deployment_id = deployed(tmp_path / "d.sqlite3")
    stored = store.deployment(deployment_id).design
    assert decode(first, DeploymentMsg).design == stored

    def no_monte_carlo(*args, **kwargs):
        raise AssertionError("a restart must not design again")

    monkeypatch.setattr(shared.control.controller, "automatic_gains", no_monte_carlo)
    monkeypatch.setattr(shared.runtime.deployment, "designed", no_monte_carlo)
    link = RecordingLink()
    restarted = Deployer(store, link)
    assert link.published == [(first, True)]  # byte for byte what was published before the restart
    assert store.deployment(deployment_id).status == "pending" and restarted.state()[1].id == deployment_id


def test_a_stored_design_the_library_no_longer_matches_fails_after_a_restart(tmp_path, monkeypatch):
    store, _, deployment_id = deployed(tmp_path / "d.sqlite3")
    monkeypatch.setattr(shared.runtime.deployment, "_library_bytes_digest", lambda assembly: "the files changed")
    link = RecordingLink()
    Deployer(store, link)
    row = store.deployment(deployment_id)
    assert link.published == [] and row.status == "failed"
    assert row.error.startswith("cannot be rebuilt after a restart: ") and "design.digest" in row.error, row.error


def test_a_request_of_recent_inputs_reuses_the_design_and_a_changed_input_designs_anew(tmp_path, monkeypatch):
    """Redeploying an assembly with the inputs of a recent request (shared.runtime.deployment) publishes the
    same design without a new Monte Carlo (nor a new hold check), equal to one made anew; a new
    uncertainty override or a changed setting is checked and designed again."""
    shared.runtime.deployment.forget_recent()
    monte_carlos, hold_checks = [], []

    def counted(calls, real):
        def call(*args, **kwargs):
            calls.append(1)
            return real(*args, **kwargs)
        return call

    monkeypatch.setattr(shared.control.controller, "automatic_gains",
                        counted(monte_carlos, shared.control.controller.automatic_gains))
    monkeypatch.setattr(deployer_module, "hold_check", counted(hold_checks, deployer_module.hold_check))
    store, link = Store(tmp_path / "d.sqlite3"), RecordingLink()
    deployer = Deployer(store, link)
    fast = {"mc_samples": 200}

    async def requests(*settings):
        return [(await deployer.deploy(AssemblyIn(**PAPER_2, settings=s), "t"))[1] for s in settings]

    first, again = asyncio.run(requests(fast, fast))
    assert len(monte_carlos) == len(hold_checks) == 1 and again.id != first.id and again.status == "pending"
    assert again.design == first.design and again.summary == first.summary
    published = [decode(data, DeploymentMsg) for data, _ in link.published]
    assert [m.id for m in published] == [first.id, again.id] and published[1].design == first.design
    build_deployment(deployment_spec(published[1]))  # a receiver takes it: the digest is of its inputs
    shared.runtime.deployment.forget_recent()  # designed anew from the same message: the same bytes
    _, fresh = shared.runtime.deployment.designed(deployment_spec(deployer.message(again)))
    assert json.dumps(fresh) == json.dumps(again.design) and len(monte_carlos) == 2
    deployer.set_uncertainty("improv", {"relative": {"mass": 0.2}}, "t")
    widened, tuned = asyncio.run(requests(fast, {**fast, "kappa_init": 30.0}))
    assert len(monte_carlos) == 4 and len(hold_checks) == 3
    digests = {r.design["digest"] for r in (first, widened, tuned)}
    assert len(digests) == 3 and {r.summary["design_digest"] for r in (first, widened, tuned)} == digests
    mass = first.summary["link_mass_kg"]
    np.testing.assert_allclose(widened.summary["link_mass_kg"]["hi"], 1.2 * np.asarray(mass["nominal"]), rtol=1e-12)
    assert tuned.summary["kappa_init"] == 30.0 != first.summary["kappa_init"]
    store.close()
    shared.runtime.deployment.forget_recent()


def test_a_design_beyond_the_sampling_cap_is_refused_or_deployed_with_its_warning(api):
    """At 30 Hz eq. 24's omega is above 2 pi f_s / 30 (kappa_max = 0): 422 naming the cause, unless
    allow_kappa_over_cap accepts it; then the summary (POST answer and GET /deployment) says why."""
    slow = {"rate_hz": 30.0, "psd_cutoff_hz": 3.0, "tuner_window": 16}
    answer = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, "settings": slow})
    assert answer.status_code == 422
    detail = answer.json()["detail"]
    assert detail["where"].endswith("rate_hz") and "above the sampling cap" in detail["reason"], detail
    answer = httpx.post(f"{api['url']}/assemblies",
                        json={**PAPER_2, "settings": {**slow, "allow_kappa_over_cap": True}})
    assert answer.status_code == 422  # then the sampled loop: unstable with the command one period late
    detail = answer.json()["detail"]
    assert detail["where"] == "control.allow_sampled_instability" and "at delay 1" in detail["reason"], detail
    both = {**slow, "allow_kappa_over_cap": True, "allow_sampled_instability": True}
    answer = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, "settings": both})
    assert answer.status_code == 202, answer.text
    assert any("sampling cap" in w for w in answer.json()["summary"]["warnings"])
    latest = httpx.get(f"{api['url']}/deployment").json()["latest"]
    assert any("sampling cap" in w for w in latest["summary"]["warnings"]) and latest["summary"]["xi_bound"] > 0
    assert any("sampled loop" in w for w in latest["summary"]["warnings"])
    assert latest["summary"]["guarantee"]["sampled"]["stable"] is False
    printed = describe({**latest, "activated": latest["created"] + 1.0})  # what `mrrctl deploy` prints once active
    assert "\nwarning: " in printed and "sampling cap" in printed.split("\nwarning: ", 1)[1]
    assert "NOT stable" in printed and "coupling mu" in printed


def test_dry_run_answers_the_whole_design_and_deploys_nothing(api, capsys):
    """POST /assemblies with dry_run (and `mrrctl deploy --dry-run`): the design and its verdicts, nothing stored
    (GET /deployments unchanged), nothing published; a refusal is the same 422 as a real request's."""
    before, stored = httpx.get(f"{api['url']}/deployments").json(), rows(api["db"])
    answer = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, "dry_run": True}, timeout=60)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["dry_run"] is True and set(body["design"]) >= {"gains", "guarantee", "warnings", "digest"}
    g = body["summary"]["guarantee"]
    assert g["kappa_max"] == pytest.approx(g["kappa_max_decoupled"] / g["mu"]) and g["sampled"]["stable"]
    assert body["summary"]["kappa_max"] == g["kappa_max"] and body["design"]["guarantee"] == g
    refused = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, "dry_run": True,
                                                         "settings": {"disturbance_bound": 300.0}}, timeout=60)
    assert refused.status_code == 422 and refused.json()["detail"]["where"] == "control.allow_kappa_over_cap"
    assert main(["deploy", str(ROOT / "deploy" / "assemblies" / "paper-2.json"), "--api", api["url"], "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("dry run (nothing deployed)") and "coupling mu" in printed and "gain margin" in printed
    # the Panda without --settings: its scenario's torque-noise band (at the defaults' IMPROV band: refused)
    assert main(["deploy", "panda", "--api", api["url"], "--dry-run", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["guarantee"]["sampled"]["stable"]
    bare = json.loads((ROOT / "deploy" / "assemblies" / "panda.json").read_text())
    assert httpx.post(f"{api['url']}/assemblies", json={**bare, "dry_run": True}, timeout=60).status_code == 422
    assert httpx.get(f"{api['url']}/deployments").json() == before and rows(api["db"]) == stored
