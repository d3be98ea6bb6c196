"""A virtual-module library from an arm URDF (as the paper does for the Panda, Sec. V): a base
module, one module per revolute joint of the main chain (a massless proximal body, the joint, the
child link with every link fixed to it), and a flange module at the chain's tip.

The URDF may be a tree. The main chain runs from the root to ``tip_link`` if given, else through the
one branch holding the (non-mimic) revolute joints and on along single fixed joints. Every other
link is merged into the body it hangs off as a rigid body (mass, CoM and inertia combined exactly,
as Pinocchio's URDF parser does) and its frame kept as a named frame. Movable joints off the chain
(gripper fingers) and joints named in ``locked_joints`` are locked: at the named position, a mimic
joint at multiplier x its leader's locked position + offset, else at 0 (the lower limit where 0 is
outside the range), with a warning naming them. A mimic joint whose leader is a free chain joint
cannot be modelled (it is coupled): it is refused, and locking it (or its leader) is the way out."""
from __future__ import annotations

import math
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from shared.core.errors import InputError
from shared.core.validation import check_inertia
from shared.model.inertia import standard_parameters
from shared.model.library import (PROXIMAL, Body, Connector, GazSigmoid, Joint, JointLimits, Module, Uncertain,
                                  ViscousCoulomb)

# the namespace of the mrrctl: elements (armature, gravity, ...) that shared.model.urdf writes into a URDF
NAMESPACE = "https://mrrctl.invalid/urdf"


def _floats(text: str | None, count: int, where: str, default=None) -> np.ndarray:
    if text is None:
        if default is None:
            raise InputError(where, "missing")
        return np.asarray(default, dtype=float)
    try:
        v = np.array([float(s) for s in text.split()])
    except ValueError:
        raise InputError(where, f"not numbers: {text!r}") from None
    if v.shape != (count,) or not np.all(np.isfinite(v)):
        raise InputError(where, f"must be {count} finite numbers, got {text!r}")
    return v


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin(el: ET.Element | None, where: str) -> np.ndarray:
    T = np.eye(4)
    if el is not None:
        T[:3, :3] = _rpy(*_floats(el.get("rpy"), 3, f"{where}.origin.rpy", [0, 0, 0]))
        T[:3, 3] = _floats(el.get("xyz"), 3, f"{where}.origin.xyz", [0, 0, 0])
    return T


