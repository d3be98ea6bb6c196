"""Model generation (issue 2): total mass and DoF against the raw module files, and the interval
link parameters (eq. 5) enclosing every link parameter that module parameters inside their
bounds produce, checked over >= 1,000 random and vertex draws per shipped assembly.

The reference link parameters of a draw are computed here, in extended precision (numpy
longdouble), from the bodies' placements in their link frames found by walking the module chain.
"""
import json
import math
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from shared.model.assembly import load_assembly
from shared.model.inertia import INERTIA_ORDER
from shared.model.library import UncertaintySpec, make_library, map_nominals, rot_x
from shared.model.library_loader import load_library
from shared.model.robot import build_model

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality:UserWarning")

ROOT = Path(__file__).resolve().parents[1]
DOF = {"paper-1": 4, "paper-2": 6, "paper-3": 6, "paper-4": 6, "paper-5": 6, "paper-6": 6, "panda": 7}
ASSEMBLIES = list(DOF)
DRAWS = 1000
LD = np.longdouble
ROWS, COLS = np.array(INERTIA_ORDER).T


@lru_cache(maxsize=None)
def _loaded(name):
    assembly = load_assembly(name)
    library = load_library(assembly.library, assembly.source_dir)
    return assembly, library, build_model(assembly, library)


# --- must-show 1: total mass and DoF ----------------------------------------------------------
def _raw_mass_and_joint_count(name):
    """From the shipped JSON files alone: the sum of all body masses of the assembly's modules."""
    assembly = json.loads((ROOT / "deploy" / "assemblies" / f"{name}.json").read_text())
    lib_dir = ROOT / "deploy" / "libraries" / assembly["library"]
    desc = json.loads((lib_dir / "library.json").read_text())
    raw = json.loads((lib_dir / desc["file"]).read_text())
    if desc["format"] == "timor":
        modules = {str(m["header"]["ID"]): m for m in raw["modules"]}
        masses = [b["mass"] for mid in assembly["modules"] for b in modules[mid]["bodies"]]
        joints = sum(len(modules[mid]["joints"]) for mid in assembly["modules"])
    else:  # DH set: module panda_jointK carries link K; base and flange are massless
        links = [int(mid.removeprefix("panda_joint")) for mid in assembly["modules"] if "_joint" in mid]
        masses = [raw["links"][k - 1]["mass"] for k in links]
        joints = len(links)
    return math.fsum(masses), joints


@pytest.mark.parametrize("name", ASSEMBLIES)
def test_total_mass_and_dof_match_the_module_files(name):
    _, _, model = _loaded(name)
    mass, joints = _raw_mass_and_joint_count(name)
    assert model.dof == DOF[name] == joints
    assert len(model.joint_names) == len(set(model.joint_names)) == model.dof
    assert model.total_mass == pytest.approx(mass, abs=1e-12)
    # every body of the arm after the first joint is in some link: the link masses add up too
    assert math.fsum(model.mass.nominal) <= mass + 1e-12


# --- an independent walk of the module chain --------------------------------------------------
def _placed_bodies(assembly, library):
    """(link index, link frame -> body frame, body) of every body moved by a joint, and the joints.
    Follows the Timor convention: a module attaches by its female connector (z flipped), a joint
    starts a new link at pose_parent, its child body sits at pose_child, the male connector leads on."""
    placed, joints = [], []
    T_conn, T_link = assembly.base_pose, None
    for mid in assembly.modules:
        module = library.modules[mid]
        body, entry = next((b, c) for b in module.bodies for c in b.connectors if c.gender == "f")
        T_body = T_conn @ rot_x(math.pi) @ np.linalg.inv(entry.pose)
        while True:
            if T_link is not None:
                placed.append((len(joints) - 1, np.linalg.inv(T_link) @ T_body, body))
            joint = next((j for j in module.joints if j.parent == body.id), None)
            if joint is None:
                break
            joints.append(joint)
            T_link = T_body @ joint.pose_parent
            T_body = T_link @ joint.pose_child
            body = module.body(joint.child)
        male = [c for c in body.connectors if c.gender == "m"]
        if male:
            T_conn = T_body @ male[0].pose
    return placed, joints


