"""URDF import into a virtual-module library (issue 7): round trip of the exported Panda and
IMPROV URDFs, and a hand-written URDF against Pinocchio's own URDF parser."""
import json
import re
import warnings

import numpy as np
import pinocchio as pin
import pytest

from shared.core.errors import InputError
from shared.model.assembly import assembly_from_dict, load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.robot import build_model, friction_torque
from shared.model.urdf import load_urdf, urdf_string
from shared.model.urdf_library import parse_urdf

warnings.filterwarnings("ignore", message=".*triangle inequality.*")


def _library_dir(tmp_path, text, name, relative):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "robot.urdf").write_text(text)
    (folder / "uncertainty.json").write_text(json.dumps({"relative": relative}))
    (folder / "library.json").write_text(json.dumps(
        {"name": name, "format": "urdf", "file": "robot.urdf", "uncertainty": "uncertainty.json"}))
    return folder


def _chain_assembly(folder, name):
    modules = parse_urdf((folder / "robot.urdf").read_text(), name).modules
    return assembly_from_dict({"name": f"{name}-imported", "library": str(folder),
                               "modules": [m.id for m in modules]})


def _same_dynamics(a, b, seed=0, tol=1e-10):
    pa, pb = pinocchio_model(a), pinocchio_model(b)
    da, db = pa.createData(), pb.createData()
    rng = np.random.default_rng(seed)
    for _ in range(50):
        q = rng.uniform(a.limits.position_lower, a.limits.position_upper)
        v, acc = rng.uniform(-1, 1, a.dof), rng.uniform(-3, 3, a.dof)
        np.testing.assert_allclose(pin.rnea(pa, da, q, v, acc), pin.rnea(pb, db, q, v, acc), rtol=0, atol=tol)
        np.testing.assert_allclose(pin.crba(pa, da, q), pin.crba(pb, db, q), rtol=0, atol=tol)
        np.testing.assert_allclose(friction_torque(a, v), friction_torque(b, v), rtol=0, atol=tol)


@pytest.mark.parametrize("name, relative", [
    ("panda", {"mass": 0.05, "inertia": 0.05, "com": 0.025, "friction": 0.08, "motor_inertia": 0.05}),
    ("paper-5", {"mass": 0.05, "inertia": 0.05, "com": 0.025, "friction": 0.10, "motor_inertia": 0.05})])
def test_exported_urdf_imports_to_the_same_robot(tmp_path, name, relative):
    original = build_model(load_assembly(name))
    folder = _library_dir(tmp_path, urdf_string(original), "imported", relative)
    imported = build_model(_chain_assembly(folder, "imported"))
    assert imported.dof == original.dof
    _same_dynamics(original, imported)
    np.testing.assert_allclose(imported.gravity, original.gravity)
    for field in ("position_lower", "position_upper", "velocity", "acceleration", "torque", "torque_rate"):
        np.testing.assert_allclose(getattr(imported.limits, field), getattr(original.limits, field), err_msg=field)
    np.testing.assert_allclose(imported.armature.nominal, original.armature.nominal, rtol=1e-12)
    # the uncertainty side file applies to the imported bodies: +-5 % on every link mass
    m = imported.inertial.nominal[:, 0]
    np.testing.assert_allclose(imported.mass.box.hi, 1.05 * m, rtol=1e-12)
    np.testing.assert_allclose(imported.mass.box.lo, 0.95 * m, rtol=1e-12)


HAND_WRITTEN = """<?xml version="1.0"?>
<robot name="two">
  <link name="base"><inertial><origin xyz="0 0 0.05"/><mass value="2.0"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="upper"><inertial><origin xyz="0.1 0 0.2" rpy="0.3 -0.2 0.1"/><mass value="1.5"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0.002" izz="0.015"/></inertial></link>
  <link name="fore"><inertial><origin xyz="0 0.05 0.15"/><mass value="0.8"/>
    <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.006" iyz="0" izz="0.002"/></inertial></link>
  <link name="wrist"><inertial><origin xyz="0 0 0.02"/><mass value="0.3"/>
    <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0002"/></inertial></link>
  <link name="tool"/>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.1" rpy="0 0 0.4"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="50" velocity="2"/><dynamics damping="0.5" friction="0.2"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/>
    <origin xyz="0.05 0 0.4" rpy="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2.5" upper="2.5" effort="20" velocity="3"/></joint>
  <joint name="wrist_fixed" type="fixed"><parent link="fore"/><child link="wrist"/>
    <origin xyz="0 0 0.3" rpy="0 0.5 0"/></joint>
  <joint name="tool_fixed" type="fixed"><parent link="wrist"/><child link="tool"/>
    <origin xyz="0 0 0.05"/></joint>
</robot>
"""


