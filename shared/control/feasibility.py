"""Whether a deployment can hold itself, checked by whoever publishes it (config_api) before the design:
the assembly's size, and gravity against the torque limits (nominal model, ``g0(q)``) at the rest
pose (``shared.runtime.trajectory.rest_configuration``) and over the Monte Carlo poses the gain design draws
(``shared.control.gains.sample_configurations`` with the settings' ``seed`` and ``mc_samples``).

Gravity alone beyond a torque limit at the rest pose: refused (the robot cannot hold where it
starts). Beyond it somewhere else in the joint range: a warning (the robot cannot hold there)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.control.controller import ControlSettings
from shared.control.gains import sample_configurations
from shared.core.errors import InputError
from shared.model.dynamics import gravity_torque, pinocchio_model
from shared.model.robot import RobotModel, rest_configuration

MAX_JOINTS = 32  # default largest assembly a publisher deploys (config_api --max-joints)


@dataclass(frozen=True, eq=False)
class GravityLoad:
    """max_i |g_i(q)| / tau_max,i at the rest pose and at the worst pose found (the rest pose among them)."""

    rest: float
    rest_joint: int
    worst: float
    worst_joint: int
    worst_q: np.ndarray


def gravity_load(model: RobotModel, settings: ControlSettings) -> GravityLoad:
    pm = pinocchio_model(model)
    data = pm.createData()
    limit = model.limits.torque
    rest = rest_configuration(model.limits)
    poses = np.vstack([rest, sample_configurations(model, settings.mc_samples, settings.seed)])
    ratios = np.array([np.abs(gravity_torque(pm, data, q)) / limit for q in poses])
    k, i = np.unravel_index(int(np.argmax(ratios)), ratios.shape)
    return GravityLoad(float(ratios[0].max()), int(ratios[0].argmax()), float(ratios[k, i]), int(i), poses[k])


def hold_check(model: RobotModel, settings: ControlSettings, max_joints: int = MAX_JOINTS) -> list[str]:
    """InputError for an assembly of more than ``max_joints`` joints, or one that gravity alone
    pulls beyond a torque limit at its rest pose; the warnings of one that gravity pulls beyond a
    torque limit elsewhere in its joint range."""
    if model.dof > max_joints:
        raise InputError("assembly.modules", f"{model.dof} joints: more than the {max_joints} this publisher "
                                             "deploys (config_api --max-joints)")
    load = gravity_load(model, settings)
    names, limit = model.joint_names, model.limits.torque
    if load.rest > 1.0:
        i = load.rest_joint
        raise InputError("assembly", f"cannot hold itself: at the rest pose gravity alone needs "
                                     f"{load.rest * limit[i]:.4g} N m at joint {names[i]!r}, beyond its torque "
                                     f"limit of {limit[i]:.4g} N m ({load.rest:.3g} times the limit)")
    if load.worst > 1.0:
        i = load.worst_joint
        pose = ", ".join(f"{q:.3g}" for q in load.worst_q)
        return [f"gravity alone exceeds the torque limit of joint {names[i]!r} in part of the joint range: "
                f"{load.worst * limit[i]:.4g} N m against {limit[i]:.4g} N m ({load.worst:.3g} times the limit) "
                f"at q = [{pose}] rad; the robot cannot hold there"]
    return []