def _link_parameters(placed, draws, dof):
    """Per draw and link, in longdouble: the 10 standard parameters, mass, CoM and inertia about
    the CoM of the merged link (eq. 5: m = sum m_b, m c = sum m_b c_b; parallel-axis theorem)."""
    n = len(next(iter(draws.values()))[0])
    std = np.zeros((n, dof, 10), LD)
    eye = np.eye(3, dtype=LD)
    for link, T, body in placed:
        m, c, I = draws[body.id]
        R, p = T[:3, :3].astype(LD), T[:3, 3].astype(LD)
        c_link = np.einsum("ij,nj->ni", R, c) + p
        I_rot = np.einsum("ij,njk,lk->nil", R, I, R)
        shift = np.einsum("ni,ni->n", c_link, c_link)[:, None, None] * eye - c_link[:, :, None] * c_link[:, None, :]
        I_origin = I_rot + m[:, None, None] * shift
        std[:, link, 0] += m
        std[:, link, 1:4] += m[:, None] * c_link
        std[:, link, 4:] += I_origin[:, ROWS, COLS]
    mass = std[..., 0]
    massive = mass > 0
    com = np.where(massive[..., None], std[..., 1:4] / np.where(massive, mass, 1)[..., None], 0)
    I_origin = np.zeros((n, dof, 3, 3), LD)
    I_origin[..., ROWS, COLS] = std[..., 4:]
    I_origin[..., COLS, ROWS] = std[..., 4:]
    shift = np.einsum("nli,nli->nl", com, com)[..., None, None] * eye - com[..., :, None] * com[..., None, :]
    return std, mass, com, I_origin - mass[..., None, None] * shift, massive


def _as_draws(values: dict):
    return {k: tuple(np.asarray(v, dtype=LD) for v in vs) for k, vs in values.items()}


def _inside(box, values, what, mask=None):
    lo, hi = box.lo.astype(LD), box.hi.astype(LD)
    bad = (values < lo) | (values > hi)
    if mask is not None:
        bad &= mask
    assert not bad.any(), f"{what}: {int(bad.sum())} of {bad.size} values outside the box"


@pytest.mark.parametrize("name", ASSEMBLIES)
def test_independent_walk_reproduces_the_nominal_link_parameters(name):
    assembly, library, model = _loaded(name)
    placed, joints = _placed_bodies(assembly, library)
    assert [j.id for j in joints] == list(model.joint_names)
    draws = _as_draws({b.id: ([b.mass.nominal], [b.com.nominal], [b.inertia.nominal]) for _, _, b in placed})
    std, mass, com, inertia_com, _ = _link_parameters(placed, draws, model.dof)
    np.testing.assert_allclose(std[0].astype(float), model.inertial.nominal, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mass[0].astype(float), model.mass.nominal, rtol=0, atol=1e-12)
    np.testing.assert_allclose(com[0].astype(float), model.com.nominal, rtol=0, atol=1e-12)
    np.testing.assert_allclose(inertia_com[0].astype(float), model.inertia_com.nominal, rtol=0, atol=1e-12)


# --- must-show 4: enclosure over random and vertex draws -------------------------------------
INTERIOR, VERTEX, MIXED = 0, 1, 2


def _draw_kinds(n, rng):
    """Per draw: the all-lower and all-upper corners first, then 40 % vertices (every parameter at
    a random bound), 20 % mixed (each parameter at a bound with probability 1/2), the rest interior."""
    kinds = rng.choice([VERTEX, MIXED, INTERIOR], size=n, p=[0.4, 0.2, 0.4])
    corner = np.full(n, -1)
    corner[:2] = [0, 1]
    return kinds, corner


def _draw(box, kinds, corner, rng):
    shape = kinds.shape + box.shape
    lo, hi = np.broadcast_to(box.lo, shape), np.broadcast_to(box.hi, shape)
    interior = np.clip(lo + rng.random(shape) * (hi - lo), lo, hi)
    upper = rng.random(shape) < 0.5
    expand = (slice(None),) + (None,) * len(box.shape)
    upper = np.where(corner[expand] >= 0, corner[expand] == 1, upper)
    k = kinds[expand]
    at_bound = (k == VERTEX) | (corner[expand] >= 0) | ((k == MIXED) & (rng.random(shape) < 0.5))
    return np.where(at_bound, np.where(upper, hi, lo), interior)


def _symmetric(I):
    return np.triu(I) + np.swapaxes(np.triu(I, 1), -1, -2)


@pytest.mark.parametrize("name", ASSEMBLIES)
def test_link_parameter_boxes_enclose_random_and_vertex_draws(name):
    assembly, library, model = _loaded(name)
    placed, joints = _placed_bodies(assembly, library)
    rng = np.random.default_rng(sum(map(ord, name)))
    kinds, corner = _draw_kinds(DRAWS, rng)
    draws = _as_draws({b.id: (_draw(b.mass.box, kinds, corner, rng), _draw(b.com.box, kinds, corner, rng),
                              _symmetric(_draw(b.inertia.box, kinds, corner, rng))) for _, _, b in placed})
    std, mass, com, inertia_com, massive = _link_parameters(placed, draws, model.dof)
    _inside(model.inertial.box, std, "standard parameters")
    _inside(model.mass.box, mass, "link mass")
    _inside(model.com.box, com, "link CoM", mask=massive[..., None])
    _inside(model.inertia_com.box, inertia_com, "link inertia about the CoM")
    for i, joint in enumerate(joints):
        motor = _draw(joint.motor_inertia.box, kinds, corner, rng).astype(LD)
        _inside(model.armature.box[i], LD(joint.gear_ratio) ** 2 * motor, f"armature of joint {i}")
    for group in model.friction:
        for row, i in enumerate(group.joints):
            params = _draw(joints[i].friction.box, kinds, corner, rng)
            _inside(group.params.box[row], params, f"{group.kind} friction of joint {i}")
    assert (kinds == VERTEX).sum() >= 0.3 * DRAWS  # a good share of the draws are box corners


