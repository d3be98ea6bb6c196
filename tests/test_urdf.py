"""URDF export (issue 2, must-show 3): the reloaded URDF has the dynamics of the Pinocchio model
(RNEA and CRBA within 1e-10 on random states), and carries what URDF cannot (armature, gravity,
friction model) in mrrctl: elements that Pinocchio's own parser ignores."""
import json
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from shared.core.errors import InputError
from shared.model.assembly import assembly_from_dict, load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.robot import build_model
from shared.model.urdf import load_urdf, urdf_string, write_urdf
from shared.model.urdf_library import NAMESPACE

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality:UserWarning")

ROOT = Path(__file__).resolve().parents[1]
ASSEMBLIES = ["paper-1", "paper-2", "paper-3", "paper-4", "paper-5", "paper-6", "panda"]


def _same_dynamics(reloaded: pin.Model, reference: pin.Model, model, states=20, seed=0):
    assert reloaded.nq == reloaded.nv == model.dof
    assert [reloaded.names[i] for i in range(1, reloaded.njoints)] == list(model.joint_names)
    da, db = reloaded.createData(), reference.createData()
    rng = np.random.default_rng(seed)
    for _ in range(states):
        q = rng.uniform(model.limits.position_lower, model.limits.position_upper)
        v = rng.uniform(-1, 1, model.dof) * model.limits.velocity
        a = rng.uniform(-10, 10, model.dof)
        np.testing.assert_allclose(pin.rnea(reloaded, da, q, v, a), pin.rnea(reference, db, q, v, a),
                                   rtol=0, atol=1e-10)
        np.testing.assert_allclose(pin.crba(reloaded, da, q), pin.crba(reference, db, q), rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ASSEMBLIES)
def test_urdf_round_trip_has_the_same_dynamics(name):
    model = build_model(load_assembly(name))
    reloaded = load_urdf(urdf_string(model))
    reference = pinocchio_model(model)
    _same_dynamics(reloaded, reference, model)
    np.testing.assert_array_equal(reloaded.armature, reference.armature)
    np.testing.assert_array_equal(reloaded.gravity.linear, model.gravity)
    np.testing.assert_array_equal(reloaded.effortLimit, model.limits.torque)
    np.testing.assert_array_equal(reloaded.velocityLimit, model.limits.velocity)
    np.testing.assert_array_equal(reloaded.lowerPositionLimit, model.limits.position_lower)
    np.testing.assert_array_equal(reloaded.upperPositionLimit, model.limits.position_upper)
    for i in range(model.dof):  # xyz exact, rpy round trip of the rotation
        np.testing.assert_allclose(reloaded.jointPlacements[i + 1].homogeneous, model.placements[i], rtol=0, atol=2e-15)
    tool = reloaded.frames[reloaded.getFrameId("tool")]
    np.testing.assert_allclose(tool.placement.homogeneous, model.tool_placement, rtol=0, atol=2e-15)


def _random_base_poses():
    rng = np.random.default_rng(5)
    rotations = list(Rotation.random(6, random_state=rng).as_matrix())
    # gimbal lock of roll-pitch-yaw (pitch = +-90 deg) and half turns
    rotations += [Rotation.from_euler("ZYX", [0.3, s * math.pi / 2, -1.1]).as_matrix() for s in (1, -1)]
    rotations += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    poses = []
    for R in rotations:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.uniform(-1, 1, 3)
        poses.append(T)
    return poses


@pytest.mark.parametrize("base_pose", _random_base_poses(), ids=lambda T: "")
def test_round_trip_with_rotated_base(base_pose):
    data = json.loads((ROOT / "deploy" / "assemblies" / "paper-5.json").read_text())
    data["base_pose"] = base_pose.tolist()
    model = build_model(assembly_from_dict(data))
    reloaded = load_urdf(urdf_string(model))
    np.testing.assert_allclose(reloaded.jointPlacements[1].homogeneous, model.placements[0], rtol=0, atol=2e-15)
    _same_dynamics(reloaded, pinocchio_model(model), model, states=5)


def test_write_and_load_from_a_file(tmp_path):
    model = build_model(load_assembly("paper-3"))
    path = write_urdf(model, tmp_path / "paper-3.urdf")
    assert path.read_text() == urdf_string(model)
    for source in (path, str(path)):
        _same_dynamics(load_urdf(source), pinocchio_model(model), model, states=3)