def test_continuous_joint_imports_with_a_full_turn_range():
    modules = parse_urdf(HAND_WRITTEN.replace('name="elbow" type="revolute"', 'name="elbow" type="continuous"'),
                         "two").modules
    elbow = next(j for m in modules for j in m.joints if j.id == "elbow")
    assert (elbow.limits.position_lower, elbow.limits.position_upper) == (-np.pi, np.pi)


def test_hand_written_urdf_matches_pinocchio_parser(tmp_path):
    folder = _library_dir(tmp_path, HAND_WRITTEN, "two", {})
    model = build_model(_chain_assembly(folder, "two"))
    assert model.dof == 2 and model.joint_names == ("shoulder", "elbow")
    reference = pin.buildModelFromXML(HAND_WRITTEN)
    reference.gravity.linear[:] = model.gravity
    ours = pinocchio_model(model)
    dr, do = reference.createData(), ours.createData()
    rng = np.random.default_rng(3)
    for _ in range(50):
        q, v, a = rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2), rng.uniform(-3, 3, 2)
        np.testing.assert_allclose(pin.rnea(ours, do, q, v, a), pin.rnea(reference, dr, q, v, a), atol=1e-12)
        pin.framesForwardKinematics(reference, dr, q)
        pin.framesForwardKinematics(ours, do, q)
        np.testing.assert_allclose(do.oMf[ours.getFrameId("tool")].homogeneous,
                                   dr.oMf[reference.getFrameId("tool")].homogeneous, atol=1e-12)
    np.testing.assert_allclose(friction_torque(model, np.array([1.0, -1.0])), [0.5 + 0.2, 0.0])


@pytest.mark.parametrize("edit, fault", [
    (lambda t: t.replace('name="shoulder" type="revolute"', 'name="shoulder" type="prismatic"'), "prismatic"),
    (lambda t: t.replace('<joint name="tool_fixed" type="fixed"><parent link="wrist"/>',
                         '<joint name="tool_fixed" type="revolute"><parent link="upper"/><axis xyz="0 0 1"/>'
                         '<limit lower="-1" upper="1" effort="5" velocity="1"/>'), "several chains.*tip_link"),
    (lambda t: t.replace('<child link="tool"/>', '<child link="fore"/>'), "child of two joints"),
    (lambda t: t.replace('<child link="tool"/>', '<child link="nowhere"/>'), "tool_fixed.*child.*no link"),
    (lambda t: t.replace('lower="-2" upper="2"', 'lower="2" upper="-2"'), "lower 2.0 above upper"),
    (lambda t: t.replace('<mass value="1.5"/>', '<mass value="-1.5"/>'), "negative"),
])
def test_bad_urdf_is_refused_with_the_fault_named(edit, fault):
    with pytest.raises(InputError, match=fault):
        parse_urdf(edit(HAND_WRITTEN), "two")


# An arm as public URDFs have it (issue 15): a base frame and a flange/tool0 frame on fixed joints, a
# cable box on the upper arm and a sensor mount at the wrist (fixed branches), a two-finger gripper
# (prismatic fingers, the second a mimic of the first); ARM_CAMERA adds a camera tilt on the hand (a
# revolute joint whose range excludes 0: the chain's tip must then be named).
def _inertial(m, xyz, rpy="0 0 0", i=(0.01, 0.001, -0.0005, 0.012, 0.0008, 0.009)):
    return (f'<inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{m}"/><inertia ixx="{i[0]}" ixy="{i[1]}" '
            f'ixz="{i[2]}" iyy="{i[3]}" iyz="{i[4]}" izz="{i[5]}"/></inertial>')


def _joint(name, kind, parent, child, xyz, rpy="0 0 0", axis="0 0 1", limit=(-2.5, 2.5), extra=""):
    lim = f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="40" velocity="2"/>' if kind != "fixed" else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{lim}{extra}</joint>')