def _whole_inertia_factor(body, kind, rng):
    """A scale factor of the inertia tensor that keeps every element in its box (scaling keeps
    the tensor physically consistent, so the drawn library passes the merged-link check)."""
    I, lo, hi = body.inertia.nominal, body.inertia.box.lo, body.inertia.box.hi
    nz = I != 0
    if not nz.any():
        return 1.0
    f = np.sort(np.stack([lo[nz] / I[nz], hi[nz] / I[nz]]), axis=0)
    f_lo, f_hi = f[0].max(), f[1].min()
    return [f_lo, f_hi][rng.integers(2)] if kind == VERTEX else rng.uniform(f_lo, f_hi)


@pytest.mark.parametrize("name", ASSEMBLIES)
def test_models_built_from_drawn_libraries_stay_in_the_boxes(name):
    """The whole pipeline (map_nominals + build_model) on a few draws: the drawn model's nominal
    parameters equal the reference computation, which lies in the nominal model's boxes."""
    assembly, library, model = _loaded(name)
    placed, _ = _placed_bodies(assembly, library)
    rng = np.random.default_rng(7)
    for k in range(12):
        kind = VERTEX if k % 2 == 0 else INTERIOR
        one = np.array([kind])
        values = {}
        for _, _, b in placed:
            f = _whole_inertia_factor(b, kind, rng)
            values[b.id] = (_draw(b.mass.box, one, np.array([-1]), rng)[0],
                            _draw(b.com.box, one, np.array([-1]), rng)[0],
                            np.clip(f * b.inertia.nominal, b.inertia.box.lo, b.inertia.box.hi))
        joint_values = {}
        for m in library.modules.values():
            for j in m.joints:
                joint_values[j.id] = (_draw(j.motor_inertia.box, one, np.array([-1]), rng)[0],
                                      _draw(j.friction.box, one, np.array([-1]), rng)[0])

        def body_fn(b):
            if b.id not in values:
                return b
            m, c, I = values[b.id]
            return replace(b, mass=b.mass.with_nominal(m), com=b.com.with_nominal(c),
                           inertia=b.inertia.with_nominal(I))

        def joint_fn(j):
            motor, friction = joint_values[j.id]
            return replace(j, motor_inertia=j.motor_inertia.with_nominal(motor),
                           friction=j.friction.with_nominal(friction))

        drawn = build_model(assembly, map_nominals(library, body_fn, joint_fn))
        ref = _link_parameters(placed, _as_draws({b: ([m], [c], [I]) for b, (m, c, I) in values.items()}),
                               model.dof)
        std, mass, com, inertia_com, massive = (v[0] for v in ref)
        np.testing.assert_allclose(drawn.inertial.nominal, std.astype(float), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(drawn.mass.nominal, mass.astype(float), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(drawn.com.nominal, com.astype(float), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(drawn.inertia_com.nominal, inertia_com.astype(float), rtol=1e-12, atol=1e-15)
        _inside(model.inertial.box, std, "standard parameters")
        _inside(model.mass.box, mass, "link mass")
        _inside(model.com.box, com, "link CoM", mask=massive[:, None])
        _inside(model.inertia_com.box, inertia_com, "link inertia about the CoM")
        assert np.all(model.armature.box.contains(drawn.armature.nominal))
        for group, drawn_group in zip(model.friction, drawn.friction):
            assert np.all(group.params.box.contains(drawn_group.params.nominal))


# --- zero-width bounds ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ASSEMBLIES)
def test_zero_width_bounds_reproduce_the_nominal(name):
    assembly, library, model = _loaded(name)
    exact = make_library(library.name, list(library.modules.values()), UncertaintySpec(), library.gravity)
    point = build_model(assembly, exact)
    values = [(point.inertial, model.inertial.nominal), (point.mass, model.mass.nominal),
              (point.com, model.com.nominal), (point.inertia_com, model.inertia_com.nominal),
              (point.armature, model.armature.nominal)]
    values += [(pg.params, mg.params.nominal) for pg, mg in zip(point.friction, model.friction)]
    for uncertain, nominal in values:
        np.testing.assert_array_equal(uncertain.nominal, nominal)
        np.testing.assert_allclose(uncertain.box.lo, nominal, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(uncertain.box.hi, nominal, rtol=1e-12, atol=1e-12)
        assert np.all(uncertain.box.contains(nominal))


def test_the_shipped_bounds_are_not_zero_width():
    """The enclosure tests above are not vacuous: the paper's relative bounds widen the boxes."""
    _, _, model = _loaded("paper-5")
    width = model.mass.box.hi - model.mass.box.lo
    massive = model.mass.nominal > 0
    np.testing.assert_allclose(width[massive], 0.1 * model.mass.nominal[massive], rtol=1e-9)
