"""Nominal rigid-body dynamics of a RobotModel through Pinocchio (eq. 4 with the nominal
parameters Delta_0): M0(q), n0(q, qd) = c0 + f0 + g0, inverse dynamics."""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from shared.model.robot import RobotModel, friction_torque

TOOL_FRAME = "tool"


def _se3(T: np.ndarray) -> pin.SE3:
    return pin.SE3(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


def link_inertia(pi: np.ndarray) -> pin.Inertia:
    """A Pinocchio inertia from the 10 standard parameters (a massless link included)."""
    pi = np.asarray(pi, dtype=float)
    if pi[0] > 0:
        return pin.Inertia.FromDynamicParameters(pi)
    I = np.array([[pi[4], pi[5], pi[7]], [pi[5], pi[6], pi[8]], [pi[7], pi[8], pi[9]]])
    return pin.Inertia(0.0, np.zeros(3), I)


def pinocchio_model(model: RobotModel, inertial: np.ndarray | None = None,
                    armature: np.ndarray | None = None) -> pin.Model:
    """A Pinocchio model: one revolute-z joint per joint, the merged link inertia on each, armature
    set, and a ``tool`` frame at the end-effector connector. ``inertial`` (n, 10) and ``armature``
    override the nominal values (e.g. a parameter draw from the interval box)."""
    inertial = model.inertial.nominal if inertial is None else inertial
    pm = pin.Model()
    pm.name = model.name
    parent = 0
    for i, name in enumerate(model.joint_names):
        jid = pm.addJoint(parent, pin.JointModelRZ(), _se3(model.placements[i]), name,
                          model.limits.torque[i:i + 1], model.limits.velocity[i:i + 1],
                          model.limits.position_lower[i:i + 1], model.limits.position_upper[i:i + 1])
        pm.appendBodyToJoint(jid, link_inertia(inertial[i]), pin.SE3.Identity())
        parent = jid
    pm.addFrame(pin.Frame(TOOL_FRAME, parent, _se3(model.tool_placement), pin.FrameType.OP_FRAME))
    for name, link, T in model.frames:  # joint i moves link i; link 0 is the base
        pm.addFrame(pin.Frame(name, link, _se3(T), pin.FrameType.OP_FRAME))
    pm.armature[:] = model.armature.nominal if armature is None else armature
    pm.gravity.linear[:] = model.gravity
    return pm


def inverse_dynamics(pm: pin.Model, data: pin.Data, model: RobotModel, q, qd, qdd,
                     with_friction: bool = True) -> np.ndarray:
    """tau = M0(q) qdd + c0 + g0 (+ f0(qd)): eq. 4 with nominal parameters, armature included."""
    tau = pin.rnea(pm, data, q, qd, qdd).copy()
    if with_friction:
        tau += friction_torque(model, np.asarray(qd, dtype=float))
    return tau


def mass_matrix(pm: pin.Model, data: pin.Data, q) -> np.ndarray:
    """M0(q) with armature, symmetric."""
    M = pin.crba(pm, data, q)
    return np.triu(M) + np.triu(M, 1).T


def gravity_torque(pm: pin.Model, data: pin.Data, q) -> np.ndarray:
    return pin.computeGeneralizedGravity(pm, data, q).copy()