ARM_LINKS = {"world_link": "", "base_link": _inertial(3.0, "0 0 0.05"), "base": "",
             "link1": _inertial(2.0, "0 0.02 0.1", "0.1 0 0.2"), "link2": _inertial(1.6, "0.15 0 0.02"),
             "cable_box": _inertial(0.4, "0.01 0.02 0", "0 0.3 0"), "link3": _inertial(1.1, "0 0.01 0.12"),
             "link4": _inertial(0.6, "0 0 0.03", "0.2 0.1 0"), "flange": "", "tool0": "",
             "sensor_mount": _inertial(0.2, "0.02 0 0.01"), "sensor": _inertial(0.15, "0 0 0.02", "0 0 0.5"),
             "hand": _inertial(0.7, "0 0 0.04"), "left_finger": _inertial(0.05, "0 0.01 0.02"),
             "right_finger": _inertial(0.05, "0 -0.01 0.02")}
ARM_JOINTS = [
    _joint("world_fixed", "fixed", "world_link", "base_link", "0 0 0"),
    _joint("base_frame", "fixed", "base_link", "base", "0 0 0", "0 0 3.14159"),
    _joint("j1", "revolute", "base_link", "link1", "0 0 0.2", "0 0 0.3"),
    _joint("j2", "revolute", "link1", "link2", "0 0.05 0.15", "1.5708 0 0", "0 0 1"),
    _joint("cable_fixed", "fixed", "link2", "cable_box", "0.2 0 0.04", "0 0 0.7"),
    _joint("j3", "revolute", "link2", "link3", "0.4 0 0", "0 0 0", "0 1 0", extra='<dynamics damping="0.3"/>'),
    _joint("j4", "continuous", "link3", "link4", "0 0.02 0.3", "-0.4 0 0", "1 0 0"),
    _joint("flange_fixed", "fixed", "link4", "flange", "0 0 0.08"),
    _joint("tool0_fixed", "fixed", "flange", "tool0", "0 0 0.01", "0 0 -1.5708"),
    _joint("mount_fixed", "fixed", "link4", "sensor_mount", "0.05 0 0.02", "0 1.5708 0"),
    _joint("sensor_fixed", "fixed", "sensor_mount", "sensor", "0 0 0.03"),
    _joint("hand_fixed", "fixed", "flange", "hand", "0 0 0.02", "0 0 0.785"),
    _joint("left_finger_joint", "prismatic", "hand", "left_finger", "0 0 0.06", axis="0 1 0", limit=(0, 0.04)),
    _joint("right_finger_joint", "prismatic", "hand", "right_finger", "0 0 0.06", axis="0 -1 0", limit=(0, 0.04),
           extra='<mimic joint="left_finger_joint" multiplier="1" offset="0.002"/>'),
]


def _urdf(links: dict, joints: list[str]) -> str:
    return ('<?xml version="1.0"?>\n<robot name="arm">\n'
            + "\n".join(f'<link name="{n}">{body}</link>' for n, body in links.items())
            + "\n" + "\n".join(joints) + "\n</robot>\n")


ARM = _urdf(ARM_LINKS, ARM_JOINTS)
ARM_CAMERA = _urdf({**ARM_LINKS, "camera": _inertial(0.08, "0.01 0 0")}, ARM_JOINTS + [
    _joint("camera_tilt", "revolute", "hand", "camera", "0.04 0 0.03", axis="0 1 0", limit=(0.2, 1.0))])


def _arm_library(tmp_path, text, **descriptor):
    folder = tmp_path / "arm"
    folder.mkdir()
    (folder / "robot.urdf").write_text(text)
    (folder / "library.json").write_text(json.dumps({"name": "arm", "format": "urdf", "file": "robot.urdf",
                                                      **descriptor}))
    return folder


def _reference(text: str, locked: dict, gravity) -> pin.Model:
    """Pinocchio's own parse of the URDF, reduced with the same joints locked at the same positions."""
    full = pin.buildModelFromXML(text)
    q_ref = pin.neutral(full)
    for name, value in locked.items():
        q_ref[full.joints[full.getJointId(name)].idx_q] = value
    reduced = pin.buildReducedModel(full, [full.getJointId(n) for n in locked], q_ref)
    reduced.gravity.linear[:] = gravity
    return reduced


def _configuration(reference: pin.Model, q: np.ndarray) -> np.ndarray:
    """Our joint angles as Pinocchio's configuration (a continuous joint there is (cos q, sin q))."""
    return np.concatenate([[np.cos(qi), np.sin(qi)] if j.nq == 2 else [qi] for j, qi in zip(reference.joints[1:], q)])


