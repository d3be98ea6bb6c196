"""Automatic model generation for any assembly (the paper's [22] plus eq. 5).

All rigid bodies between two consecutive joints are merged into one link, expressed in the frame
of the joint that moves it. Kinematics are exact (point-valued); every dynamic parameter is a
nominal value plus an interval box computed with outward-rounded interval arithmetic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.core import intervals as ia
from shared.core.errors import InputError
from shared.core.intervals import Interval
from shared.core.validation import check_inertia
from shared.model.assembly import Assembly
from shared.model.inertia import INERTIA_ORDER, standard_parameters
from shared.model.library import (FRICTION_MODELS, PROXIMAL, Body, Connector, Module, ModuleLibrary, Uncertain,
                                  with_uncertainty)
from shared.model.library_loader import load_library


@dataclass(frozen=True, eq=False)
class FrictionGroup:
    """The joints that share one friction model, with their parameters stacked (k, p)."""

    kind: str
    joints: np.ndarray  # (k,) joint indices
    params: Uncertain  # nominal (k, p), box (k, p)


@dataclass(frozen=True, eq=False)
class Limits:
    position_lower: np.ndarray
    position_upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    torque: np.ndarray
    torque_rate: np.ndarray



def rest_configuration(limits: Limits) -> np.ndarray:
    """Zero where zero is inside the joint range, the middle of the range elsewhere."""
    inside = (limits.position_lower <= 0.0) & (0.0 <= limits.position_upper)
    return np.where(inside, 0.0, 0.5 * (limits.position_lower + limits.position_upper))


@dataclass(frozen=True, eq=False)
class RobotModel:
    """What the assembled robot is: kinematics, and dynamics as nominal + interval box."""

    name: str
    library: str
    module_ids: tuple[str, ...]
    joint_names: tuple[str, ...]
    joint_modules: tuple[str, ...]  # the module each joint belongs to
    placements: np.ndarray  # (n, 4, 4) frame of link i-1 (world for i = 0) -> frame of joint i
    tool_placement: np.ndarray  # (4, 4) frame of the last link -> end-effector connector
    gravity: np.ndarray  # (3,) m/s^2 in the world frame
    inertial: Uncertain  # (n, 10) standard inertial parameters per link, link frame
    mass: Uncertain  # (n,) link mass, eq. 5
    com: Uncertain  # (n, 3) link centre of mass in the link frame, eq. 5
    inertia_com: Uncertain  # (n, 3, 3) link inertia about its CoM, link axes
    armature: Uncertain  # (n,) gear^2 x motor inertia
    gear_ratio: np.ndarray
    friction: tuple[FrictionGroup, ...]
    limits: Limits
    total_mass: float  # nominal, all bodies of all modules (fixed ones included)
    frames: tuple[tuple[str, int, np.ndarray], ...] = ()  # named frames: (name, link (0: base), pose in it)

    @property
    def dof(self) -> int:
        return len(self.joint_names)


# ---------------------------------------------------------------------------------------------
# Rigid-body parameters of one body in a link frame: point and interval versions
# ---------------------------------------------------------------------------------------------
def _rotation_map(R: np.ndarray) -> np.ndarray:
    """6x6 matrix A with vec(R I R^T) = A vec(I), vec in INERTIA_ORDER."""
    A = np.empty((6, 6))
    for k, (i, j) in enumerate(INERTIA_ORDER):
        for l, (a, b) in enumerate(INERTIA_ORDER):
            A[k, l] = R[i, a] * R[j, b] + (R[i, b] * R[j, a] if a != b else 0.0)
    return A


def _vec6(I: np.ndarray) -> np.ndarray:
    return np.stack([I[..., i, j] for i, j in INERTIA_ORDER], axis=-1)


def _shifted_inertia_box(m: Interval, c: Interval) -> Interval:
    """Enclosure of m·(|c|² I - c cᵀ) in INERTIA_ORDER (parallel-axis term)."""
    sq = c.sqr()
    return ia.stack([m * (sq[1] + sq[2]), -(m * (c[0] * c[1])), m * (sq[0] + sq[2]),
                     -(m * (c[0] * c[2])), -(m * (c[1] * c[2])), m * (sq[0] + sq[1])])


def _body_in_link(T: np.ndarray, body: Body):
    """Interval mass, CoM (link frame), rotated CoM inertia (INERTIA_ORDER) of one body."""
    R, p = T[:3, :3], T[:3, 3]
    com = ia.matvec(R, body.com.box) + p
    rotated = ia.matvec(_rotation_map(R), Interval(_vec6(body.inertia.box.lo), _vec6(body.inertia.box.hi)))
    return body.mass.box, com, rotated


def link_parameters(placed: list[tuple[np.ndarray, Body]]):
    """Merge bodies into one link (eq. 5 and its inertia counterpart): nominal and interval
    standard parameters, plus the physical parameters mass, CoM and inertia about the CoM."""
    nominal = np.zeros(10)
    for T, b in placed:
        nominal += standard_parameters(T, float(b.mass.nominal), b.com.nominal, b.inertia.nominal)
    std = Interval(np.zeros(10))
    m_tot = Interval(0.0)
    mc_tot = Interval(np.zeros(3))
    parts = []
    for T, b in placed:
        m, c, rot = _body_in_link(T, b)
        mc = m * c
        std = std + ia.stack([m, mc[0], mc[1], mc[2], *[rot[k] + _shifted_inertia_box(m, c)[k]
                                                         for k in range(6)]])
        m_tot, mc_tot = m_tot + m, mc_tot + mc
        parts.append((m, c, rot))
    # eq. 5: [m_i] = sum [m]; [r_C] = (sum [m][r]) / [m_i]; intersected with the hull of the body
    # CoMs (the link CoM is a convex combination of them)
    massive = [(m, c, rot) for m, c, rot in parts if m.hi > 0]
    m_nom = nominal[0]
    if not massive:
        com = Interval(np.zeros(3))
        com_nom = np.zeros(3)
    else:
        hull = massive[0][1]
        for _, c, _ in massive[1:]:
            hull = hull.hull(c)
        com = hull if m_tot.lo <= 0 else (mc_tot / m_tot).intersect(hull)
        com_nom = nominal[1:4] / m_nom if m_nom > 0 else np.zeros(3)
    inertia_com = Interval(np.zeros(6))
    for m, c, rot in parts:
        inertia_com = inertia_com + rot + _shifted_inertia_box(m, c - com)
    I_o = np.zeros((3, 3))
    for k, (i, j) in enumerate(INERTIA_ORDER):
        I_o[i, j] = I_o[j, i] = nominal[4 + k]
    Ic_nom = I_o - m_nom * (np.dot(com_nom, com_nom) * np.eye(3) - np.outer(com_nom, com_nom))
    return nominal, std, (m_nom, m_tot), (com_nom, com), (Ic_nom, inertia_com)


def _mat3(v6: Interval) -> Interval:
    lo, hi = np.empty((3, 3)), np.empty((3, 3))
    for k, (i, j) in enumerate(INERTIA_ORDER):
        lo[i, j] = lo[j, i] = v6.lo[k]
        hi[i, j] = hi[j, i] = v6.hi[k]
    return Interval(lo, hi)


# ---------------------------------------------------------------------------------------------
# Walking the assembly
# ---------------------------------------------------------------------------------------------
def _connector_desc(c, module: Module) -> str:
    return f"connector {c.id!r} of module {module.id!r} (gender {c.gender!r}, type {c.type!r}, size {list(c.size)})"


def _entry(module: Module, k: int, previous, prev_module):
    """The body and connector through which module ``k`` attaches to what precedes it."""
    where = f"assembly.modules[{k}] (module {module.id!r})"
    females = [(b, c) for b in module.bodies for c in b.connectors if c.gender == "f"]
    if k == 0:
        base = [(b, c) for b, c in females if c.type == "base"]
        if not base:
            raise InputError(where, "first module is not a base: it has no connector of type 'base'")
        return base[0]
    females = [(b, c) for b, c in females if c.type != "base"]
    if not females:
        raise InputError(where, "module has no proximal (female) connector to attach to "
                                f"{_connector_desc(previous, prev_module)}")
    for b, c in females:
        if c.type == previous.type and tuple(c.size) == tuple(previous.size):
            return b, c
    b, c = females[0]
    raise InputError(where, f"connector mismatch: {_connector_desc(c, module)} does not fit "
                            f"{_connector_desc(previous, prev_module)}")


def _walk(module: Module, entry_body: Body, k: int):
    """Bodies and joints from the proximal body to the distal connector, in order."""
    where = f"assembly.modules[{k}] (module {module.id!r})"
    chain, body, seen = [], entry_body, set()
    while True:
        if body.id in seen:
            raise InputError(where, f"joint loop at body {body.id!r}")
        seen.add(body.id)
        chain.append(body)
        nxt = [j for j in module.joints if j.parent == body.id]
        if len(nxt) > 1:
            raise InputError(where, f"body {body.id!r} has several child joints: not a serial chain")
        if not nxt:
            break
        chain.append(nxt[0])
        body = module.body(nxt[0].child)
    used = {x.id for x in chain}
    stray = [x.id for x in module.bodies + module.joints if x.id not in used]
    if stray:
        raise InputError(where, f"not a serial chain from the proximal connector: {stray} not on it")
    distal = [c for c in body.connectors if c.gender == "m"]
    off_chain = [c.id for b in module.bodies if b is not body for c in b.connectors if c.gender == "m"]
    if off_chain or len(distal) > 1:
        raise InputError(where, f"distal (male) connectors {off_chain + [c.id for c in distal]} do not form "
                                "one chain end")
    return chain, (distal[0] if distal else None)


@dataclass(frozen=True, eq=False)
class PlacedModule:
    """One module of an assembly as connected: entry connector, its chain, its distal connector."""

    module: Module
    entry: Connector
    chain: list  # Body, Joint, Body, ... from the proximal body to the distal one
    distal: Connector | None


def connect_modules(assembly: Assembly, library: ModuleLibrary) -> list[PlacedModule]:
    """Check that the modules connect in order (base first, matching connectors, serial chains)."""
    placed, previous, prev_module = [], None, None
    for k, mid in enumerate(assembly.modules):
        module = library.module(mid, f"assembly.modules[{k}]")
        if k > 0 and previous is None:
            raise InputError(f"assembly.modules[{k}] (module {module.id!r})",
                             f"module {prev_module.id!r} before it has no distal connector")
        entry_body, entry = _entry(module, k, previous, prev_module)
        chain, distal = _walk(module, entry_body, k)
        placed.append(PlacedModule(module, entry, chain, distal))
        previous, prev_module = distal, module
    return placed


def _unique(names: list[str]) -> list[str]:
    """Names made unique when a module is used more than once: the second ``n`` is ``n_2``."""
    counts, out = {}, []
    for n in names:
        counts[n] = counts.get(n, 0) + 1
        out.append(n if counts[n] == 1 else f"{n}_{counts[n]}")
    return out


def build_model(assembly: Assembly, library: ModuleLibrary | None = None) -> RobotModel:
    """The robot model of an assembly: exact kinematics, interval dynamics (eq. 5)."""
    if library is None:
        library = load_library(assembly.library, assembly.source_dir)
    T_conn = assembly.base_pose  # world frame of the connector we attach to
    T_link = np.eye(4)  # world frame of the current link at q = 0 (world itself before joint 1)
    links: list[list] = []  # per link: [(T link->body, body)]
    joints, names, joint_modules, placements = [], [], [], []
    total_mass = 0.0
    frames: list[tuple[str, int, np.ndarray]] = []
    placed = connect_modules(assembly, library)
    for pm in placed:
        T_body = T_conn @ PROXIMAL @ np.linalg.inv(pm.entry.pose)
        for item in pm.chain:
            if isinstance(item, Body):
                total_mass += float(item.mass.nominal)
                if links:
                    links[-1].append((np.linalg.inv(T_link) @ T_body, item))
                frames += [(name, len(links), np.linalg.inv(T_link) @ T_body @ T) for name, T in item.frames]
            else:  # a joint starts a new link
                T_joint = T_body @ item.pose_parent
                placements.append(np.linalg.inv(T_link) @ T_joint)
                T_link = T_joint
                T_body = T_joint @ item.pose_child
                links.append([])
                joints.append(item)
                names.append(item.id)
                joint_modules.append(pm.module.id)
        if pm.distal is not None:
            T_conn = T_body @ pm.distal.pose
    if not joints:
        raise InputError("assembly.modules", "the assembly has no joint")
    T_tool = T_conn if placed[-1].distal is not None else T_body
    names, frame_names = _unique(names), _unique([f[0] for f in frames])
    nom, box_lo, box_hi = [], [], []
    mass, com, Ic = [], [], []
    for i, placed in enumerate(links):
        n10, std, m, c, I = link_parameters(placed)
        check_inertia(I[0], f"link {i + 1} (after joint {names[i]!r}, module {joint_modules[i]!r}) merged inertia")
        nom.append(n10)
        # Delta_0 in [Delta] (Sec. II.B) also when rounding in the point nominal leaves a tight box
        box_lo.append(np.minimum(std.lo, n10))
        box_hi.append(np.maximum(std.hi, n10))
        mass.append(m)
        com.append((c[0], c[1].hull(Interval(c[0]))))
        Ic.append((I[0], _mat3(I[1]).hull(Interval(I[0]))))
    gear = np.array([j.gear_ratio for j in joints])
    motor = Uncertain(np.array([float(j.motor_inertia.nominal) for j in joints]),
                      ia.stack([j.motor_inertia.box for j in joints]))
    armature = Uncertain(motor.nominal * gear ** 2, motor.box * gear ** 2)
    groups = []
    for kind in FRICTION_MODELS:
        idx = np.array([i for i, j in enumerate(joints) if j.friction_kind == kind], dtype=int)
        if idx.size:
            groups.append(FrictionGroup(kind, idx, Uncertain(
                np.stack([joints[i].friction.nominal for i in idx]),
                ia.stack([joints[i].friction.box for i in idx]))))
    lim = [j.limits for j in joints]
    limits = Limits(*(np.array([getattr(l, f) for l in lim], dtype=float) for f in
                      ("position_lower", "position_upper", "velocity", "acceleration", "torque", "torque_rate")))
    gravity = library.gravity if assembly.gravity is None else assembly.gravity
    return RobotModel(
        name=assembly.name, library=library.name, module_ids=tuple(assembly.modules),
        joint_names=tuple(names), joint_modules=tuple(joint_modules), placements=np.array(placements),
        tool_placement=np.linalg.inv(T_link) @ T_tool, gravity=np.asarray(gravity, dtype=float),
        inertial=Uncertain(np.array(nom), Interval(np.array(box_lo), np.array(box_hi))),
        mass=Uncertain(np.array([m[0] for m in mass]), ia.stack([m[1] for m in mass])),
        com=Uncertain(np.array([c[0] for c in com]), ia.stack([c[1] for c in com])),
        inertia_com=Uncertain(np.array([i[0] for i in Ic]), ia.stack([i[1] for i in Ic])),
        armature=armature, gear_ratio=gear, friction=tuple(groups), limits=limits,
        total_mass=total_mass, frames=tuple((n, i, T) for n, (_, i, T) in zip(frame_names, frames)))


def model_for(assembly: Assembly, uncertainty: dict | None = None) -> RobotModel:
    """The model of an assembly from its library, with the library's bounds replaced by the
    uncertainty side file ``uncertainty`` if given (a deployment's stored override)."""
    library = load_library(assembly.library, assembly.source_dir)
    if uncertainty is not None:
        library = with_uncertainty(library, uncertainty, f"library {library.name!r} uncertainty override")
    return build_model(assembly, library)


def friction_torque(model: RobotModel, qd: np.ndarray, params: list[np.ndarray] | None = None) -> np.ndarray:
    """Nominal (or given) joint friction torque at velocity ``qd``."""
    tau = np.zeros(model.dof)
    for g, group in enumerate(model.friction):
        p = group.params.nominal if params is None else params[g]
        tau[group.joints] = FRICTION_MODELS[group.kind].evaluate(p, qd[group.joints])
    return tau


def friction_enclosure(model: RobotModel, qd: np.ndarray) -> Interval:
    """Interval enclosure of the friction torque over the friction parameter boxes."""
    lo, hi = np.zeros(model.dof), np.zeros(model.dof)
    for group in model.friction:
        iv = FRICTION_MODELS[group.kind].enclose(group.params.box, qd[group.joints])
        lo[group.joints], hi[group.joints] = iv.lo, iv.hi
    return Interval(lo, hi)
