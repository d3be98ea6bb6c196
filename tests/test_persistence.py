"""The config_api loses nothing: the SQLite schema migrates in place, a kill -9 in the middle of
writes leaves a consistent database, and a config_api killed with SIGKILL while plant and controller
run restores the active deployment, publishes it again with its stored design and keeps its history
and the stored uncertainty overrides (real processes on a private bus, a real SQLite file)."""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys

import httpx
import pytest

from services.config_api.client import deploy_and_wait
from services.config_api.store import MIGRATIONS, Store
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, Diagnostics
from stacks import ROOT, PrivateBus, free_port, running_config_api, shipped_stack, wait_gone
from waiting import Recorder, wait_for

ROBOT = "persist"
SECRET = "persist-secret-0123456789"
PAPER_2 = json.loads((ROOT / "deploy" / "assemblies" / "paper-2.json").read_text())
SHIPPED = json.loads((ROOT / "deploy" / "libraries" / "improv" / "uncertainty.json").read_text())
OVERRIDE = {"description": "heavier payload tolerance", "relative": {"mass": 0.2, "inertia": 0.2, "com": 0.05,
                                                                    "friction": 0.15, "motor_inertia": 0.05}}


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------
def test_version_1_database_is_migrated_in_place(tmp_path):
    path = tmp_path / "v1.sqlite3"
    with sqlite3.connect(path) as db:  # a database as the first release left it
        db.executescript(f"CREATE TABLE schema_version (version INTEGER NOT NULL); {MIGRATIONS[0]}; "
                         "INSERT INTO schema_version VALUES (1);"
                         "INSERT INTO assemblies VALUES (1, 'old', '{\"name\": \"old\"}', 10.0);"
                         "INSERT INTO deployments (id, assembly_id, status, settings, plant, created, activated, "
                         "requested_by) VALUES ('d1', 1, 'active', '{}', '{}', 11.0, 12.0, '127.0.0.1');")
    store = Store(path)
    assert store.schema_version() == len(MIGRATIONS) == 4
    row = store.deployment("d1")
    assert (row.status, row.requested_by, row.uncertainty, row.client, row.activated, row.design) == \
           ("active", "127.0.0.1", None, "", 12.0, None)
    assert store.uncertainty("improv") is None
    store.set_uncertainty("improv", OVERRIDE, "alice")
    store.close()
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert db.execute("SELECT library, updated_by FROM uncertainty_overrides").fetchall() == [("improv", "alice")]


def version_2_database(path) -> None:
    """A database as the release before stored designs left it: no design column, an active
    deployment of paper-2 (designed by the controller then) with the summary of that time."""
    legacy_summary = {"dof": 6, "joint_names": [f"j{k}" for k in range(6)], "total_mass_kg": 10.0,
                      "gains": {"kp": [1.0] * 6, "ki": [0.1] * 6, "kd": [0.5] * 6},
                      "kappa_init": 20.0, "kappa_max": 40.0, "lambda_m_max": 2.0}
    with sqlite3.connect(path) as db:
        db.executescript(f"CREATE TABLE schema_version (version INTEGER NOT NULL); {MIGRATIONS[0]}; {MIGRATIONS[1]}; "
                         "INSERT INTO schema_version VALUES (2);")
        db.execute("INSERT INTO assemblies VALUES (1, 'paper-2', ?, 10.0)", (json.dumps(PAPER_2),))
        db.execute("INSERT INTO deployments (id, assembly_id, status, summary, settings, plant, created, activated, "
                   "requested_by, uncertainty, client) VALUES ('old', 1, 'active', ?, '{}', '{}', 11.0, 12.0, "
                   "'alice', NULL, 'mrrctl deploy')", (json.dumps(legacy_summary),))
        assert "design" not in {r[1] for r in db.execute("PRAGMA table_info(deployments)")}