def _z_to(axis: np.ndarray) -> np.ndarray:
    """A rotation taking z onto ``axis`` (identity for z itself)."""
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, axis), float(np.dot(z, axis))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _link_params(link: ET.Element, T: np.ndarray) -> np.ndarray:
    """Standard parameters of a URDF link's inertial, placed at ``T`` in the body frame."""
    where = f"urdf link {link.get('name')!r}"
    inertial = link.find("inertial")
    if inertial is None:
        return np.zeros(10)
    mass_el, inertia_el = inertial.find("mass"), inertial.find("inertia")
    m = float(_floats(mass_el.get("value") if mass_el is not None else None, 1, f"{where}.inertial.mass")[0])
    if m < 0:
        raise InputError(f"{where}.inertial.mass", f"mass must not be negative, got {m}")
    I = np.zeros((3, 3))
    if inertia_el is not None:
        get = {k: float(_floats(inertia_el.get(k), 1, f"{where}.inertial.inertia.{k}", [0])[0])
               for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        I = np.array([[get["ixx"], get["ixy"], get["ixz"]], [get["ixy"], get["iyy"], get["iyz"]],
                      [get["ixz"], get["iyz"], get["izz"]]])
    Ti = _origin(inertial.find("origin"), f"{where}.inertial")
    R = Ti[:3, :3]
    check_inertia(R @ I @ R.T, f"{where}.inertial.inertia", triangle="warn")
    return standard_parameters(T @ Ti, m, np.zeros(3), I)


def _body(body_id: str, pi: np.ndarray, connectors, frames: dict) -> Body:
    """The body ``body_id`` of 10 standard parameters ``pi``, with the named frames on it."""
    m = pi[0]
    c = pi[1:4] / m if m > 0 else np.zeros(3)
    I_o = np.array([[pi[4], pi[5], pi[7]], [pi[5], pi[6], pi[8]], [pi[7], pi[8], pi[9]]])
    I_c = I_o - m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
    return Body(body_id, Uncertain.exact(m), Uncertain.exact(c), Uncertain.exact(I_c), tuple(connectors),
                tuple((name, T) for name, (body, T) in frames.items() if body == body_id))


@dataclass(frozen=True, eq=False)
class UrdfChain:
    """A URDF as a module chain: the modules, the gravity (``mrrctl:model``, else None), the named
    frames of the links merged into a body (link -> (body id, pose in that body)) and the locked
    joints with their positions."""

    modules: list[Module]
    gravity: np.ndarray | None
    frames: dict[str, tuple[str, np.ndarray]]
    locked: dict[str, float]


_MOVABLE = ("revolute", "continuous", "prismatic")


def _joint_motion(j: ET.Element, value: float, where: str) -> np.ndarray:
    """The transform of a locked movable joint at ``value`` (about / along its axis)."""
    axis_el = j.find("axis")
    axis = _floats(axis_el.get("xyz") if axis_el is not None else None, 3, f"{where}.axis", [1, 0, 0])
    if np.linalg.norm(axis) == 0:
        raise InputError(f"{where}.axis", "must not be zero")
    axis = axis / np.linalg.norm(axis)
    T = np.eye(4)
    if j.get("type") == "prismatic":
        T[:3, 3] = value * axis
    else:
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(value) * K + (1 - math.cos(value)) * K @ K
    return T


def _range(j: ET.Element, where: str) -> tuple[float, float]:
    lim = j.find("limit")
    if j.get("type") == "continuous" or lim is None:
        return -math.inf, math.inf
    lower = float(_floats(lim.get("lower"), 1, f"{where}.limit.lower", [0])[0])
    upper = float(_floats(lim.get("upper"), 1, f"{where}.limit.upper", [0])[0])
    if lower > upper:
        raise InputError(f"{where}.limit", f"lower {lower} above upper {upper}")
    return lower, upper


def _chain_path(root: str, by_parent: dict, tip_link: str | None, parent_of: dict, links: dict) -> list[str]:
    """The links of the main chain, root first: up to ``tip_link``, else through the one branch
    holding the (non-mimic) revolute joints, then on along single fixed joints."""
    if tip_link is not None:
        if tip_link not in links:
            raise InputError("tip_link", f"names no link of the URDF: {tip_link!r}")
        path = [tip_link]
        while path[-1] != root:
            path.append(parent_of[path[-1]].find("parent").get("link"))
        return path[::-1]

    def actuated(link: str) -> bool:
        return any((j.get("type") in ("revolute", "continuous") and j.find("mimic") is None)
                   or actuated(j.find("child").get("link")) for j in by_parent.get(link, []))

    path = [root]
    while True:
        out = by_parent.get(path[-1], [])
        carrying = [j for j in out if (j.get("type") in ("revolute", "continuous") and j.find("mimic") is None)
                    or actuated(j.find("child").get("link"))]
        if len(carrying) > 1:
            raise InputError(f"urdf link {path[-1]!r}", "branches into several chains of revolute joints "
                             f"({', '.join(j.get('name') for j in carrying)}): name the chain's tip_link")
        if carrying or (len(out) == 1 and out[0].get("type") == "fixed"):
            path.append((carrying or out)[0].find("child").get("link"))
        else:
            return path


def _locked_positions(joints: dict, free: set, on_chain: set, requested: dict) -> tuple[dict, list[str]]:
    """Positions of every movable joint not free on the chain: as named in ``locked_joints``, a mimic
    joint following its locked leader (refused on the chain if its leader is free), else 0 (the
    lower limit where 0 is outside the range)."""
    for jn, value in requested.items():
        w = f"locked_joints[{jn!r}]"
        if jn not in joints or joints[jn].get("type") not in _MOVABLE:
            raise InputError(w, "names no revolute, continuous or prismatic joint of the URDF")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(w, f"must be a finite number, got {value!r}")
        lower, upper = _range(joints[jn], f"urdf joint {jn!r}")
        if not lower <= value <= upper:
            raise InputError(w, f"{value} is outside the joint's range [{lower}, {upper}]")
    locked, notes = {}, []

    def position(jn: str, seen: tuple = ()) -> float:
        if jn in locked:
            return locked[jn]
        j, where = joints[jn], f"urdf joint {jn!r}"
        mimic = j.find("mimic")
        if jn in requested:
            locked[jn] = float(requested[jn])
            notes.append(f"{jn} = {locked[jn]:g} (locked_joints)")
        elif mimic is not None and mimic.get("joint") in free and jn in on_chain:
            raise InputError(f"{where}.mimic", f"follows {mimic.get('joint')!r}, a free joint of the chain: a "
                             f"coupled joint cannot be modelled; name {jn!r} in locked_joints to lock it")
        elif mimic is not None and mimic.get("joint") not in free:
            leader = mimic.get("joint")
            if leader not in joints or leader in seen or joints[leader].get("type") not in _MOVABLE:
                raise InputError(f"{where}.mimic.joint", f"names no movable joint it can follow: {leader!r}")
            factor = float(_floats(mimic.get("multiplier"), 1, f"{where}.mimic.multiplier", [1])[0])
            offset = float(_floats(mimic.get("offset"), 1, f"{where}.mimic.offset", [0])[0])
            locked[jn] = factor * position(leader, seen + (jn,)) + offset
            notes.append(f"{jn} = {locked[jn]:g} (mimics {leader})")
        else:
            lower, upper = _range(j, where)
            locked[jn] = 0.0 if lower <= 0.0 <= upper else lower
            notes.append(f"{jn} = {locked[jn]:g}" if mimic is None else
                         f"{jn} = {locked[jn]:g} (mimics the free joint {mimic.get('joint')}: not followed)")
        return locked[jn]

    for jn, j in joints.items():
        if j.get("type") in _MOVABLE and jn not in free:
            position(jn)
    return locked, notes


def parse_urdf(text: str, name: str, locked_joints: dict | None = None,
               tip_link: str | None = None) -> UrdfChain:
    """The virtual modules of a URDF tree's main chain; every other link merged into the body it
    hangs off, its movable joints locked (``locked_joints``: name -> position; a warning names them)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise InputError(f"urdf {name!r}", f"not valid XML: {e}") from None
    links = {l.get("name"): l for l in root.findall("link")}
    joints, by_parent, parent_of = {}, {}, {}
    for j in root.findall("joint"):
        jn, where = j.get("name"), f"urdf joint {j.get('name')!r}"
        if jn in joints:
            raise InputError(where, "duplicate joint name")
        for end in ("parent", "child"):
            el = j.find(end)
            if el is None or el.get("link") not in links:
                raise InputError(f"{where}.{end}", f"names no link of the URDF: {None if el is None else el.get('link')!r}")
        child = j.find("child").get("link")
        if child in parent_of:
            raise InputError(f"urdf link {child!r}", f"is the child of two joints ({parent_of[child].get('name')!r}, "
                             f"{jn!r}): not a tree")
        joints[jn], parent_of[child] = j, j
        by_parent.setdefault(j.find("parent").get("link"), []).append(j)
    extra = {j.get("name"): j for j in root.iter(f"{{{NAMESPACE}}}joint")}
    gravity = next((_floats(m.get("gravity"), 3, "urdf mrrctl:model.gravity")
                    for m in root.iter(f"{{{NAMESPACE}}}model")), None)
    roots = [l for l in links if l not in parent_of]
    if len(roots) != 1:
        raise InputError(f"urdf {name!r}", f"needs exactly one root link, found {roots}")
    if locked_joints is not None and not isinstance(locked_joints, dict):
        raise InputError("locked_joints", "must be an object of joint name -> position")
    requested = dict(locked_joints or {})
    path = _chain_path(roots[0], by_parent, tip_link, parent_of, links)
    on_chain = {parent_of[l].get("name") for l in path[1:]}
    free = {jn for jn in on_chain if joints[jn].get("type") != "fixed" and jn not in requested
            and joints[jn].find("mimic") is None}
    for jn in sorted(free):
        kind = joints[jn].get("type")
        if kind not in ("revolute", "continuous"):
            raise InputError(f"urdf joint {jn!r}.type",
                             f"only revolute, continuous and fixed joints are supported on the chain, got {kind!r}")
    locked, notes = _locked_positions(joints, free, on_chain, requested)
    off_chain = {jn for jn, j in joints.items() if j.get("type") not in _MOVABLE + ("fixed",) and jn not in on_chain}
    if off_chain:
        raise InputError(f"urdf joint {sorted(off_chain)[0]!r}.type", "only revolute, continuous, prismatic and "
                         "fixed joints can be locked off the chain")
    if notes:
        warnings.warn(f"urdf {name!r}: joints locked (not on the chain, mimic, or named in locked_joints): "
                      + ", ".join(notes), stacklevel=2)

    # every link rigidly attached to a body: the base, or the child link of a free joint
    anchor: dict[str, tuple[str, np.ndarray]] = {roots[0]: (f"{name}_base", np.eye(4))}
    order, stack = [], [roots[0]]
    while stack:
        link = stack.pop()
        order.append(link)
        for j in by_parent.get(link, []):
            child, where = j.find("child").get("link"), f"urdf joint {j.get('name')!r}"
            if j.get("name") in free:
                anchor[child] = (child, np.eye(4))
            else:
                body, T = anchor[link]
                T = T @ _origin(j.find("origin"), where)
                if j.get("name") in locked:
                    T = T @ _joint_motion(j, locked[j.get("name")], where)
                anchor[child] = (body, T)
            stack.append(child)
    inertials: dict[str, np.ndarray] = {}
    for link in order:
        body, T = anchor[link]
        inertials[body] = inertials.get(body, np.zeros(10)) + _link_params(links[link], T)
    frames = {l: anchor[l] for l in order if anchor[l][0] != l and l != roots[0]}

    conn = name
    modules, module_id, module_name, pending_bodies, joint = [], f"{name}_base", f"{name} base", [], None
    body_id, proximal_on_body = f"{name}_base", [Connector("base", PROXIMAL, "f", "base", ())]
    for jn in (parent_of[l].get("name") for l in path[1:]):
        if jn not in free:
            continue
        j, where = joints[jn], f"urdf joint {jn!r}"
        T = anchor[j.find("parent").get("link")][1] @ _origin(j.find("origin"), where)
        child = j.find("child").get("link")
        axis_el = j.find("axis")
        axis = _floats(axis_el.get("xyz") if axis_el is not None else None, 3, f"{where}.axis", [1, 0, 0])
        if np.linalg.norm(axis) == 0:
            raise InputError(f"{where}.axis", "must not be zero")
        Ra = np.eye(4)
        Ra[:3, :3] = _z_to(axis / np.linalg.norm(axis))
        # the module so far ends with a distal connector at this joint's parent-side frame
        body = _body(body_id, inertials[body_id], proximal_on_body + [Connector(f"{body_id}_distal", T, "m", conn, ())],
                     frames)
        modules.append(Module(module_id, module_name, tuple(pending_bodies + [body]), (joint,) if joint else ()))
        module_id, module_name = f"{name}_{jn}", f"{name} {jn}"
        prox_id = f"{module_id}_in"
        pending_bodies = [Body(prox_id, Uncertain.exact(0.0), Uncertain.exact(np.zeros(3)),
                               Uncertain.exact(np.zeros((3, 3))),
                               (Connector(f"{module_id}_proximal", PROXIMAL, "f", conn, ()),))]
        joint = _joint(j, where, extra.get(jn), prox_id, child, Ra)
        body_id, proximal_on_body = child, []
    if joint is None:
        raise InputError(f"urdf {name!r}", "has no revolute joint on its chain")
    body = _body(body_id, inertials[body_id], [Connector(f"{body_id}_distal", np.eye(4), "m", conn, ())], frames)
    modules.append(Module(module_id, module_name, tuple(pending_bodies + [body]), (joint,)))
    flange = Body(f"{name}_flange", Uncertain.exact(0.0), Uncertain.exact(np.zeros(3)),
                  Uncertain.exact(np.zeros((3, 3))),
                  (Connector(f"{name}_flange_proximal", PROXIMAL, "f", conn, ()),
                   Connector(f"{name}_flange_eef", anchor[path[-1]][1], "m", "eef", ())))
    modules.append(Module(f"{name}_flange", f"{name} flange", (flange,), ()))
    return UrdfChain(modules, gravity, frames, locked)


def _joint(j: ET.Element, where: str, x: ET.Element | None, prox_id: str, child: str, Ra: np.ndarray) -> Joint:
    """A free chain joint: its limits, gear, motor inertia and friction (URDF and mrrctl elements)."""
    kind, lim, lw = j.get("type"), j.find("limit"), f"{where}.limit"
    if lim is None:
        raise InputError(lw, "missing (effort and velocity limits are required)")
    lower = -math.pi if kind == "continuous" or lim.get("lower") is None \
        else float(_floats(lim.get("lower"), 1, f"{lw}.lower")[0])
    upper = math.pi if kind == "continuous" or lim.get("upper") is None \
        else float(_floats(lim.get("upper"), 1, f"{lw}.upper")[0])
    if lower > upper:
        raise InputError(lw, f"lower {lower} above upper {upper}")
    gear = float(x.get("gear_ratio", 1.0)) if x is not None else 1.0
    armature = float(x.get("armature", 0.0)) if x is not None else 0.0
    accel = float(x.get("acceleration", "inf")) if x is not None else math.inf
    rate = float(x.get("torque_rate", "inf")) if x is not None else math.inf
    limits = JointLimits(lower, upper, float(_floats(lim.get("velocity"), 1, f"{lw}.velocity")[0]), accel,
                         float(_floats(lim.get("effort"), 1, f"{lw}.effort")[0]), rate)
    if x is not None and x.get("friction_kind") == GazSigmoid.kind:
        kind_f, params = GazSigmoid.kind, _floats(x.get("friction_params"), 3, f"{where} mrrctl friction_params")
    else:
        dyn = j.find("dynamics")
        params = np.array([float(dyn.get("damping", 0.0)), float(dyn.get("friction", 0.0))]) \
            if dyn is not None else np.zeros(2)
        kind_f = ViscousCoulomb.kind
    return Joint(j.get("name"), prox_id, child, Ra, Ra.T.copy(), limits, gear,
                 Uncertain.exact(armature / gear ** 2), kind_f, Uncertain.exact(params))
