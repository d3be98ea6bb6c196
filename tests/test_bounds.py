"""The rho bound (eqs. 10-13) contains the model-mismatch torque w_ID for every parameter in the box.

w_ID is computed independently of the bounds: Pinocchio's rnea of a model built with the drawn
parameters plus the library's friction model with the drawn parameters, minus the nominal. For
most draws the torque is evaluated through linearity (one regressor per state, one matrix
product for many draws); a subset of the same kind of draws, and every module-level draw, goes
through rnea of a real drawn model, which also checks that the linear path equals rnea.
"""
import decimal
import warnings
from dataclasses import replace
from fractions import Fraction

import numpy as np
import pinocchio as pin
import pytest

from shared.control.bounds import BOUND_METHODS, IANEA, ExactHull, make_bound
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.library import FRICTION_MODELS, Uncertain, UncertaintySpec, make_library, map_nominals
from shared.model.library_loader import load_library
from shared.model.robot import _vec6, build_model, friction_enclosure, friction_torque

ASSEMBLIES = ["paper-1", "paper-2", "paper-3", "paper-4", "paper-5", "paper-6", "panda"]
STATES = 25
LINEAR_DRAWS = 400  # per state: 25 x 400 = 10,000 parameter draws per assembly
MODEL_DRAWS = 40  # standard-parameter draws through rnea of a drawn model, at every state
MODULE_DRAWS = 20  # module-level draws (eq. 5 from drawn module parameters), at every state


