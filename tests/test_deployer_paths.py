"""config_api's Deployer when the controller refuses a deployment: the controller's diagnostics count one more
``deployment_rejected`` (seen in any later sample: one may be lost) while it keeps running the active one, so
the pending deployment is stored as failed and the active one is what late joiners are answered with again;
and after a restart with a stored design of an older version (the bus link is recorded; no bus)."""
from __future__ import annotations

import asyncio
import json
import sqlite3

from services.config_api.deployer import Deployer
from services.config_api.schemas import AssemblyIn
from services.config_api.store import Store
from shared.runtime.deployment import DESIGN_VERSION, build_deployment, deployment_spec, forget_recent
from shared.wire.messages import DeploymentMsg, Diagnostics, decode
from test_config_api import PAPER_2, RecordingLink

FAST = {"mc_samples": 200}


def diagnostics(deployment_id: str, rejected: int = 0) -> Diagnostics:
    """What the controller reports while it runs ``deployment_id``, having refused ``rejected`` deployments
    since it started (none since its previous sample: ``flags`` is empty)."""
    return Diagnostics(time=1.0, deployment_id=deployment_id, mode="hold", kappa_c=40.0, kappa_eff=40.0, rho_norm=1.0,
                       psd_max=None, error_norm=0.0, loop_us_p50=50.0, loop_us_p99=90.0, missed_deadlines=0,
                       cycles=100, dropped={}, flags=[], dof=6, q=[], q_d=[],
                       flag_counts={"deployment_rejected": rejected} if rejected else {})


def test_a_deployment_the_controller_refuses_fails_and_the_active_one_is_published_again(tmp_path):
    store, link = Store(tmp_path / "d.sqlite3"), RecordingLink()
    deployer = Deployer(store, link)
    _, first = asyncio.run(deployer.deploy(AssemblyIn(**PAPER_2, settings=FAST), "t"))
    link.on_diagnostics(diagnostics(first.id, rejected=1))  # an earlier refusal, before this config_api
    assert store.deployment(first.id).status == "active"
    _, second = asyncio.run(deployer.deploy(AssemblyIn(**PAPER_2, settings={**FAST, "kappa_init": 45.0}), "t"))
    assert [(decode(data, DeploymentMsg).id, put) for data, put in link.published] == [(first.id, True),
                                                                                        (second.id, True)]
    link.on_diagnostics(diagnostics(first.id, rejected=1))  # the old one still runs, nothing refused yet: pending
    assert store.deployment(second.id).status == "pending" and len(link.published) == 2
    # the sample that listed the refusal in its flags was lost: the next one's count shows it
    link.on_diagnostics(diagnostics(first.id, rejected=2))
    refused = store.deployment(second.id)
    assert refused.status == "failed" and refused.error == "the controller refused it (see its log)"
    assert store.deployment(first.id).status == "active" and deployer.active().row.id == first.id
    # the active one again, for late joiners only (put=False: the queryable's answer, not a new publication)
    assert len(link.published) == 3 and link.published[2] == (link.published[0][0], False)
    active, latest = deployer.state()
    assert active.id == first.id and latest.id == second.id and latest.status == "failed"
    link.on_diagnostics(diagnostics(first.id, rejected=3))  # nothing pending any more
    assert len(link.published) == 3 and store.deployment(first.id).status == "active"


def test_a_stored_design_of_an_older_version_is_redesigned_on_restart(tmp_path, capsys):
    """A deployment stored (real SQLite file) with a design of an older DESIGN_VERSION, as an older
    release wrote it: after a restart it is designed again from its stored inputs (logged), stays
    active, and what is published is a current design that a controller accepts."""
    path = tmp_path / "d.sqlite3"
    store, link = Store(path), RecordingLink()
    _, first = asyncio.run(Deployer(store, link).deploy(AssemblyIn(**PAPER_2, settings=FAST), "t"))
    link.on_diagnostics(diagnostics(first.id))
    current = store.deployment(first.id).design
    store.close()
    forget_recent()  # a restarted config_api: its redesign is made anew, not this process's recent one
    old = {**current, "version": DESIGN_VERSION - 1, "digest": "0" * 64,  # the fields version 1 had
           "gains": {k: v for k, v in current["gains"].items() if k not in ("q_diag", "lambda_min_min", "omega_requested")}}
    old.pop("warnings", None), old.pop("xi_bound", None)
    with sqlite3.connect(path) as db:
        db.execute("UPDATE deployments SET design = ? WHERE id = ?", (json.dumps(old), first.id))
    capsys.readouterr()

    store, link = Store(path), RecordingLink()
    deployer = Deployer(store, link)
    row = store.deployment(first.id)
    assert row.status == "active" and deployer.active().row.id == first.id
    assert row.design["version"] == DESIGN_VERSION and row.design["gains"]["q_diag"] == current["gains"]["q_diag"]
    assert row.summary["design_digest"] == row.design["digest"] == current["digest"]
    [(data, put)] = link.published
    msg = decode(data, DeploymentMsg)
    assert put and msg.id == first.id and msg.design == row.design
    build_deployment(deployment_spec(msg))  # what the controller does with it: accepted
    printed = capsys.readouterr().out
    assert f"deployment {first.id} (active) has a design of version {DESIGN_VERSION - 1}" in printed
    assert f"deployment {first.id} redesigned" in printed
    store.close()