def _matches_pinocchio(text, folder, locked, frames=(), seed=0):
    """The imported model's g(q), M(q), rnea(q, v, a) (and the named frames) equal Pinocchio's own."""
    chain = parse_urdf(text, "arm", json.loads((folder / "library.json").read_text()).get("locked_joints"),
                       json.loads((folder / "library.json").read_text()).get("tip_link"))
    assert chain.locked == pytest.approx(locked, abs=1e-15)
    model = build_model(assembly_from_dict({"name": "arm-imported", "library": str(folder),
                                            "modules": [m.id for m in chain.modules]}))
    reference = _reference(text, locked, model.gravity)
    assert model.joint_names == tuple(reference.names[1:])
    # the named frames are carried into the model, its Pinocchio model and its URDF export
    assert sorted(f[0] for f in model.frames) == sorted(chain.frames) and set(frames) <= set(chain.frames)
    ours, exported = pinocchio_model(model), load_urdf(urdf_string(model))
    do, dr, de = ours.createData(), reference.createData(), exported.createData()
    rng = np.random.default_rng(seed)
    for _ in range(30):
        q = rng.uniform(-2, 2, model.dof)
        v, a = rng.uniform(-1, 1, model.dof), rng.uniform(-3, 3, model.dof)
        qr = _configuration(reference, q)
        np.testing.assert_allclose(pin.computeGeneralizedGravity(ours, do, q),
                                   pin.computeGeneralizedGravity(reference, dr, qr), rtol=0, atol=1e-10)
        np.testing.assert_allclose(pin.crba(ours, do, q), pin.crba(reference, dr, qr), rtol=0, atol=1e-10)
        np.testing.assert_allclose(pin.rnea(ours, do, q, v, a), pin.rnea(reference, dr, qr, v, a), rtol=0, atol=1e-10)
        pin.framesForwardKinematics(ours, do, q)
        pin.framesForwardKinematics(reference, dr, qr)
        pin.framesForwardKinematics(exported, de, q)
        for name in frames:
            expected = dr.oMf[reference.getFrameId(name)].homogeneous
            np.testing.assert_allclose(do.oMf[ours.getFrameId(name)].homogeneous, expected, rtol=0, atol=1e-10)
            np.testing.assert_allclose(de.oMf[exported.getFrameId(name)].homogeneous, expected, rtol=0, atol=1e-10)
    return model, chain


ARM_FRAMES = ("base", "cable_box", "flange", "tool0", "sensor_mount", "sensor", "hand", "left_finger",
              "right_finger")


def test_arm_tree_with_fixed_branches_and_a_gripper_matches_pinocchio(tmp_path):
    folder = _arm_library(tmp_path, ARM)
    with pytest.warns(UserWarning, match=r"left_finger_joint = 0, right_finger_joint = 0.002 \(mimics "
                                         r"left_finger_joint\)"):
        model, chain = _matches_pinocchio(ARM, folder, {"left_finger_joint": 0.0, "right_finger_joint": 0.002},
                                          ARM_FRAMES)
    assert model.joint_names == ("j1", "j2", "j3", "j4")
    # the chain ends where the tree branches (flange: tool0 and the hand), and all bodies are there
    assert chain.frames["flange"][0] == "link4"
    assert model.total_mass == pytest.approx(sum(float(m) for m in re.findall(r'<mass value="([0-9.]+)"', ARM)),
                                             abs=1e-12)


def test_descriptor_names_the_locked_positions_and_the_tip(tmp_path):
    locked = {"left_finger_joint": 0.03, "right_finger_joint": 0.032, "camera_tilt": 0.2}  # 0.2: its lower limit
    with pytest.warns(UserWarning, match="left_finger_joint"):  # without tip_link the chain runs on to the camera
        assert [j.id for m in parse_urdf(ARM_CAMERA, "arm").modules for j in m.joints][-1] == "camera_tilt"
    folder = _arm_library(tmp_path, ARM_CAMERA, locked_joints={"left_finger_joint": 0.03}, tip_link="tool0")
    with pytest.warns(UserWarning, match=r"left_finger_joint = 0.03 \(locked_joints\).*camera_tilt = 0.2"):
        model, _ = _matches_pinocchio(ARM_CAMERA, folder, locked, ARM_FRAMES + ("camera",), seed=1)
    # the end-effector connector is at tool0
    ours, reference = pinocchio_model(model), _reference(ARM_CAMERA, locked, model.gravity)
    do, dr = ours.createData(), reference.createData()
    q = np.array([0.3, -0.7, 1.1, 2.0])
    pin.framesForwardKinematics(ours, do, q)
    pin.framesForwardKinematics(reference, dr, _configuration(reference, q))
    np.testing.assert_allclose(do.oMf[ours.getFrameId("tool")].homogeneous,
                               dr.oMf[reference.getFrameId("tool0")].homogeneous, rtol=0, atol=1e-12)