def _library(assembly, relative=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the IMPROV data's known triangle-inequality warning
        lib = load_library(assembly.library, assembly.source_dir)
        if relative is None:
            return lib
        spec = UncertaintySpec(relative={**lib.uncertainty.relative, **relative})
        return make_library(lib.name, list(lib.modules.values()), spec, lib.gravity)


class Case:
    """An assembly with its model, nominal Pinocchio model, disturbance bound and random states."""

    def __init__(self, name):
        self.name = name
        self.assembly = load_assembly(name)
        self.library = _library(self.assembly)
        self.model = build_model(self.assembly, self.library)
        self.pm = pinocchio_model(self.model)
        self.d_max = np.linspace(0.05, 0.4, self.model.dof)
        self.bounds = {key: cls(self.model, self.d_max) for key, cls in BOUND_METHODS.items()}
        self.states = random_states(self.model, np.random.default_rng(sum(map(ord, name))), STATES)

    def tau(self, pm, data, q, qd, y, friction_params=None):
        return pin.rnea(pm, data, q, qd, y) + friction_torque(self.model, qd, friction_params)


def random_states(model, rng, count):
    """q within limits, qd within velocity limits (some joints at rest), y of plausible size."""
    lo = np.maximum(model.limits.position_lower, -np.pi)
    hi = np.minimum(model.limits.position_upper, np.pi)
    acc = np.minimum(model.limits.acceleration, 10.0)
    states = []
    for k in range(count):
        q = rng.uniform(lo, hi)
        qd = rng.uniform(-1, 1, model.dof) * model.limits.velocity
        qd[rng.random(model.dof) < 0.15] = 0.0
        if k == 0:
            qd[:] = 0.0
        states.append((q, qd, rng.uniform(-1, 1, model.dof) * acc))
    return states


@pytest.fixture(scope="module", params=ASSEMBLIES)
def case(request):
    return Case(request.param)


def draw(rng, lo, hi, count, corner_share=0.5):
    """``count`` points of the box [lo, hi] (any shape): a share at random vertices, the rest uniform."""
    lo, hi = np.broadcast_arrays(lo, hi)
    u = rng.random((count,) + lo.shape)
    corners = rng.random(count) < corner_share
    u[corners] = np.round(u[corners])
    return lo + u * (hi - lo)


def draw_parameters(rng, model, count):
    """Standard inertial (count, n, 10), armature (count, n), friction [(count, k, p)] draws. A box
    that is only outward rounding around an exact 0 (a massless link) stays at 0: Pinocchio rejects
    the 1e-309 non-positive inertias in it."""
    inertial = off_rounding(model, draw(rng, model.inertial.box.lo, model.inertial.box.hi, count))
    armature = draw(rng, model.armature.box.lo, model.armature.box.hi, count)
    friction = [draw(rng, g.params.box.lo, g.params.box.hi, count) for g in model.friction]
    return inertial, armature, friction


def off_rounding(model, inertial):
    box = model.inertial.box
    return np.where(box.hi - box.lo < 1e-290, model.inertial.nominal, inertial)


def draw_disturbance(rng, d_max, count):
    return draw(rng, -d_max, d_max, count)


def friction_batch(model, qd, friction):
    """Friction torque (count, n) of drawn parameters, from the library's point models."""
    out = np.zeros((friction[0].shape[0], model.dof)) if friction else 0.0
    for group, params in zip(model.friction, friction):
        out[:, group.joints] = FRICTION_MODELS[group.kind].evaluate(params, qd[group.joints])
    return out


def tolerance(tau0):
    """Floating-point noise of the independent w_ID computation (a real violation is far larger)."""
    return 1e-9 * (1.0 + np.abs(tau0))


def assert_contained(case, state, w, tau0, what, methods=tuple(BOUND_METHODS)):
    """w_ID (draws, n) in [Phi_ID] of the given bounds, and |w_ID| <= rho (eq. 13)."""
    tol = tolerance(tau0)
    for key in methods:
        bound = case.bounds[key]
        lower, upper = bound.phi(*state)
        low = np.nonzero(w < lower - tol)
        high = np.nonzero(w > upper + tol)
        assert low[0].size == 0 and high[0].size == 0, (
            f"{key}: {case.name} {what}: w_ID outside [Phi_ID] at {low[0].size + high[0].size} places, "
            f"worst {np.max(np.concatenate([(lower - w)[low], (w - upper)[high]]))}")
        assert np.all(np.abs(w) <= bound.rho(*state) + tol)


# ---------------------------------------------------------------------------------------------
# Containment: eq. 13 for >= 10,000 parameter draws per assembly
# ---------------------------------------------------------------------------------------------
def _linear_draws_contained(case, seed, inertial_draws, methods, what):
    """LINEAR_DRAWS draws per state (25 states: 10,000 in all) through the regressor: inertial
    parameters from ``inertial_draws(rng, model, count)``, armature, friction and disturbance from
    their boxes, half at vertices; w_ID must lie in the bounds of ``methods``."""
    model, rng = case.model, np.random.default_rng(seed)
    data = case.pm.createData()
    total = 0
    for q, qd, y in case.states:
        tau0 = case.tau(case.pm, data, q, qd, y)
        Y = pin.computeJointTorqueRegressor(case.pm, data, q, qd, y).copy()
        _, armature, friction = draw_parameters(rng, model, LINEAR_DRAWS)
        tau = (inertial_draws(rng, model, LINEAR_DRAWS).reshape(LINEAR_DRAWS, -1) @ Y.T + armature * y
               + friction_batch(model, qd, friction))
        w = tau - tau0 - draw_disturbance(rng, case.d_max, LINEAR_DRAWS)
        assert_contained(case, (q, qd, y), w, tau0, what, methods)
        total += LINEAR_DRAWS
    assert total >= 10_000


def test_linear_draws_contained(case):
    """Standard-parameter draws inside the exact hull (its box is the standard-parameter box)."""
    _linear_draws_contained(case, 1, lambda rng, model, count: draw_parameters(rng, model, count)[0],
                            ("exact",), "linear draws")


def physical_draws(rng, model, count):
    """Standard parameters (count, n, 10) of links whose mass, CoM and CoM inertia are drawn inside
    the eq. 5 boxes (half at vertices): IANEA's [Delta]."""
    m = draw(rng, model.mass.box.lo, model.mass.box.hi, count)
    c = draw(rng, model.com.box.lo, model.com.box.hi, count)
    i6 = draw(rng, _vec6(model.inertia_com.box.lo), _vec6(model.inertia_com.box.hi), count)
    cx, cy, cz = c[..., 0], c[..., 1], c[..., 2]
    shifted = np.stack([cy**2 + cz**2, -cx * cy, cx**2 + cz**2, -cx * cz, -cy * cz, cx**2 + cy**2], axis=-1)
    return off_rounding(model, np.concatenate([m[..., None], m[..., None] * c, i6 + m[..., None] * shifted],
                                              axis=-1))


def test_physical_draws_contained_in_ianea(case):
    """Draws of the physical link parameters (eq. 5 boxes) inside IANEA's bound."""
    _linear_draws_contained(case, 5, physical_draws, ("ianea",), "physical draws")


def test_drawn_models_contained_and_linear_path_equals_rnea(case):
    """Standard-parameter draws (half at vertices) as real Pinocchio models: rnea equals the
    regressor path, and the bounds contain w_ID at every state."""
    model, rng = case.model, np.random.default_rng(2)
    inertial, armature, friction = draw_parameters(rng, model, MODEL_DRAWS)
    models = [pinocchio_model(model, inertial=inertial[k], armature=armature[k]) for k in range(MODEL_DRAWS)]
    datas = [pm.createData() for pm in models]
    data = case.pm.createData()
    for q, qd, y in case.states:
        tau0 = case.tau(case.pm, data, q, qd, y)
        tau = np.array([case.tau(pm, dt, q, qd, y, [f[k] for f in friction])
                        for k, (pm, dt) in enumerate(zip(models, datas))])
        Y = pin.computeJointTorqueRegressor(case.pm, data, q, qd, y)
        linear = inertial.reshape(MODEL_DRAWS, -1) @ Y.T + armature * y + friction_batch(model, qd, friction)
        np.testing.assert_allclose(linear, tau, rtol=1e-10, atol=1e-10)
        w = tau - tau0 - draw_disturbance(rng, case.d_max, MODEL_DRAWS)
        assert_contained(case, (q, qd, y), w, tau0, "drawn rnea models", ("exact",))


def test_hot_path_equals_the_checked_path_over_successive_states(case):
    """``nominal_and_rho`` (the controller's path: work buffers and Pinocchio's regressor reused every
    call) gives, state after state, tau_0 = rnea + the model's friction and the same rho as ``rho``
    and as a bound of its own made for that state alone."""
    bound, data = case.bounds["exact"], case.pm.createData()
    kept = []
    for q, qd, y in case.states:
        tau0, rho = (a.copy() for a in bound.nominal_and_rho(q, qd, y))
        np.testing.assert_allclose(tau0, case.tau(case.pm, data, q, qd, y), rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(rho, bound.rho(q, qd, y))
        fresh = ExactHull(case.model, case.d_max)
        np.testing.assert_array_equal(rho, fresh.rho(q, qd, y))
        kept.append((tau0, rho))
    for (q, qd, y), (tau0, rho) in zip(case.states[::-1], kept[::-1]):  # the other order: no state carried
        np.testing.assert_array_equal(bound.nominal_and_rho(q, qd, y)[1], rho)


def _module_draw(library, rng, corner):
    """Every module parameter drawn inside its box (vertices if ``corner``); each inertia tensor is
    scaled as a whole, so every body stays physically consistent."""
    def pick(lo, hi):
        u = rng.random(np.shape(lo))
        return np.asarray(lo + (np.round(u) if corner else u) * (np.asarray(hi) - lo), dtype=float)

    def body(b):
        I, box = b.inertia.nominal, b.inertia.box
        nz = I != 0
        ratios = np.sort(np.stack([box.lo[nz] / I[nz], box.hi[nz] / I[nz]]), axis=0)
        scale = pick(ratios[0].max(), ratios[1].min()) if nz.any() else 1.0
        return replace(b, mass=b.mass.with_nominal(pick(b.mass.box.lo, b.mass.box.hi)),
                       com=b.com.with_nominal(pick(b.com.box.lo, b.com.box.hi)),
                       inertia=b.inertia.with_nominal(I * scale))

    def joint(j):
        return replace(j, motor_inertia=j.motor_inertia.with_nominal(pick(j.motor_inertia.box.lo,
                                                                           j.motor_inertia.box.hi)),
                       friction=j.friction.with_nominal(pick(j.friction.box.lo, j.friction.box.hi)))

    return map_nominals(library, body, joint)


def test_module_level_draws_contained(case):
    """Module parameters drawn in their boxes, merged into links by build_model (eq. 5 in point
    arithmetic): the bounds contain w_ID of the resulting robot at every state."""
    rng = np.random.default_rng(3)
    data = case.pm.createData()
    drawn = []
    for k in range(MODULE_DRAWS):
        true = build_model(case.assembly, _module_draw(case.library, rng, corner=k % 2 == 0))
        pm = pinocchio_model(case.model, inertial=true.inertial.nominal, armature=true.armature.nominal)
        drawn.append((pm, pm.createData(), [g.params.nominal for g in true.friction]))
    assert not np.allclose(true.inertial.nominal, case.model.inertial.nominal)
    for q, qd, y in case.states:
        tau0 = case.tau(case.pm, data, q, qd, y)
        w = np.array([case.tau(pm, dt, q, qd, y, fr) for pm, dt, fr in drawn])
        w -= tau0 + draw_disturbance(rng, case.d_max, MODULE_DRAWS)
        assert_contained(case, (q, qd, y), w, tau0, "module-level draws")


# ---------------------------------------------------------------------------------------------
# Tightness: the exact hull is attained
# ---------------------------------------------------------------------------------------------
def _vertex(lo, hi, positive):
    return np.where(positive, hi, lo)


@pytest.mark.parametrize("name", ASSEMBLIES)
def test_exact_hull_attained_by_box_vertex(name):
    """upper_i of ExactHull is w_ID_i of the vertex pi_mid + sign(Y_i)·pi_rad (armature, friction and
    disturbance at their matching extremes), computed by rnea of that vertex model; lower_i of the
    opposite vertex. The Panda's sigmoid friction has no vertex form, so its box is zero-width here."""
    assembly = load_assembly(name)
    model = build_model(assembly, _library(assembly, {"friction": 0.0} if name == "panda" else None))
    d_max = np.linspace(0.1, 0.3, model.dof)
    bound = ExactHull(model, d_max)
    pm = pinocchio_model(model)
    data = pm.createData()
    box, arm = model.inertial.box, model.armature.box
    for q, qd, y in random_states(model, np.random.default_rng(4), 6):
        lower, upper = bound.phi(q, qd, y)
        tau0 = pin.rnea(pm, data, q, qd, y) + friction_torque(model, qd)
        Y = pin.computeJointTorqueRegressor(pm, data, q, qd, y).reshape(model.dof, model.dof, 10)
        for i in range(model.dof):
            for side, expected in ((1.0, upper[i]), (-1.0, lower[i])):
                up = side * Y[i] >= 0
                vertex = pin.rnea(pinocchio_model(model, inertial=off_rounding(model, _vertex(box.lo, box.hi, up)),
                                                  armature=_vertex(arm.lo, arm.hi, side * y >= 0)),
                                  pm.createData(), q, qd, y)
                friction = [_vertex(g.params.box.lo, g.params.box.hi,
                                    side * np.stack([qd[g.joints], np.sign(qd[g.joints])], axis=1) >= 0)
                            if g.kind == "viscous_coulomb" else g.params.nominal for g in model.friction]
                w = vertex[i] + friction_torque(model, qd, friction)[i] - tau0[i] + side * d_max[i]
                # up to the a-priori rounding term of the floating-point regressor, outward
                slack = bound.regressor_error(qd, y) * np.maximum(np.abs(box.lo), np.abs(box.hi)).sum()
                assert expected == pytest.approx(w, rel=1e-9, abs=1e-9 + slack), (name, i, side)
                assert side * (expected - w) >= -1e-9


# ---------------------------------------------------------------------------------------------
# Outward rounding: the floating-point bounds enclose the exact real ones
# ---------------------------------------------------------------------------------------------
def _fractions(a):
    return np.vectorize(Fraction, otypes=[object])(np.asarray(a, dtype=float))


def test_exact_hull_rounding_is_outward():
    """paper-5: the float bounds of ExactHull enclose the exact hull over the box computed in
    rational arithmetic (kinematics, i.e. pinocchio's regressor, taken as exact)."""
    case = Case("paper-5")
    model = case.model
    vc = model.friction[0]
    assert vc.kind == "viscous_coulomb" and list(vc.joints) == list(range(model.dof))
    box = [np.concatenate([model.inertial.box.lo.ravel(), model.armature.box.lo, vc.params.box.lo[:, 0],
                           vc.params.box.lo[:, 1]]),
           np.concatenate([model.inertial.box.hi.ravel(), model.armature.box.hi, vc.params.box.hi[:, 0],
                           vc.params.box.hi[:, 1]])]
    nominal = _fractions(np.concatenate([model.inertial.nominal.ravel(), model.armature.nominal,
                                         vc.params.nominal[:, 0], vc.params.nominal[:, 1]]))
    lo, hi = _fractions(box[0]), _fractions(box[1])
    d = _fractions(case.d_max)
    data = case.pm.createData()
    for q, qd, y in case.states:
        lower, upper = case.bounds["exact"].phi(q, qd, y)
        Y = pin.computeJointTorqueRegressor(case.pm, data, q, qd, y)
        W = _fractions(np.hstack([Y, np.diag(y), np.diag(qd), np.diag(np.sign(qd))]))
        low = np.minimum(W * lo, W * hi).sum(axis=1) - W @ nominal - d
        high = np.maximum(W * lo, W * hi).sum(axis=1) - W @ nominal + d
        assert all(Fraction(a) <= b for a, b in zip(lower, low)), q
        assert all(Fraction(a) >= b for a, b in zip(upper, high)), q


def _sigma(x: Fraction) -> decimal.Decimal:
    with decimal.localcontext() as ctx:
        ctx.prec = 60
        return 1 / (1 + (-decimal.Decimal(x.numerator) / decimal.Decimal(x.denominator)).exp())


def test_sigmoid_rounding_is_outward():
    """Panda, only the friction uncertain: the float bounds enclose the exact (60-digit) interval
    evaluation [p1]·(sigma([p2]·([p3] + qd)) - [sigma(p2 p3)]) - f(p_0)."""
    panda = build_model(load_assembly("panda"), _library(load_assembly("panda")))
    model = replace(panda, inertial=Uncertain.exact(panda.inertial.nominal),
                    armature=Uncertain.exact(panda.armature.nominal))
    bound = ExactHull(model)
    box, p0 = model.friction[0].params.box, model.friction[0].params.nominal
    rng = np.random.default_rng(7)
    with decimal.localcontext() as ctx:
        ctx.prec = 60
        D = decimal.Decimal
        for _ in range(30):
            qd = rng.uniform(-1, 1, 7) * model.limits.velocity * rng.choice([1e-3, 1.0, 3.0])
            lower, upper = bound.phi(np.zeros(7), qd, np.zeros(7))
            for i in range(7):
                (p1l, p2l, p3l), (p1h, p2h, p3h) = _fractions(box.lo[i]), _fractions(box.hi[i])
                v = Fraction(qd[i])
                s1 = (_sigma(min(p2l * (p3l + v), p2h * (p3l + v))), _sigma(max(p2l * (p3h + v), p2h * (p3h + v))))
                s0 = (_sigma(min(p2l * p3l, p2l * p3h, p2h * p3l, p2h * p3h)),
                      _sigma(max(p2l * p3l, p2l * p3h, p2h * p3l, p2h * p3h)))
                diff = (s1[0] - s0[1], s1[1] - s0[0])
                f = [D(p1.numerator) / D(p1.denominator) * x for p1 in (p1l, p1h) for x in diff]
                n1, n2, n3 = _fractions(p0[i])
                f0 = D(n1.numerator) / D(n1.denominator) * (_sigma(n2 * (n3 + v)) - _sigma(n2 * n3))
                assert D(lower[i]) <= min(f) - f0 and D(upper[i]) >= max(f) - f0, (qd[i], i)


# ---------------------------------------------------------------------------------------------
# Zero-width boxes, the sigmoid friction enclosure, bad input
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper-1", "paper-5", "panda"])
@pytest.mark.parametrize("method", sorted(BOUND_METHODS))
def test_zero_width_box_gives_disturbance_bound(name, method):
    assembly = load_assembly(name)
    lib = _library(assembly)
    exact = make_library(lib.name, list(lib.modules.values()), UncertaintySpec(), lib.gravity)
    model = build_model(assembly, exact)
    for disturbance in (0.0, 0.7, np.linspace(0.0, 1.0, model.dof)):
        bound = make_bound(model, method, disturbance)
        expected = np.broadcast_to(disturbance, (model.dof,))
        for q, qd, y in random_states(model, np.random.default_rng(5), 5):
            # the exact hull adds the a-priori rounding of Pinocchio's regressor (< 1e-9 N m here)
            tol = 1e-12 + (1e4 * bound.regressor_error(qd, y) if method == "exact" else 0.0)
            assert np.all(bound.rho(q, qd, y) >= expected) and np.all(bound.rho(q, qd, y) <= expected + tol)
            lower, upper = bound.phi(q, qd, y)
            assert np.all(lower <= -expected) and np.all(upper >= expected)


def test_sigmoid_friction_enclosure():
    """Panda with only the friction uncertain: ExactHull's [Phi_ID] is the interval evaluation of the
    sigmoid friction minus the nominal (as shared.model.robot.friction_enclosure computes it) and holds
    the friction of every parameter on a grid over the box, vertices included, at speeds from rest
    to far beyond the limits (where exp would overflow)."""
    panda = build_model(load_assembly("panda"), _library(load_assembly("panda")))
    model = replace(panda, inertial=Uncertain.exact(panda.inertial.nominal),
                    armature=Uncertain.exact(panda.armature.nominal))
    bound = ExactHull(model)
    group = model.friction[0]
    t = np.linspace(0.0, 1.0, 7)
    grid = np.stack(np.meshgrid(t, t, t, indexing="ij"), axis=-1).reshape(-1, 1, 3)
    params = group.params.box.lo + grid * (group.params.box.hi - group.params.box.lo)
    rng = np.random.default_rng(6)
    q, y = np.zeros(7), np.zeros(7)
    for speed in (0.0, 1e-3, 0.02, 0.3, 1.0, 2.6, 50.0, 1e3, 1e5):
        qd = speed * rng.choice([-1.0, 1.0], 7)
        lower, upper = bound.phi(q, qd, y)
        with np.errstate(over="ignore"):  # exp(-x) of the library's point and interval models
            nominal = friction_torque(model, qd)
            w = FRICTION_MODELS["sigmoid"].evaluate(params, qd) - nominal
            interval = friction_enclosure(model, qd)
        assert np.all(w >= lower) and np.all(w <= upper), speed
        # the linear bound (mean value, sigma' <= 1/4) is wider than the interval evaluation by at
        # most its |qd| and constant terms (see bounds._SigmoidMismatch)
        box, p0 = group.params.box, group.params.nominal
        r = np.maximum(box.hi - p0, p0 - box.lo)
        m = np.maximum(np.abs(box.lo), np.abs(box.hi))
        extra = (r[:, 0] + p0[:, 0]) * (r[:, 1] * np.abs(qd) / 4 + (r[:, 1] * m[:, 2] + m[:, 1] * r[:, 2]) / 2)
        slack = bound.regressor_error(qd, y) * np.abs(model.inertial.nominal).sum()  # grows with |qd|^2
        assert np.all(upper - lower <= (interval.hi - interval.lo) + 2 * (r[:, 0] + extra + slack) + 1e-9 * (1 + speed))


def test_unknown_method_is_an_input_error():
    model = build_model(load_assembly("paper-1"), _library(load_assembly("paper-1")))
    assert isinstance(make_bound(model), ExactHull)
    assert isinstance(make_bound(model, "ianea"), IANEA)
    with pytest.raises(InputError, match="bounds method.*'newton'"):
        make_bound(model, "newton")


@pytest.mark.parametrize("disturbance", [-0.1, np.nan, [0.1, 0.2], "big"])
def test_bad_disturbance_is_an_input_error(disturbance):
    model = build_model(load_assembly("paper-1"), _library(load_assembly("paper-1")))
    with pytest.raises(InputError, match="bounds disturbance"):
        make_bound(model, "exact", disturbance)


@pytest.mark.parametrize("method", sorted(BOUND_METHODS))
def test_bad_state_is_an_input_error(method):
    model = build_model(load_assembly("paper-1"), _library(load_assembly("paper-1")))
    bound = make_bound(model, method)
    with pytest.raises(InputError, match="bounds state.*shape"):
        bound.phi(np.zeros(3), np.zeros(4), np.zeros(4))
    with pytest.raises(InputError, match="bounds state.*finite"):
        bound.rho(np.zeros(4), np.array([0.0, np.nan, 0.0, 0.0]), np.zeros(4))
