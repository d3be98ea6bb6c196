"""A deployment must be able to hold itself (shared/control/feasibility.py): a 58-joint chain and a chain too
heavy for its first joint are refused, one that gravity overloads only in part of its joint range is
warned about, the shipped assemblies pass without a warning; in process and through the real API."""
from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from shared.control.controller import ControlSettings
from shared.control.feasibility import MAX_JOINTS, gravity_load, hold_check
from shared.control.gains import sample_configurations
from shared.core.errors import InputError
from shared.model.assembly import assembly_from_dict, load_assembly
from shared.model.dynamics import gravity_torque, pinocchio_model
from shared.model.robot import model_for, rest_configuration
from stacks import ROOT, running_config_api

SECRET = "feasible-secret-0123456789"
SHIPPED = sorted(p.stem for p in (ROOT / "deploy" / "assemblies").glob("*.json"))
SIDEWAYS = [[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]]  # mounted on a wall: the arm juts out
ASSEMBLIES = {
    # 29 IMPROV joint modules of 2 joints each
    "long": {"name": "long", "library": "improv", "modules": ["1"] + ["21"] * 29},
    # 20 heavy links on a wall-mounted arm: gravity beyond the first joint's limit at the rest pose
    "heavy": {"name": "heavy", "library": "improv", "base_pose": SIDEWAYS,
              "modules": ["1", "21"] + ["14"] * 10 + ["22"] + ["14"] * 10 + ["22"]},
    # upright, it holds at rest, but not stretched out sideways
    "stretched": {"name": "stretched", "library": "improv",
                  "modules": ["1", "21", "14", "14", "14", "22", "14", "14", "14", "22", "14", "14", "22"]},
}


def model_of(body: dict):
    return model_for(assembly_from_dict(body), None)


def test_gravity_load_is_the_largest_ratio_over_the_rest_pose_and_the_monte_carlo_poses():
    model, settings = model_of(ASSEMBLIES["stretched"]), ControlSettings(mc_samples=300, seed=4)
    pm = pinocchio_model(model)
    data = pm.createData()
    ratio = lambda q: np.abs(gravity_torque(pm, data, q)) / model.limits.torque  # noqa: E731
    poses = sample_configurations(model, 300, 4)
    load = gravity_load(model, settings)
    assert load.rest == pytest.approx(ratio(rest_configuration(model.limits)).max(), abs=1e-15)
    assert load.worst == pytest.approx(max(ratio(q).max() for q in poses))
    assert ratio(load.worst_q)[load.worst_joint] == pytest.approx(load.worst)


def test_too_many_joints_and_too_heavy_are_refused_a_partial_overload_is_warned():
    settings = ControlSettings(mc_samples=200)
    with pytest.raises(InputError) as e:
        hold_check(model_of(ASSEMBLIES["long"]), settings)
    assert e.value.where == "assembly.modules" and f"58 joints: more than the {MAX_JOINTS}" in e.value.reason
    assert all("in part of the joint range" in w  # the limit is configurable: then it is warned about
               for w in hold_check(model_of(ASSEMBLIES["long"]), settings, max_joints=58))
    with pytest.raises(InputError) as e:
        hold_check(model_of(ASSEMBLIES["heavy"]), settings)
    assert e.value.where == "assembly" and "at the rest pose" in e.value.reason and "'21_joint_1'" in e.value.reason
    warnings = hold_check(model_of(ASSEMBLIES["stretched"]), settings)
    assert len(warnings) == 1 and "in part of the joint range" in warnings[0]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_assemblies_hold_themselves_everywhere(name):
    assert hold_check(model_for(load_assembly(name), None), ControlSettings()) == []


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_config_api("feasible", tmp_path_factory.mktemp("f") / "f.sqlite3", f"t:{SECRET}\n") as (url, out):
        yield url


def post(url: str, body: dict) -> httpx.Response:
    return httpx.post(f"{url}/assemblies", json={**body, "settings": {"mc_samples": 200}},
                      headers={"Authorization": f"Bearer {SECRET}"}, timeout=60)


def test_the_api_refuses_or_warns_and_stores_nothing_refused(api):
    for name, where in (("long", "assembly.modules"), ("heavy", "assembly")):
        answer = post(api, ASSEMBLIES[name])
        assert answer.status_code == 422 and answer.json()["detail"]["where"] == where, answer.text
    assert httpx.get(f"{api}/deployments").json()["total"] == 0
    answer = post(api, ASSEMBLIES["stretched"])
    assert answer.status_code == 202, answer.text
    warnings = answer.json()["summary"]["warnings"]
    assert len(warnings) == 1 and "exceeds the torque limit of joint '" in warnings[0]
    assert httpx.get(f"{api}/deployment").json()["latest"]["summary"]["warnings"] == warnings
    shipped = post(api, json.loads((ROOT / "deploy" / "assemblies" / "paper-6.json").read_text()))
    assert shipped.status_code == 202 and shipped.json()["summary"]["warnings"] == []