def test_version_2_database_gains_the_design_column_in_place(tmp_path):
    path = tmp_path / "v2.sqlite3"
    version_2_database(path)
    store = Store(path)
    assert store.schema_version() == 4
    old = store.deployment("old")
    assert (old.status, old.design, old.summary["dof"], old.client) == ("active", None, 6, "mrrctl deploy")
    new = store.add_deployment(1, {}, {}, "bob")
    store.mark_pending(new, {"dof": 6}, {"version": 1, "digest": "d" * 64})
    assert store.deployment(new).design == {"version": 1, "digest": "d" * 64} and store.deployment("old").design is None
    store.close()
    with sqlite3.connect(path) as db:
        assert "design" in {r[1] for r in db.execute("PRAGMA table_info(deployments)")}
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]


def test_version_3_database_gains_the_topology_tables_and_keeps_its_rows(tmp_path):
    """A database as the release before topology discovery left it: migration 4 adds the topologies
    and the policy; they persist, and a topology a crash left deploying is refused on the next start."""
    path = tmp_path / "v3.sqlite3"
    version_2_database(path)
    with sqlite3.connect(path) as db:
        db.executescript(f"{MIGRATIONS[2]}; UPDATE schema_version SET version = 3;")
        assert "topologies" not in {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    store = Store(path)
    assert store.schema_version() == 4 and store.deployment("old").status == "active"
    assert store.topologies(5) == [] and store.topology_policy("r") is None
    store.set_topology_policy("r", "auto", "alice")
    first = store.add_topology(1, 100.0, "improv", ["1", "21"], "plant_sim", "pending")
    second = store.add_topology(2, 101.0, "improv", ["1", "21", "4"], "plant_sim", "deploying")
    assert store.topology(first.id).status == "superseded"  # a newer report replaces the pending one
    store.close()
    store = Store(path)
    assert store.fail_interrupted() == 0  # no deployment was computing; the topology was deploying
    row = store.topology(second.id)
    assert (row.status, row.modules, row.seq) == ("refused", ["1", "21", "4"], 2) and "interrupted" in row.reason
    assert store.topology_policy("r")[::2] == ("auto", "alice")
    with pytest.raises(sqlite3.IntegrityError):  # the schema keeps the policy to the known ones
        store.set_topology_policy("r", "sometimes", "mallory")
    store.close()


def test_the_service_opens_a_version_2_database_and_deploys_on_it(tmp_path):
    path = tmp_path / "v2.sqlite3"
    version_2_database(path)
    with running_config_api(ROBOT, path, f"alice:{SECRET}\n") as (url, out):
        state = httpx.get(f"{url}/deployment").json()
        # the old active deployment is kept (republished without a design: its controller designs it)
        assert state["active"]["id"] == "old" and state["active"]["summary"]["design_digest"] is None
        assert httpx.get(f"{url}/health").json()["schema_version"] == 4
        answer = httpx.post(f"{url}/assemblies", json=PAPER_2, headers={"Authorization": f"Bearer {SECRET}"},
                            timeout=60)
        assert answer.status_code == 202, answer.text
        created = answer.json()
        assert len(created["summary"]["design_digest"]) == 64
        history = httpx.get(f"{url}/deployments").json()
        assert [(d["id"], d["status"]) for d in history["deployments"]] == [(created["deployment_id"], "pending"),
                                                                          ("old", "active")]
    assert "Traceback" not in out.getvalue(), out.getvalue()[-3000:]
    with sqlite3.connect(path) as db:
        design = db.execute("SELECT design FROM deployments WHERE id = ?", (created["deployment_id"],)).fetchone()[0]
    assert json.loads(design)["digest"] == created["summary"]["design_digest"]


def test_history_and_interrupted_deployments(tmp_path):
    store = Store(tmp_path / "h.sqlite3")
    ids = [store.add_request(f"a{k}", {"name": f"a{k}"}, {}, {}, "alice" if k % 2 else "local", None, f"c{k}")[1]
           for k in range(5)]
    history = store.history(3)
    assert [r.id for r in history] == ids[::-1][:3] and store.count() == 5
    assert [r.id for r in store.history(10, offset=3)] == ids[1::-1]
    assert [r.requested_by for r in store.history(5)] == ["local", "alice", "local", "alice", "local"]
    assert all(r.status == "computing" for r in history)
    store.mark_pending(ids[0], {})
    assert store.fail_interrupted() == 4  # what a restart does: nothing stays "computing" forever
    assert store.deployment(ids[0]).status == "pending"
    assert {store.deployment(i).status for i in ids[1:]} == {"failed"}
    assert "interrupted" in store.deployment(ids[1]).error


WRITER = """
import sys
from services.config_api.store import Store
store = Store(sys.argv[1])
print("writing", flush=True)
k = 0
while True:
    assembly_id, deployment_id = store.add_request(f"a{k}", {"name": f"a{k}", "pad": "x" * 20000}, {}, {}, "w")
    store.mark_pending(deployment_id, {"dof": 1})
    store.activate(deployment_id)
    store.set_uncertainty("improv", {"relative": {"mass": k * 1e-6}}, "w")
    k += 1
"""


def test_kill_9_while_writing_leaves_a_consistent_database(tmp_path):
    path = tmp_path / "w.sqlite3"
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "writing"
        with sqlite3.connect(path) as db:  # wait for a good number of committed requests
            wait_for(lambda: db.execute("SELECT COUNT(*) FROM deployments").fetchone()[0] >= 30, timeout_s=30.0)
        writer.send_signal(signal.SIGKILL)
    finally:
        writer.kill()
        writer.wait()
    assert writer.returncode == -signal.SIGKILL
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        assert db.execute("PRAGMA foreign_key_check").fetchall() == []
        assemblies = db.execute("SELECT COUNT(*) FROM assemblies").fetchone()[0]
        statuses = dict(db.execute("SELECT status, COUNT(*) FROM deployments GROUP BY status").fetchall())
    # the assembly and its deployment are written together; only the last request may be unfinished
    assert sum(statuses.values()) == assemblies >= 30
    assert statuses.get("active", 0) <= 1 and statuses.get("computing", 0) + statuses.get("pending", 0) <= 1
    assert statuses["superseded"] >= assemblies - 2
    store = Store(path)  # and the service opens it again
    assert store.schema_version() == 4 and store.history(1)[0].assembly_id == assemblies
    store.close()


# ---------------------------------------------------------------------------------------------
# kill -9 of the config_api while plant and controller run
# ---------------------------------------------------------------------------------------------
def relative_mass_width(record: dict) -> list[float]:
    """Per link, the half-width of the mass box over the nominal mass."""
    m = record["summary"]["link_mass_kg"]
    return [(hi - lo) / 2 / nominal for nominal, lo, hi in zip(m["nominal"], m["lo"], m["hi"])]


@pytest.fixture
def stacks(tmp_path):
    bus = PrivateBus()
    bus.write_tokens(f"alice:{SECRET}\n")
    port = free_port()
    robot, out = shipped_stack(bus, ROBOT, tmp_path / "persist.sqlite3", port, only=("plant", "controller"))
    api, api_out = shipped_stack(bus, ROBOT, tmp_path / "persist.sqlite3", port, only=("config_api",))
    pids = []
    try:
        robot.start()
        pids += robot.pids
        api.start()
        pids += api.pids
        yield {"bus": bus, "robot": robot, "api": api, "url": f"http://127.0.0.1:{port}", "pids": pids,
               "out": (out, api_out), "db": tmp_path / "persist.sqlite3"}
    finally:
        api.stop()
        robot.stop()
        bus.close()
        assert wait_gone(pids), out.getvalue()[-3000:] + api_out.getvalue()[-3000:]


def test_kill_9_of_the_config_api_restores_and_republishes_the_active_deployment(stacks, monkeypatch):
    monkeypatch.setenv("MRRCTL_TOKEN_FILE", stacks["bus"].env["MRRCTL_TOKEN_FILE"])  # what `mrrctl deploy` reads
    monkeypatch.delenv("MRRCTL_TOKEN", raising=False)
    url, keys, session = stacks["url"], robot_keys(ROBOT), stacks["bus"].session
    first = deploy_and_wait(url, PAPER_2, 60.0, "test")
    assert first["requested_by"] == "alice" and first["client"] == "test" and first["uncertainty"] is None
    assert relative_mass_width(first) == pytest.approx([SHIPPED["relative"]["mass"]] * 6, rel=1e-9)
    answer = httpx.put(f"{url}/libraries/improv/uncertainty", json=OVERRIDE,
                       headers={"Authorization": f"Bearer {SECRET}"})
    assert answer.status_code == 200, answer.text
    second = deploy_and_wait(url, {**PAPER_2, "name": "paper-2-wide"}, 60.0, "test")
    assert second["uncertainty"] == OVERRIDE
    assert relative_mass_width(second) == pytest.approx([0.2] * 6, rel=1e-9)  # the override was applied

    deployments = Recorder(session, keys.deployment, DeploymentMsg)
    diagnostics = Recorder(session, keys.diagnostics, Diagnostics)
    try:
        api_pid = stacks["api"].pids[0]
        os.kill(api_pid, signal.SIGKILL)
        assert wait_gone([api_pid])
        killed = len(diagnostics.items)
        # the loop does not need the config_api: it keeps running the deployment
        latest = wait_for(lambda: diagnostics.items[killed:] and diagnostics.items[-1], timeout_s=10.0)
        wait_for(lambda: diagnostics.items[-1].cycles > latest.cycles + 100, timeout_s=30.0)
        assert {d.deployment_id for d in diagnostics.items[killed:]} == {second["id"]}
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{url}/health")

        stacks["api"].stop()
        marker = len(deployments.items)
        stacks["api"].start()
        stacks["pids"].extend(stacks["api"].pids)
        republished = wait_for(lambda: deployments.items[marker:], timeout_s=10.0)
        assert [m.id for m in republished] == [second["id"]]
        assert republished[0].assembly["name"] == "paper-2-wide"
        with sqlite3.connect(stacks["db"]) as db:  # the design as stored, not made again
            stored = db.execute("SELECT design FROM deployments WHERE id = ?", (second["id"],)).fetchone()[0]
        assert republished[0].design == json.loads(stored)
        assert republished[0].design["digest"] == second["summary"]["design_digest"]
        state = httpx.get(f"{url}/deployment").json()
        assert state["active"]["id"] == second["id"] and state["active"]["status"] == "active"
        assert state["active"]["uncertainty"] == OVERRIDE
        history = httpx.get(f"{url}/deployments").json()
        assert history["total"] == 2
        assert [(d["id"], d["status"], d["assembly_name"], d["requested_by"]) for d in history["deployments"]] == [
            (second["id"], "active", "paper-2-wide", "alice"), (first["id"], "superseded", "paper-2", "alice")]
        assert history["deployments"][0]["created"] > history["deployments"][1]["activated"] > 0
        stored = httpx.get(f"{url}/libraries/improv/uncertainty").json()
        assert stored["source"] == "override" and stored["uncertainty"] == OVERRIDE and stored["updated_by"] == "alice"
        # the controller still runs the same deployment, uninterrupted
        after = len(diagnostics.items)
        wait_for(lambda: len(diagnostics.items) > after + 10, timeout_s=10.0)
        assert {d.deployment_id for d in diagnostics.items[killed:]} == {second["id"]}
        assert all(b.cycles >= a.cycles for a, b in zip(diagnostics.items[killed:], diagnostics.items[killed + 1:]))
    finally:
        deployments.close()
        diagnostics.close()