def test_a_chain_joint_can_be_locked_and_a_mimic_of_it_follows(tmp_path):
    text = ARM.replace('<joint name="j3" type="revolute">', '<joint name="j3" type="revolute">'
                       '<mimic joint="j2" multiplier="-2" offset="0.1"/>')
    folder = _arm_library(tmp_path, text, locked_joints={"j2": 0.4})
    with pytest.warns(UserWarning, match=r"j2 = 0.4 \(locked_joints\).*j3 = -0.7 \(mimics j2\)"):
        model, _ = _matches_pinocchio(text, folder, {"j2": 0.4, "j3": -0.7, "left_finger_joint": 0.0,
                                                     "right_finger_joint": 0.002}, seed=2)
    assert model.joint_names == ("j1", "j4")


def test_a_mimic_of_a_free_chain_joint_is_refused_unless_locked(tmp_path):
    text = ARM.replace('<joint name="j3" type="revolute">', '<joint name="j3" type="revolute">'
                       '<mimic joint="j2" multiplier="1" offset="0"/>')
    with pytest.raises(InputError, match=r"j3.*mimic.*follows 'j2'.*coupled.*locked_joints"):
        parse_urdf(text, "arm")
    folder = _arm_library(tmp_path, text, locked_joints={"j3": -0.5})
    with pytest.warns(UserWarning, match="j3 = -0.5"):
        model, _ = _matches_pinocchio(text, folder, {"j3": -0.5, "left_finger_joint": 0.0,
                                                     "right_finger_joint": 0.002}, seed=3)
    assert model.joint_names == ("j1", "j2", "j4")


def test_revolute_fingers_need_the_tip_named(tmp_path):
    text = _urdf({**ARM_LINKS, "finger_b": _inertial(0.05, "0 0 0.02")}, ARM_JOINTS + [
        _joint("finger_b_joint", "revolute", "hand", "finger_b", "0 0.02 0.05", axis="1 0 0", limit=(-0.5, 0.5))])
    text = text.replace('type="prismatic"', 'type="revolute"').replace("<mimic", "<!-- no mimic ").replace(
        'offset="0.002"/>', 'offset="0.002"/ -->')
    with pytest.raises(InputError, match="link 'hand'.*several chains.*tip_link"):
        parse_urdf(text, "arm")
    folder = _arm_library(tmp_path, text, tip_link="flange")
    with pytest.warns(UserWarning, match="finger_b_joint = 0"):
            _matches_pinocchio(text, folder, {"left_finger_joint": 0.0, "right_finger_joint": 0.0,
                                          "finger_b_joint": 0.0}, ("left_finger", "finger_b"), seed=4)


@pytest.mark.parametrize("descriptor, fault", [
    ({"locked_joints": {"nope": 0.1}}, r"locked_joints\['nope'\].*names no"),
    ({"locked_joints": {"left_finger_joint": 0.05}}, r"locked_joints\['left_finger_joint'\].*outside the joint's range"),
    ({"locked_joints": {"left_finger_joint": "half"}}, r"locked_joints\['left_finger_joint'\].*finite number"),
    ({"locked_joints": {"tool0_fixed": 0.0}}, r"locked_joints\['tool0_fixed'\].*names no"),
    ({"locked_joints": [0.1]}, "locked_joints.*must be an object"),
    ({"tip_link": "tool9"}, "tip_link.*'tool9'"),
    ({"tip_link": 3}, "tip_link.*must be a link name"),
])
def test_bad_descriptor_is_refused_with_the_field_named(tmp_path, descriptor, fault):
    from shared.model.library_loader import load_library
    with pytest.raises(InputError, match=fault):
        load_library(str(_arm_library(tmp_path, ARM, **descriptor)))


def test_locked_joints_apply_to_urdf_libraries_only(tmp_path):
    from shared.model.library_loader import load_library
    folder = tmp_path / "dh"
    folder.mkdir()
    (folder / "library.json").write_text(json.dumps({"format": "dh", "tip_link": "x"}))
    with pytest.raises(InputError, match="urdf' format only"):
        load_library(str(folder))
