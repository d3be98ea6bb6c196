"""The MuJoCo export has the same dynamics as the Pinocchio model (issue 2, must-show 2)."""
import mujoco
import numpy as np
import pinocchio as pin
import pytest

from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.library import ModelErrorSpec, perturbed_library
from shared.model.library_loader import load_library
from shared.model.robot import build_model
from shared.sim.mjcf import mjcf_string

ASSEMBLIES = ["paper-1", "paper-2", "paper-3", "paper-4", "paper-5", "paper-6", "panda"]


def _viscous(model):
    fv = np.zeros(model.dof)
    for g in model.friction:
        if g.kind == "viscous_coulomb":
            fv[g.joints] = g.params.nominal[:, 0]
    return fv


def _mujoco(model, **kw):
    mj = mujoco.MjModel.from_xml_string(mjcf_string(model, **kw))
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return mj, mujoco.MjData(mj)


@pytest.mark.parametrize("name", ASSEMBLIES)
def test_pinocchio_inverse_dynamics_equals_mj_inverse(name):
    model = build_model(load_assembly(name))
    pm = pinocchio_model(model)
    pd = pm.createData()
    mj, md = _mujoco(model)
    assert mj.nv == model.dof
    fv = _viscous(model)
    rng = np.random.default_rng(1)
    for _ in range(100):
        q = rng.uniform(model.limits.position_lower, model.limits.position_upper)
        v = rng.uniform(-1, 1, model.dof) * model.limits.velocity
        a = rng.uniform(-5, 5, model.dof)
        md.qpos[:], md.qvel[:], md.qacc[:] = q, v, a
        mujoco.mj_inverse(mj, md)
        tau = pin.rnea(pm, pd, q, v, a) + fv * v
        np.testing.assert_allclose(md.qfrc_inverse, tau, rtol=0, atol=1e-8)


def test_export_carries_limits_armature_and_coulomb():
    model = build_model(load_assembly("paper-5"))
    mj, _ = _mujoco(model)
    lib = load_library("improv")
    joints = [j for mid in model.module_ids for j in lib.modules[mid].joints]
    np.testing.assert_allclose(mj.dof_armature, [j.gear_ratio ** 2 * float(j.motor_inertia.nominal) for j in joints])
    np.testing.assert_allclose(mj.dof_frictionloss, [float(j.friction.nominal[1]) for j in joints])
    np.testing.assert_allclose(mj.jnt_range[:, 0], [j.limits.position_lower for j in joints])
    np.testing.assert_allclose(mj.actuator_ctrlrange[:, 1], [j.limits.torque for j in joints])
    assert mj.nu == model.dof


def test_true_parameters_and_payload_change_the_plant():
    assembly = load_assembly("paper-5")
    nominal = build_model(assembly)
    spec = ModelErrorSpec(mass=0.04, inertia=0.04, com=0.02, friction=0.08, motor_inertia=0.0)
    true = build_model(assembly, perturbed_library(load_library("improv"), spec, seed=3))
    mj_n, _ = _mujoco(nominal)
    mj_t, _ = _mujoco(true, note="true parameters")
    # +4 % on every body mass: the total moving mass scales exactly by 1.04
    np.testing.assert_allclose(mj_t.body_mass[1:].sum(), 1.04 * mj_n.body_mass[1:].sum(), rtol=1e-12)
    np.testing.assert_allclose(mj_t.dof_damping, 1.08 * mj_n.dof_damping, rtol=1e-12)
    mj_p, _ = _mujoco(nominal, payload_kg=2.0)
    np.testing.assert_allclose(mj_p.body_mass.sum() - mj_n.body_mass.sum(), 2.0, rtol=1e-12)


def test_sigmoid_friction_is_declared_in_the_export():
    model = build_model(load_assembly("panda"))
    text = mjcf_string(model)
    assert "sigmoid friction" in text and "phi1/2" in text
    mj = mujoco.MjModel.from_xml_string(text)
    phi1 = np.array([0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489])
    np.testing.assert_allclose(mj.dof_frictionloss, phi1 / 2)
    omitted = mujoco.MjModel.from_xml_string(mjcf_string(model, sigmoid="omit"))
    assert np.all(omitted.dof_frictionloss == 0) and np.all(omitted.dof_damping == 0)
