"""MuJoCo MJCF export of a RobotModel: one body per link (the merged link inertia), hinge joints
with armature, damping (viscous), frictionloss (Coulomb) and position limits, torque-limited
motors, a ``tool`` site, and an optional payload at the tool."""
from __future__ import annotations

from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from shared.model.inertia import INERTIA_ORDER
from shared.model.library import GazSigmoid, ViscousCoulomb
from shared.model.robot import RobotModel

PAYLOAD_RADIUS_M = 0.03  # the payload is a solid sphere of this radius
# MuJoCo rejects moving bodies without mass and inertia: a massless link gets this placeholder
# (kg and kg m^2; its torque contribution is below 1e-10 N m for any arm here)
MASSLESS_PLACEHOLDER = 1e-12


def _f(x) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(x))


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def joint_friction_attributes(model: RobotModel, sigmoid: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint MJCF (damping, frictionloss). Viscous-Coulomb maps exactly. The sigmoid model of
    Gaz et al. cannot be expressed: ``sigmoid="approximate"`` writes frictionloss = phi1/2 (the mean
    of its two asymptotic levels) and no damping; ``sigmoid="omit"`` writes zeros, for a plant that
    applies the exact model as a joint torque."""
    damping, frictionloss = np.zeros(model.dof), np.zeros(model.dof)
    for group in model.friction:
        p = group.params.nominal
        if group.kind == ViscousCoulomb.kind:
            damping[group.joints], frictionloss[group.joints] = p[:, 0], p[:, 1]
        elif group.kind == GazSigmoid.kind and sigmoid == "approximate":
            frictionloss[group.joints] = 0.5 * p[:, 0]
    return damping, frictionloss


def mjcf_string(model: RobotModel, *, timestep: float = 0.002, payload_kg: float = 0.0,
                sigmoid: str = "approximate", note: str = "nominal parameters") -> str:
    """The MJCF text. ``note`` says which parameters it holds (nominal, or a model-error spec)."""
    if sigmoid not in ("approximate", "omit"):
        raise ValueError(f"sigmoid must be 'approximate' or 'omit', got {sigmoid!r}")
    damping, frictionloss = joint_friction_attributes(model, sigmoid)
    has_sigmoid = any(g.kind == GazSigmoid.kind for g in model.friction)
    lines = [f'<mujoco model={quoteattr(model.name)}>',
             f"  <!-- mrrctl export of assembly {model.name!r} ({', '.join(model.module_ids)}): {note} -->"]
    if has_sigmoid:
        lines.append("  <!-- sigmoid friction (Gaz et al.) is not expressible in MJCF: "
                     + ("approximated by frictionloss = phi1/2, no damping" if sigmoid == "approximate"
                        else "omitted here; the plant applies it exactly as a joint torque") + " -->")
    lines += ['  <compiler angle="radian" autolimits="true"/>',
              f'  <option timestep="{_f(timestep)}" gravity="{_f(model.gravity)}" integrator="implicitfast"/>',
              "  <worldbody>"]
    indent = "    "
    for i, name in enumerate(model.joint_names):
        T = model.placements[i]
        pi = model.inertial.nominal[i]
        m = pi[0]
        com = pi[1:4] / m if m > 0 else np.zeros(3)
        I_o = np.zeros((3, 3))
        for k, (a, b) in enumerate(INERTIA_ORDER):
            I_o[a, b] = I_o[b, a] = pi[4 + k]
        I_c = I_o - m * (np.dot(com, com) * np.eye(3) - np.outer(com, com))
        lim = model.limits
        lines += [f'{indent}<body name="link{i + 1}" pos="{_f(T[:3, 3])}" quat="{_f(_quat(T[:3, :3]))}">',
                  f'{indent}  <joint name={quoteattr(name)} type="hinge" axis="0 0 1" '
                  f'range="{_f([lim.position_lower[i], lim.position_upper[i]])}" '
                  f'armature="{_f(model.armature.nominal[i])}" damping="{_f(damping[i])}" '
                  f'frictionloss="{_f(frictionloss[i])}"/>']
        if m > 0:
            lines.append(f'{indent}  <inertial pos="{_f(com)}" mass="{_f(m)}" '
                         f'fullinertia="{_f([I_c[0, 0], I_c[1, 1], I_c[2, 2], I_c[0, 1], I_c[0, 2], I_c[1, 2]])}"/>')
        else:
            lines.append(f'{indent}  <!-- massless link: placeholder inertia -->')
            lines.append(f'{indent}  <inertial pos="0 0 0" mass="{_f(MASSLESS_PLACEHOLDER)}" '
                         f'diaginertia="{_f([MASSLESS_PLACEHOLDER] * 3)}"/>')
        indent += "  "
    T = model.tool_placement
    lines.append(f'{indent}<site name="tool" pos="{_f(T[:3, 3])}" quat="{_f(_quat(T[:3, :3]))}"/>')
    if payload_kg > 0:
        inertia = 0.4 * payload_kg * PAYLOAD_RADIUS_M ** 2
        lines += [f'{indent}<body name="payload" pos="{_f(T[:3, 3])}">',
                  f'{indent}  <inertial pos="0 0 0" mass="{_f(payload_kg)}" diaginertia="{_f([inertia] * 3)}"/>',
                  f"{indent}</body>"]
    for i in reversed(range(model.dof)):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines += ["  </worldbody>", "  <actuator>"]
    for i, name in enumerate(model.joint_names):
        t = model.limits.torque[i]
        lines.append(f'    <motor name={quoteattr(name + "_motor")} joint={quoteattr(name)} gear="1" '
                     f'ctrlrange="{_f([-t, t])}"/>')
    lines += ["  </actuator>", "</mujoco>", ""]
    return "\n".join(lines)
