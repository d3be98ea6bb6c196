"""config_api's Deployer when the controller refuses a deployment: the controller's diagnostics flag
``deployment_rejected`` while it keeps running the active one, so the pending deployment is stored as
failed and the active one is what late joiners are answered with again (the bus link is recorded;
no bus)."""
from __future__ import annotations

import asyncio

from services.config_api.deployer import Deployer
from services.config_api.schemas import AssemblyIn
from services.config_api.store import Store
from shared.messages import DeploymentMsg, Diagnostics, decode
from test_config_api import PAPER_2, RecordingLink

FAST = {"mc_samples": 200}


def diagnostics(deployment_id: str, flags: list[str]) -> Diagnostics:
    """What the controller reports while it runs ``deployment_id``."""
    return Diagnostics(time=1.0, deployment_id=deployment_id, mode="hold", kappa_c=40.0, kappa_eff=40.0, rho_norm=1.0,
                       psd_max=None, error_norm=0.0, loop_us_p50=50.0, loop_us_p99=90.0, missed_deadlines=0,
                       cycles=100, dropped={}, flags=flags, dof=6, q=[], q_d=[])


def test_a_deployment_the_controller_refuses_fails_and_the_active_one_is_published_again(tmp_path):
    store, link = Store(tmp_path / "d.sqlite3"), RecordingLink()
    deployer = Deployer(store, link)
    _, first = asyncio.run(deployer.deploy(AssemblyIn(**PAPER_2, settings=FAST), "t"))
    link.on_diagnostics(diagnostics(first.id, []))
    assert store.deployment(first.id).status == "active"
    _, second = asyncio.run(deployer.deploy(AssemblyIn(**PAPER_2, settings={**FAST, "kappa_init": 45.0}), "t"))
    assert [(decode(data, DeploymentMsg).id, put) for data, put in link.published] == [(first.id, True),
                                                                                        (second.id, True)]
    link.on_diagnostics(diagnostics(first.id, []))  # the old one still runs, nothing refused yet: pending
    assert store.deployment(second.id).status == "pending" and len(link.published) == 2
    link.on_diagnostics(diagnostics(first.id, ["deployment_rejected"]))
    refused = store.deployment(second.id)
    assert refused.status == "failed" and refused.error == "the controller refused it (see its log)"
    assert store.deployment(first.id).status == "active" and deployer.active().row.id == first.id
    # the active one again, for late joiners only (put=False: the queryable's answer, not a new publication)
    assert len(link.published) == 3 and link.published[2] == (link.published[0][0], False)
    active, latest = deployer.state()
    assert active.id == first.id and latest.id == second.id and latest.status == "failed"
    link.on_diagnostics(diagnostics(first.id, ["deployment_rejected"]))  # nothing pending any more
    assert len(link.published) == 3 and store.deployment(first.id).status == "active"
