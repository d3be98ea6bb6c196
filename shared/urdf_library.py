"""A virtual-module library from a serial-chain URDF (as the paper does for the Panda, Sec. V):
a base module, one module per revolute joint (a massless proximal body, the joint, the child link
with every link fixed to it), and a flange module at the chain's tip."""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from .errors import InputError
from .inertia import standard_parameters
from .library import PROXIMAL, Body, Connector, GazSigmoid, Joint, JointLimits, Module, Uncertain, ViscousCoulomb
from .validation import check_inertia

# the namespace of the mrrctl: elements (armature, gravity, ...) that shared.urdf writes into a URDF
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


def _body(body_id: str, pi: np.ndarray, connectors) -> Body:
    m = pi[0]
    c = pi[1:4] / m if m > 0 else np.zeros(3)
    I_o = np.array([[pi[4], pi[5], pi[7]], [pi[5], pi[6], pi[8]], [pi[7], pi[8], pi[9]]])
    I_c = I_o - m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
    return Body(body_id, Uncertain.exact(m), Uncertain.exact(c), Uncertain.exact(I_c), tuple(connectors))


def parse_urdf(text: str, name: str) -> tuple[list[Module], np.ndarray | None]:
    """Virtual modules of a serial URDF and its gravity (from ``mrrctl:model``, else None)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise InputError(f"urdf {name!r}", f"not valid XML: {e}") from None
    links = {l.get("name"): l for l in root.findall("link")}
    joints = root.findall("joint")
    extra = {j.get("name"): j for j in root.iter(f"{{{NAMESPACE}}}joint")}
    gravity = next((_floats(m.get("gravity"), 3, "urdf mrrctl:model.gravity")
                    for m in root.iter(f"{{{NAMESPACE}}}model")), None)
    children = {j.find("child").get("link") for j in joints}
    roots = [l for l in links if l not in children]
    if len(roots) != 1:
        raise InputError(f"urdf {name!r}", f"needs exactly one root link, found {roots}")
    by_parent: dict[str, list] = {}
    for j in joints:
        by_parent.setdefault(j.find("parent").get("link"), []).append(j)

    conn = name
    modules, current = [], roots[0]
    # the module being built: its id, name, finished bodies, joint, and its last body (id, standard
    # parameters so far, transform from that body to the current URDF link, proximal connectors)
    module_id, module_name, pending_bodies, joint = f"{name}_base", f"{name} base", [], None
    body_id, body_pi, T_in_body = f"{name}_base", _link_params(links[current], np.eye(4)), np.eye(4)
    proximal_on_body = [Connector("base", PROXIMAL, "f", "base", ())]
    while True:
        out = by_parent.get(current, [])
        if len(out) > 1:
            raise InputError(f"urdf link {current!r}", f"has {len(out)} child joints: not a serial chain")
        if not out:
            break
        j = out[0]
        jname, kind = j.get("name"), j.get("type")
        where = f"urdf joint {jname!r}"
        T = T_in_body @ _origin(j.find("origin"), where)
        child = j.find("child").get("link")
        if kind == "fixed":
            body_pi = body_pi + _link_params(links[child], T)
            T_in_body, current = T, child
            continue
        if kind not in ("revolute", "continuous"):
            raise InputError(f"{where}.type", f"only revolute, continuous and fixed joints are supported, got {kind!r}")
        axis_el = j.find("axis")
        axis = _floats(axis_el.get("xyz") if axis_el is not None else None, 3, f"{where}.axis", [1, 0, 0])
        if np.linalg.norm(axis) == 0:
            raise InputError(f"{where}.axis", "must not be zero")
        Ra = np.eye(4)
        Ra[:3, :3] = _z_to(axis / np.linalg.norm(axis))
        # the module so far ends with a distal connector at this joint's parent-side frame
        body = _body(body_id, body_pi, proximal_on_body + [Connector(f"{body_id}_distal", T, "m", conn, ())])
        modules.append(Module(module_id, module_name, tuple(pending_bodies + [body]), (joint,) if joint else ()))
        lim = j.find("limit")
        lw = f"{where}.limit"
        lower = -math.pi if kind == "continuous" or lim is None or lim.get("lower") is None \
            else float(_floats(lim.get("lower"), 1, f"{lw}.lower")[0])
        upper = math.pi if kind == "continuous" or lim is None or lim.get("upper") is None \
            else float(_floats(lim.get("upper"), 1, f"{lw}.upper")[0])
        if lower > upper:
            raise InputError(lw, f"lower {lower} above upper {upper}")
        if lim is None:
            raise InputError(lw, "missing (effort and velocity limits are required)")
        x = extra.get(jname)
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
        module_id, module_name = f"{name}_{jname}", f"{name} {jname}"
        prox_id = f"{module_id}_in"
        pending_bodies = [Body(prox_id, Uncertain.exact(0.0), Uncertain.exact(np.zeros(3)),
                               Uncertain.exact(np.zeros((3, 3))),
                               (Connector(f"{module_id}_proximal", PROXIMAL, "f", conn, ()),))]
        joint = Joint(jname, prox_id, child, Ra, Ra.T.copy(), limits, gear,
                      Uncertain.exact(armature / gear ** 2), kind_f, Uncertain.exact(params))
        body_id, body_pi, T_in_body, current, proximal_on_body = child, _link_params(links[child], np.eye(4)), \
            np.eye(4), child, []
    if joint is None:
        raise InputError(f"urdf {name!r}", "has no revolute joint")
    body = _body(body_id, body_pi, [Connector(f"{body_id}_distal", np.eye(4), "m", conn, ())])
    modules.append(Module(module_id, module_name, tuple(pending_bodies + [body]), (joint,)))
    flange = Body(f"{name}_flange", Uncertain.exact(0.0), Uncertain.exact(np.zeros(3)),
                  Uncertain.exact(np.zeros((3, 3))),
                  (Connector(f"{name}_flange_proximal", PROXIMAL, "f", conn, ()),
                   Connector(f"{name}_flange_eef", T_in_body, "m", "eef", ())))
    modules.append(Module(f"{name}_flange", f"{name} flange", (flange,), ()))
    return modules, gravity
