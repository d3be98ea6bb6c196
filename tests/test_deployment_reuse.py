"""A deployment of the same inputs as a recent one reuses its model and its design
(shared.runtime.deployment: redeploying back to an earlier robot does not build and design again), and what
is reused equals what a new build makes; any changed input (settings, the uncertainty override, the
library's files) builds anew; the memory of recent ones is bounded."""
from __future__ import annotations

import json
import shutil
from dataclasses import fields, replace

import numpy as np
import pytest

import shared.control.controller
from shared.control.controller import Gains
from shared.core.errors import InputError
from shared.core.recent import RECENT, Recent
from shared.model.assembly import assembly_from_dict, load_assembly
from shared.model.library import LIBRARIES_ROOT
from shared.runtime.deployment import (build_deployment, deployment_spec, designed, forget_recent,
                                       inputs_digest)
from shared.wire.messages import DeploymentMsg

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality")

PAPER_2 = load_assembly("paper-2").to_dict()
FAST = {"mc_samples": 50}  # a short Monte Carlo: these tests count designs, not their quality


def _msg(deployment_id: str = "d1", settings: dict | None = None, uncertainty: dict | None = None,
         assembly: dict = PAPER_2) -> DeploymentMsg:
    return DeploymentMsg(deployment_id, assembly, {**FAST, **(settings or {})}, uncertainty=uncertainty)


@pytest.fixture
def monte_carlos(monkeypatch):
    """The number of Monte Carlo designs made (shared.control.controller.automatic_gains calls), from none recent."""
    forget_recent()
    calls = []
    real = shared.control.controller.automatic_gains

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(shared.control.controller, "automatic_gains", counted)
    yield calls
    forget_recent()


def _same_deployment(a, b, curve: bool = True) -> None:
    """Exactly the same design (floats bit for bit), apart from the id; with the Monte Carlo curve
    unless not ``curve`` (a receiver's: the curve stays with the publisher)."""
    for f in fields(Gains):
        if f.name == "mc_curve" and not curve:
            continue
        assert np.array_equal(getattr(a.gains, f.name), getattr(b.gains, f.name)), f.name
    assert a.warnings == b.warnings and a.xi_bound == b.xi_bound and a.classical == b.classical


def test_the_same_inputs_reuse_the_design_and_it_equals_a_new_one(monte_carlos):
    first, first_design = designed(deployment_spec(_msg("d1")))
    again, again_design = designed(deployment_spec(_msg("d2")))  # a new id, the same inputs
    assert len(monte_carlos) == 1
    assert again.id == "d2" and first.id == "d1"
    assert again_design == first_design and again_design is not first_design  # a caller may change its copy
    forget_recent()
    fresh, fresh_design = designed(deployment_spec(_msg("d3")))  # designed anew
    assert len(monte_carlos) == 2
    assert json.dumps(fresh_design) == json.dumps(again_design)  # exact: the same bytes on the bus
    _same_deployment(fresh, again)
    # a receiver builds its own deployment from the reused design, as from a new one
    shipped = deployment_spec(replace(_msg("d2"), design=again_design))
    _same_deployment(build_deployment(shipped), fresh, curve=False)


@pytest.mark.parametrize("changed", [{"settings": {"kappa_init": 30.0}}, {"settings": {"seed": 1}},
                                     {"uncertainty": {"relative": {"mass": 0.2}}}])
def test_a_changed_input_is_designed_anew(monte_carlos, changed):
    _, design = designed(deployment_spec(_msg("d1")))
    other = deployment_spec(_msg("d2", **changed))
    _, other_design = designed(other)
    assert len(monte_carlos) == 2 and other_design["digest"] == other.digest != design["digest"]
    if "uncertainty" in changed:  # and its model is built with the override, not reused
        assert deployment_spec(_msg("d3")).model.mass.box.hi.tolist() != other.model.mass.box.hi.tolist()
    assert designed(deployment_spec(_msg("d4")))[1] == design and len(monte_carlos) == 2  # the first kept too


def test_the_model_is_reused_for_the_same_assembly_and_uncertainty():
    forget_recent()
    spec = deployment_spec(_msg("d1"))
    assert deployment_spec(_msg("d2", {"kappa_init": 30.0})).model is spec.model  # settings: not a model input
    widened = deployment_spec(_msg("d3", uncertainty={"relative": {"mass": 0.2}}))
    assert widened.model is not spec.model
    np.testing.assert_allclose(widened.model.mass.box.hi, 1.2 * spec.model.mass.nominal, rtol=1e-12)
    # a refused model is not kept: refused again
    for deployment_id in ("bad-1", "bad-2"):
        with pytest.raises(InputError, match="uncertainty override.relative.mass"):
            deployment_spec(_msg(deployment_id, uncertainty={"relative": {"mass": -1.0}}))


def test_a_change_of_the_library_files_builds_the_model_and_the_design_anew(monte_carlos, tmp_path):
    library = tmp_path / "improv"
    shutil.copytree(LIBRARIES_ROOT / "improv", library)
    assembly = {**PAPER_2, "library": str(library)}
    spec = deployment_spec(_msg("d1", assembly=assembly))
    _, design = designed(spec)
    assert deployment_spec(_msg("d2", assembly=assembly)).model is spec.model
    side = library / "uncertainty.json"  # the shipped bounds, widened in the file itself
    data = json.loads(side.read_text())
    data["relative"]["mass"] = 0.2
    side.write_text(json.dumps(data))
    changed = deployment_spec(_msg("d3", assembly=assembly))
    assert changed.model is not spec.model
    np.testing.assert_allclose(changed.model.mass.box.hi, 1.2 * spec.model.mass.nominal, rtol=1e-12)
    _, changed_design = designed(changed)
    assert len(monte_carlos) == 2 and changed_design["digest"] != design["digest"]
    assert inputs_digest(assembly_from_dict(assembly)) != inputs_digest(assembly_from_dict(PAPER_2))


def test_recent_keeps_the_last_used_within_its_size():
    recent = Recent(2)
    recent.put("a", 1)
    recent.put("b", 2)
    assert recent.get("a") == 1  # now the most recently used
    recent.put("c", 3)
    assert recent.get("b") is None and recent.get("a") == 1 and recent.get("c") == 3 and len(recent) == 2
    recent.put("a", 4)  # replaced in place
    assert recent.get("a") == 4 and len(recent) == 2


def test_at_most_recent_designs_are_kept(monte_carlos):
    seeds = range(RECENT + 1)
    for seed in seeds:
        designed(deployment_spec(_msg(f"s{seed}", {"seed": seed})))
    assert len(monte_carlos) == RECENT + 1
    designed(deployment_spec(_msg("again", {"seed": seeds[-1]})))  # the newest is kept
    assert len(monte_carlos) == RECENT + 1
    designed(deployment_spec(_msg("first", {"seed": seeds[0]})))  # the oldest was dropped: designed again
    assert len(monte_carlos) == RECENT + 2