def _raw_improv_joints():
    raw = json.loads((ROOT / "deploy" / "libraries" / "improv" / "modules.json").read_text())
    return {j["ID"]: j for m in raw["modules"] for j in m["joints"]}


def test_urdf_content_matches_the_module_file():
    """Friction, armature and masses in the URDF text, against the raw IMPROV JSON."""
    model = build_model(load_assembly("paper-6"))
    root = ET.fromstring(urdf_string(model))
    raw = _raw_improv_joints()
    extra = {e.get("name"): e for e in root.iter(f"{{{NAMESPACE}}}joint")}
    revolute = [j for j in root.iter("joint") if j.get("type") == "revolute"]
    assert [j.get("name") for j in revolute] == list(model.joint_names) == list(extra)
    for j in revolute:
        r = raw[j.get("name")]
        dyn = j.find("dynamics")
        assert float(dyn.get("damping")) == r["frictionViscous"]
        assert float(dyn.get("friction")) == r["frictionCoulomb"]
        assert j.find("axis").get("xyz") == "0.0 0.0 1.0"
        lim = j.find("limit")
        assert float(lim.get("lower")) == r["limits"]["positionLower"]
        assert float(lim.get("effort")) == r["limits"]["peakTorque"]
        e = extra[j.get("name")]
        assert float(e.get("armature")) == pytest.approx(r["gearRatio"] ** 2 * r["motorInertia"], rel=1e-15)
        assert e.get("friction_kind") == "viscous_coulomb"
        assert float(e.get("acceleration")) == r["limits"]["acceleration"]
        assert float(e.get("torque_rate")) == math.inf  # the Timor format has no torque-rate limit
    masses = [float(m.get("value")) for m in root.iter("mass")]
    modules = {str(m["header"]["ID"]): m for m in json.loads(
        (ROOT / "deploy" / "libraries" / "improv" / "modules.json").read_text())["modules"]}
    base_mass = sum(b["mass"] for b in modules["1"]["bodies"]) + modules["21"]["bodies"][0]["mass"]
    assert math.fsum(masses) == pytest.approx(model.total_mass - base_mass, abs=1e-12)


def test_urdf_says_what_it_cannot_carry():
    text = urdf_string(build_model(load_assembly("panda")))
    comment = " ".join(re.findall(r"<!--(.*?)-->", text, re.S))
    for word in ("armature", "sigmoid", "mrrctl:joint", "gravity"):
        assert word in comment
    root = ET.fromstring(text)
    for e in root.iter(f"{{{NAMESPACE}}}joint"):
        assert e.get("friction_kind") == "sigmoid"
        assert len(e.get("friction_params").split()) == 3
    assert all(j.find("dynamics") is None for j in root.iter("joint"))  # no viscous-Coulomb model


def test_pinocchio_ignores_the_extension_and_load_urdf_applies_it():
    model = build_model(load_assembly("paper-2"))
    text = urdf_string(model)
    plain = pin.buildModelFromXML(text)
    assert not np.any(plain.armature)
    loaded = load_urdf(text)
    np.testing.assert_array_equal(loaded.armature, model.armature.nominal)
    without = re.sub(r"\s*<mrrctl:[^>]*/>", "", text)  # a plain URDF: zero armature, default gravity
    assert "<mrrctl:" not in without
    np.testing.assert_array_equal(load_urdf(without).armature, np.zeros(model.dof))


def test_massless_link_survives_the_round_trip():
    model = build_model(load_assembly("paper-1"))
    assert model.inertial.nominal[-1, 0] == 0  # paper-1's last link has no mass
    root = ET.fromstring(urdf_string(model))
    last = next(l for l in root.iter("link") if l.get("name") == f"link_{model.dof}")
    assert last.find("inertial") is None
    reloaded = load_urdf(urdf_string(model))
    assert reloaded.inertias[model.dof].mass == 0


def test_load_urdf_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        load_urdf(tmp_path / "missing.urdf")
    with pytest.raises(InputError, match="not valid XML"):
        load_urdf("<robot name='x'><link name='a'></robot>")
    text = urdf_string(build_model(load_assembly("paper-1")))
    with pytest.raises(InputError, match="'nope'.*names no joint"):
        load_urdf(text.replace('mrrctl:joint name="21_joint_1"', 'mrrctl:joint name="nope"'))
    with pytest.raises(InputError, match="armature"):
        load_urdf(text.replace('armature="1.3388799999999998"', 'armature="heavy"', 1))
