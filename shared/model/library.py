"""Module libraries: Timor/CoBRA ``modules.json`` files and DH virtual-module sets, with the
uncertainty bounds our side file adds (the Timor format has none).

A module is an immutable value: bodies (mass, centre of mass, inertia about the CoM, connectors)
and joints (poses, limits, gear ratio, motor inertia, a pluggable friction model). Every uncertain
scalar carries its nominal value and an enclosing interval. Reading a library folder (and its
format dispatch, URDF included) is shared.model.library_loader's.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from shared.core import intervals as ia
from shared.core.errors import InputError
from shared.core.intervals import Interval
from shared.core.validation import check_inertia, check_keys, check_pose, nonneg, number

LIBRARIES_ROOT = Path(__file__).resolve().parents[2] / "deploy" / "libraries"
DEFAULT_GRAVITY = (0.0, 0.0, -9.81)
INERTIA_KEYS = ("xx", "yy", "zz", "xy", "xz", "yz")
_INERTIA_INDEX = {"xx": (0, 0), "yy": (1, 1), "zz": (2, 2), "xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


# ---------------------------------------------------------------------------------------------
# Uncertain values and friction models
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Uncertain:
    """A nominal value (scalar or array) and an interval box that contains it."""

    nominal: np.ndarray
    box: Interval

    @classmethod
    def exact(cls, value) -> "Uncertain":
        v = np.asarray(value, dtype=float)
        return cls(v, Interval(v, v))

    def with_nominal(self, value) -> "Uncertain":
        return Uncertain(np.asarray(value, dtype=float), self.box)


class ViscousCoulomb:
    """tau_f = f_v·qd + f_c·sign(qd) (IMPROV modules)."""

    kind = "viscous_coulomb"
    names = ("viscous", "coulomb")

    @staticmethod
    def evaluate(params: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return params[..., 0] * qd + params[..., 1] * np.sign(qd)

    @staticmethod
    def enclose(box: Interval, qd: np.ndarray) -> Interval:
        return box[..., 0] * qd + box[..., 1] * np.sign(qd)


class GazSigmoid:
    """tau_f = phi1/(1+exp(-phi2(qd+phi3))) - phi1/(1+exp(-phi2·phi3)) (Gaz et al. 2019, Panda)."""

    kind = "sigmoid"
    names = ("phi1", "phi2", "phi3")

    @staticmethod
    def evaluate(params: np.ndarray, qd: np.ndarray) -> np.ndarray:
        out = np.empty(np.broadcast_shapes(params.shape[:-1], np.shape(qd)))
        GazSigmoid.evaluator(params)(qd, out)
        return out

    @staticmethod
    def evaluator(params: np.ndarray):
        """The friction for fixed ``params`` (k, 3) with its constant term computed once: ``f(qd, out)``
        writes tau_f at ``qd`` into ``out`` (k,) without allocating."""
        p1, neg_p2, p3 = params[..., 0].copy(), -params[..., 1], params[..., 2].copy()
        offset = p1 / (1.0 + np.exp(neg_p2 * p3))

        def f(qd: np.ndarray, out: np.ndarray) -> None:
            np.add(qd, p3, out=out)
            np.multiply(neg_p2, out, out=out)
            np.exp(out, out=out)
            np.add(1.0, out, out=out)
            np.divide(p1, out, out=out)
            np.subtract(out, offset, out=out)
        return f

    @staticmethod
    def enclose(box: Interval, qd: np.ndarray) -> Interval:
        p1, p2, p3 = box[..., 0], box[..., 1], box[..., 2]
        s1 = 1.0 / (1.0 + ia.exp(-(p2 * (p3 + qd))))
        s0 = 1.0 / (1.0 + ia.exp(-(p2 * p3)))
        return p1 * (s1 - s0)


FRICTION_MODELS: dict[str, type] = {m.kind: m for m in (ViscousCoulomb, GazSigmoid)}


# ---------------------------------------------------------------------------------------------
# Module data
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Connector:
    id: str
    pose: np.ndarray  # body frame -> connector frame (z out of the body)
    gender: str  # "f" (proximal) or "m" (distal)
    type: str
    size: tuple


@dataclass(frozen=True, eq=False)
class Body:
    id: str
    mass: Uncertain  # kg
    com: Uncertain  # (3,) m, body frame
    inertia: Uncertain  # (3, 3) kg m^2 about the CoM, body axes
    connectors: tuple[Connector, ...] = ()
    frames: tuple[tuple[str, np.ndarray], ...] = ()  # named frames fixed on the body: (name, pose in the body)


@dataclass(frozen=True)
class JointLimits:
    position_lower: float
    position_upper: float
    velocity: float
    acceleration: float
    torque: float
    torque_rate: float = math.inf


@dataclass(frozen=True, eq=False)
class Joint:
    id: str
    parent: str
    child: str
    pose_parent: np.ndarray  # parent body -> joint frame (axis z)
    pose_child: np.ndarray  # joint frame after rotation -> child body
    limits: JointLimits
    gear_ratio: float
    motor_inertia: Uncertain  # rotor side, kg m^2
    friction_kind: str
    friction: Uncertain  # (k,) parameters of FRICTION_MODELS[friction_kind]


@dataclass(frozen=True, eq=False)
class Module:
    id: str
    name: str
    bodies: tuple[Body, ...]
    joints: tuple[Joint, ...]

    def body(self, body_id: str) -> Body:
        return next(b for b in self.bodies if b.id == body_id)


@dataclass(frozen=True, eq=False)
class ModuleLibrary:
    name: str
    modules: dict[str, Module]
    gravity: np.ndarray
    uncertainty: "UncertaintySpec"

    def module(self, module_id: str, where: str) -> Module:
        try:
            return self.modules[module_id]
        except KeyError:
            known = ", ".join(sorted(self.modules, key=natural_key))
            raise InputError(where, f"unknown module ID {module_id!r} in library "
                                    f"{self.name!r}; known IDs: {known}") from None


def natural_key(s: str):
    return (0, int(s), "") if s.isdigit() else (1, 0, s)


# ---------------------------------------------------------------------------------------------
# Uncertainty side file
# ---------------------------------------------------------------------------------------------
PARAMETER_CLASSES = ("mass", "inertia", "com", "friction", "motor_inertia")


@dataclass(frozen=True)
class UncertaintySpec:
    """Relative bounds per parameter class, an absolute CoM floor, and per-module overrides:
    ``{"relative": {...}, "com_floor_m": 0.0, "modules": {"21": {"relative": {...},
    "absolute": {"21_body_2.mass": [3.8, 4.0], "21_joint_1.friction.viscous": [14, 17]}}}}``."""

    relative: dict = field(default_factory=lambda: {c: 0.0 for c in PARAMETER_CLASSES})
    com_floor_m: float = 0.0
    modules: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: dict, where: str = "uncertainty") -> "UncertaintySpec":
        check_keys(data, {"relative", "com_floor_m", "modules", "description"}, where)
        rel = _relative(data.get("relative", {}), f"{where}.relative")
        floor = nonneg(data.get("com_floor_m", 0.0), f"{where}.com_floor_m")
        mods = {}
        for mid, ov in data.get("modules", {}).items():
            w = f"{where}.modules[{mid!r}]"
            if not isinstance(ov, dict):
                raise InputError(w, "must be an object")
            check_keys(ov, {"relative", "com_floor_m", "absolute"}, w)
            entry = {"relative": {**rel, **_relative(ov.get("relative", {}), f"{w}.relative", partial=True)},
                     "com_floor_m": nonneg(ov.get("com_floor_m", floor), f"{w}.com_floor_m"),
                     "absolute": ov.get("absolute", {})}
            if not isinstance(entry["absolute"], dict):
                raise InputError(f"{w}.absolute", "must be an object")
            mods[str(mid)] = entry
        return cls(rel, floor, mods)

    def for_module(self, module_id: str) -> dict:
        return self.modules.get(module_id, {"relative": self.relative, "com_floor_m": self.com_floor_m,
                                            "absolute": {}})


def _relative(d, where, partial=False):
    check_keys(d, set(PARAMETER_CLASSES), where)
    out = {} if partial else {c: 0.0 for c in PARAMETER_CLASSES}
    for k, v in d.items():
        out[k] = nonneg(v, f"{where}.{k}")
    return out


# ---------------------------------------------------------------------------------------------
# Applying bounds
# ---------------------------------------------------------------------------------------------
def _absolute(absolute: dict, key: str, nominal: float, where: str, default: Interval) -> Interval:
    """The absolute bound of ``key`` if the spec has one, else ``default``."""
    if key not in absolute:
        return default
    v = absolute[key]
    w = f"{where}.absolute[{key!r}]"
    if not (isinstance(v, (list, tuple)) and len(v) == 2):
        raise InputError(w, "must be [lower, upper]")
    lo, hi = number(v[0], w), number(v[1], w)
    if lo > hi:
        raise InputError(w, f"lower bound {lo} above upper bound {hi}")
    if not lo <= nominal <= hi:
        raise InputError(w, f"interval [{lo}, {hi}] does not contain the nominal value {nominal}")
    return Interval(lo, hi)


def bounded_body(body: Body, spec: dict, where: str) -> Body:
    rel, floor, absolute = spec["relative"], spec["com_floor_m"], spec["absolute"]
    m = float(body.mass.nominal)
    mass = _absolute(absolute, f"{body.id}.mass", m, where, Interval.relative(m, rel["mass"]))
    if mass.lo < 0:  # eq. 5 merges masses: a negative lower bound would admit a negative link mass
        raise InputError(f"{where}: {body.id}.mass", f"lower bound {float(mass.lo):g} kg is negative; a mass "
                                                     "interval must lie in [0, inf)")
    com_lo, com_hi = np.empty(3), np.empty(3)
    for k, axis in enumerate("xyz"):
        c = float(body.com.nominal[k])
        iv = _absolute(absolute, f"{body.id}.com.{axis}", c, where, Interval.relative(c, rel["com"], floor))
        com_lo[k], com_hi[k] = iv.lo, iv.hi
    I = body.inertia.nominal
    in_lo, in_hi = np.empty((3, 3)), np.empty((3, 3))
    for key, (i, j) in _INERTIA_INDEX.items():
        iv = _absolute(absolute, f"{body.id}.inertia.{key}", float(I[i, j]), where,
                       Interval.relative(I[i, j], rel["inertia"]))
        in_lo[i, j] = in_lo[j, i] = iv.lo
        in_hi[i, j] = in_hi[j, i] = iv.hi
    return replace(body, mass=Uncertain(body.mass.nominal, mass), com=Uncertain(body.com.nominal,
                   Interval(com_lo, com_hi)), inertia=Uncertain(I, Interval(in_lo, in_hi)))


def bounded_joint(joint: Joint, spec: dict, where: str) -> Joint:
    rel, absolute = spec["relative"], spec["absolute"]
    mi = float(joint.motor_inertia.nominal)
    motor = _absolute(absolute, f"{joint.id}.motor_inertia", mi, where, Interval.relative(mi, rel["motor_inertia"]))
    names = FRICTION_MODELS[joint.friction_kind].names
    lo, hi = np.empty(len(names)), np.empty(len(names))
    for k, name in enumerate(names):
        p = float(joint.friction.nominal[k])
        iv = _absolute(absolute, f"{joint.id}.friction.{name}", p, where, Interval.relative(p, rel["friction"]))
        lo[k], hi[k] = iv.lo, iv.hi
    return replace(joint, motor_inertia=Uncertain(joint.motor_inertia.nominal, motor),
                   friction=Uncertain(joint.friction.nominal, Interval(lo, hi)))


def with_bounds(module: Module, uncertainty: UncertaintySpec) -> Module:
    spec = uncertainty.for_module(module.id)
    where = f"module {module.id!r} uncertainty"
    known = {f"{b.id}.{p}" for b in module.bodies for p in
             ["mass", "com.x", "com.y", "com.z"] + [f"inertia.{k}" for k in INERTIA_KEYS]}
    known |= {f"{j.id}.motor_inertia" for j in module.joints}
    known |= {f"{j.id}.friction.{n}" for j in module.joints for n in FRICTION_MODELS[j.friction_kind].names}
    unknown = set(spec["absolute"]) - known
    if unknown:
        raise InputError(f"{where}.absolute", f"unknown parameter(s) {sorted(unknown)}")
    return replace(module, bodies=tuple(bounded_body(b, spec, where) for b in module.bodies),
                   joints=tuple(bounded_joint(j, spec, where) for j in module.joints))


# ---------------------------------------------------------------------------------------------
# Timor / CoBRA modules.json
# ---------------------------------------------------------------------------------------------
_TIMOR_BODY_KEYS = {"ID", "mass", "inertia", "r_com", "connectors", "visual", "collision"}
_TIMOR_JOINT_KEYS = {"ID", "parent", "child", "type", "passive", "poseParent", "poseChild", "limits",
                     "gearRatio", "motorInertia", "frictionCoulomb", "frictionViscous"}
_TIMOR_MODULE_KEYS = {"header", "bodies", "joints"}


def _warn_extra(data: dict, known: set, where: str):
    extra = sorted(set(data) - known)
    if extra:
        warnings.warn(f"{where}: fields not used by mrrctl ignored: {extra}", stacklevel=3)


def parse_timor_module(data: dict) -> Module:
    """One module of a Timor modules.json, validated field by field."""
    if not isinstance(data, dict) or "header" not in data or "ID" not in data.get("header", {}):
        raise InputError("module", "missing header.ID")
    mid = str(data["header"]["ID"])
    where = f"module {mid!r}"
    _warn_extra(data, _TIMOR_MODULE_KEYS, where)
    bodies = []
    for k, b in enumerate(data.get("bodies", [])):
        w = f"{where} bodies[{k}]"
        if not isinstance(b, dict) or "ID" not in b:
            raise InputError(w, "missing ID")
        w = f"{where} body {b['ID']!r}"
        _warn_extra(b, _TIMOR_BODY_KEYS, w)
        mass = b.get("mass")
        if isinstance(mass, bool) or not isinstance(mass, (int, float)) or math.isnan(mass) or mass < 0 \
                or not math.isfinite(mass):
            raise InputError(f"{w}.mass", f"mass must be a finite non-negative number, got {mass!r}")
        try:
            inertia = np.asarray(b.get("inertia"), dtype=float)
            com = np.asarray(b.get("r_com"), dtype=float)
        except (TypeError, ValueError):
            raise InputError(w, "inertia and r_com must be numeric") from None
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise InputError(f"{w}.inertia", "must be a finite 3x3 matrix")
        if com.shape != (3,) or not np.all(np.isfinite(com)):
            raise InputError(f"{w}.r_com", "must be a finite 3-vector")
        check_inertia(inertia, f"{w}.inertia", triangle="warn")
        connectors = []
        for c in b.get("connectors", []):
            cw = f"{w} connector {c.get('ID')!r}"
            gender = c.get("gender")
            if gender not in ("f", "m"):
                raise InputError(f"{cw}.gender", f"must be 'f' or 'm', got {gender!r}")
            connectors.append(Connector(str(c.get("ID")), check_pose(c.get("pose"), f"{cw}.pose"), gender,
                                        str(c.get("type")), tuple(c.get("size", ()))))
        bodies.append(Body(str(b["ID"]), Uncertain.exact(float(mass)), Uncertain.exact(com),
                           Uncertain.exact(inertia), tuple(connectors)))
    joints = []
    for k, j in enumerate(data.get("joints", [])):
        w = f"{where} joint {j.get('ID', k)!r}"
        _warn_extra(j, _TIMOR_JOINT_KEYS, w)
        if j.get("type") != "revolute":
            raise InputError(f"{w}.type", f"only revolute joints are supported, got {j.get('type')!r}")
        lim = j.get("limits", {})
        lw = f"{w}.limits"
        lower = number(lim.get("positionLower", -math.pi), f"{lw}.positionLower")
        upper = number(lim.get("positionUpper", math.pi), f"{lw}.positionUpper")
        if lower > upper:
            raise InputError(f"{lw}", f"positionLower {lower} above positionUpper {upper}")
        accel = lim.get("acceleration")
        limits = JointLimits(lower, upper, number(lim.get("velocity"), f"{lw}.velocity", True),
                             math.inf if accel is None else number(accel, f"{lw}.acceleration", True),
                             number(lim.get("peakTorque"), f"{lw}.peakTorque", True))
        friction = np.array([number(j.get("frictionViscous", 0.0), f"{w}.frictionViscous", True),
                             number(j.get("frictionCoulomb", 0.0), f"{w}.frictionCoulomb", True)])
        joints.append(Joint(
            str(j.get("ID")), str(j.get("parent")), str(j.get("child")),
            check_pose(j.get("poseParent"), f"{w}.poseParent"), check_pose(j.get("poseChild"), f"{w}.poseChild"),
            limits, number(j.get("gearRatio", 1.0), f"{w}.gearRatio", True),
            Uncertain.exact(number(j.get("motorInertia", 0.0), f"{w}.motorInertia", True)),
            ViscousCoulomb.kind, Uncertain.exact(friction)))
    body_ids = {b.id for b in bodies}
    for j in joints:
        for end in ("parent", "child"):
            if getattr(j, end) not in body_ids:
                raise InputError(f"{where} joint {j.id!r}.{end}", f"names unknown body {getattr(j, end)!r}")
    return Module(mid, str(data["header"].get("name", mid)), tuple(bodies), tuple(joints))


def parse_timor(data: dict, where: str) -> list[Module]:
    if not isinstance(data, dict) or not isinstance(data.get("modules"), list):
        raise InputError(where, "a Timor library is an object with a 'modules' list")
    _warn_extra(data, {"modules", "ignore_collisions"}, where)
    return [parse_timor_module(m) for m in data["modules"]]


# ---------------------------------------------------------------------------------------------
# DH virtual-module sets (the Panda as in the paper's Section V)
# ---------------------------------------------------------------------------------------------
def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def translation(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def dh_modified(a: float, d: float, alpha: float) -> np.ndarray:
    """Craig's modified DH without the joint angle: RotX(alpha)·TransX(a)·TransZ(d) (RotZ(q) commutes
    with TransZ(d), so the joint rotates about the z axis of this frame)."""
    return rot_x(alpha) @ translation(x=a) @ translation(z=d)


PROXIMAL = rot_x(math.pi)  # a female connector faces -z of its body


def parse_dh(data: dict, name: str) -> list[Module]:
    """Virtual joint modules from a DH + inertial + friction parameter set (e.g. Gaz et al. Panda):
    a base, one module per joint (proximal massless body, the joint, the link body) and a flange."""
    where = f"library {name!r}"
    try:
        dh, links, fric, lim = data["dh"], data["links"], data["friction"], data["limits"]
    except KeyError as e:
        raise InputError(where, f"missing field {e.args[0]!r}") from None
    n = len(links)
    conn = f"{name}"
    zero = Uncertain.exact(0.0)

    def massless(body_id, connectors):
        return Body(body_id, zero, Uncertain.exact(np.zeros(3)), Uncertain.exact(np.zeros((3, 3))),
                    tuple(connectors))

    mods = [Module(f"{name}_base", f"{name} base", (massless(f"{name}_base", [
        Connector("base", PROXIMAL, "f", "base", ()), Connector("base_out", np.eye(4), "m", conn, ())]),), ())]
    for i in range(n):
        row, link, fr = dh[i], links[i], fric[i]
        w = f"{where} link {i + 1}"
        I = link["inertia"]
        inertia = np.array([[I["Ixx"], I["Ixy"], I["Ixz"]], [I["Ixy"], I["Iyy"], I["Iyz"]],
                            [I["Ixz"], I["Iyz"], I["Izz"]]], dtype=float)
        check_inertia(inertia, f"{w}.inertia")
        mass = number(link["mass"], f"{w}.mass", True)
        jid = f"{name}_joint{i + 1}"
        prox = massless(f"{jid}_in", [Connector(f"{jid}_proximal", PROXIMAL, "f", conn, ())])
        body = Body(f"{name}_link{i + 1}", Uncertain.exact(mass), Uncertain.exact(np.asarray(link["com"], float)),
                    Uncertain.exact(inertia), (Connector(f"{jid}_distal", np.eye(4), "m", conn, ()),))
        limits = JointLimits(float(lim["q_min"][i]), float(lim["q_max"][i]), float(lim["dq_max"][i]),
                             float(lim["ddq_max"][i]), float(lim["tau_max"][i]),
                             float(lim.get("dtau_max", [math.inf] * n)[i]))
        if limits.position_lower > limits.position_upper:
            raise InputError(f"{w}.limits", "q_min above q_max")
        joint = Joint(jid, prox.id, body.id, dh_modified(float(row["a"]), float(row["d"]), float(row["alpha"])),
                      np.eye(4), limits, 1.0, zero, GazSigmoid.kind,
                      Uncertain.exact([fr["phi1"], fr["phi2"], fr["phi3"]]))
        mods.append(Module(jid, f"{name} joint {i + 1}", (prox, body), (joint,)))
    flange = dh[n] if len(dh) > n else {"a": 0.0, "d": 0.0, "alpha": 0.0}
    mods.append(Module(f"{name}_flange", f"{name} flange", (massless(f"{name}_flange", [
        Connector(f"{name}_flange_proximal", PROXIMAL, "f", conn, ()),
        Connector(f"{name}_flange_eef", dh_modified(float(flange["a"]), float(flange["d"]), float(flange["alpha"])),
                  "m", "eef", ())]),), ()))
    return mods


# ---------------------------------------------------------------------------------------------
# Locating a library (shared.model.library_loader reads it) and making one from its modules
# ---------------------------------------------------------------------------------------------
def resolve_library(ref: str, relative_to: Path | None = None) -> Path:
    """A library is named (a folder under deploy/libraries) or given as a path (folder or .json)."""
    p = Path(ref)
    if p.is_absolute() or "/" in ref or ref.endswith(".json"):
        return p if p.is_absolute() or relative_to is None else (relative_to / p)
    return LIBRARIES_ROOT / ref


def make_library(name: str, modules: list[Module], spec: UncertaintySpec, gravity=None) -> ModuleLibrary:
    by_id = {}
    for m in modules:
        if m.id in by_id:
            raise InputError(f"module {m.id!r}", "duplicate module ID in library")
        by_id[m.id] = with_bounds(m, spec)
    unknown = set(spec.modules) - set(by_id)
    if unknown:
        raise InputError(f"library {name!r} uncertainty.modules", f"unknown module ID(s) {sorted(unknown)}")
    g = np.asarray(DEFAULT_GRAVITY if gravity is None else gravity, dtype=float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise InputError(f"library {name!r}.gravity", "must be a finite 3-vector")
    return ModuleLibrary(name, by_id, g, spec)


def with_uncertainty(library: ModuleLibrary, spec: dict, where: str = "uncertainty") -> ModuleLibrary:
    """The library with its bounds taken from this side-file JSON instead of its own."""
    return make_library(library.name, list(library.modules.values()), UncertaintySpec.from_dict(spec, where),
                        library.gravity)


# ---------------------------------------------------------------------------------------------
# "True" parameters: a seeded model-error spec (paper Sec. IV: +4 % masses/inertias, +2 % CoM,
# +8 % friction; Sec. V: uniformly within ±5/2.5/8 %)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelErrorSpec:
    mass: float = 0.0
    inertia: float = 0.0
    com: float = 0.0
    friction: float = 0.0
    motor_inertia: float = 0.0
    mode: str = "fixed"  # "fixed": every parameter scaled by (1 + e); "uniform": by (1 + U(-e, e))

    @classmethod
    def from_dict(cls, d: dict, where="model_error") -> "ModelErrorSpec":
        check_keys(d, set(PARAMETER_CLASSES) | {"mode"}, where)
        mode = d.get("mode", "fixed")
        if mode not in ("fixed", "uniform"):
            raise InputError(f"{where}.mode", f"must be 'fixed' or 'uniform', got {mode!r}")
        return cls(**{k: number(d[k], f"{where}.{k}") for k in PARAMETER_CLASSES if k in d}, mode=mode)


def perturbed(module: Module, spec: ModelErrorSpec, rng: np.random.Generator) -> Module:
    """The module with nominal values replaced by "true" ones (bounds unchanged). Inertia tensors
    are scaled as a whole, which keeps them physically consistent."""
    def factor(e, size=None):
        if spec.mode == "fixed":
            return 1.0 + e if size is None else np.full(size, 1.0 + e)
        return 1.0 + rng.uniform(-e, e, size)

    bodies = tuple(replace(b, mass=b.mass.with_nominal(b.mass.nominal * factor(spec.mass)),
                           com=b.com.with_nominal(b.com.nominal * factor(spec.com, 3)),
                           inertia=b.inertia.with_nominal(b.inertia.nominal * factor(spec.inertia)))
                   for b in module.bodies)
    joints = tuple(replace(j, motor_inertia=j.motor_inertia.with_nominal(
                               j.motor_inertia.nominal * factor(spec.motor_inertia)),
                           friction=j.friction.with_nominal(
                               j.friction.nominal * factor(spec.friction, j.friction.nominal.shape)))
                   for j in module.joints)
    return replace(module, bodies=bodies, joints=joints)


def perturbed_library(library: ModuleLibrary, spec: ModelErrorSpec, seed: int) -> ModuleLibrary:
    rng = np.random.default_rng(seed)
    return replace(library, modules={k: perturbed(m, spec, rng) for k, m in sorted(library.modules.items())})


def map_nominals(library: ModuleLibrary, body_fn: Callable[[Body], Body],
                 joint_fn: Callable[[Joint], Joint]) -> ModuleLibrary:
    """A library with every body and joint passed through the given functions (for sampling)."""
    return replace(library, modules={k: replace(m, bodies=tuple(body_fn(b) for b in m.bodies),
                                                joints=tuple(joint_fn(j) for j in m.joints))
                                     for k, m in library.modules.items()})
