"""The guarantee as deployed (issue #13): every term the proof of eqs. 17-27 needs is enclosed or
checked: the rounding of Pinocchio's regressor, the friction mismatch under velocity noise (with
Coulomb reversals), the kappa floor against the sampling cap, physical mass boxes, eq. 22's bound.

The regressor reference is an independent Newton-Euler regressor in 80-bit long double; the
friction references are the library's own point models at drawn parameters and velocities.
"""
import warnings
from dataclasses import replace

import msgpack
import numpy as np
import pinocchio as pin
import pytest

from shared.assembly import load_assembly
from shared.bounds import ExactHull, make_bound
from shared.control import ControlSettings, Reference, make_controller, make_deployment
from shared.deployment import design_of
from shared.dynamics import pinocchio_model
from shared.errors import InputError
from shared.library import FRICTION_MODELS, Uncertain, with_uncertainty
from shared.library_loader import load_library
from shared.messages import Diagnostics, decode, encode
from shared.model import build_model

LD = np.longdouble


def _model(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the IMPROV data's known triangle-inequality warning
        return build_model(load_assembly(name))


@pytest.fixture(scope="module")
def paper5():
    return _model("paper-5")


@pytest.fixture(scope="module")
def panda():
    return _model("panda")


# ---------------------------------------------------------------------------------------------
# The regressor's rounding: an a-priori bound against an 80-bit recomputation
# ---------------------------------------------------------------------------------------------
def _cross(a, b):
    return np.cross(a, b)


def regressor_long_double(pm, q, qd, y):
    """Y(q, qd, y) of Newton-Euler about each joint frame's origin, dynamic parameters (m, mc,
    I_O in pinocchio's order xx, xy, yy, xz, yz, zz), in long double from the same float inputs."""
    n = pm.nv
    z = np.array([0, 0, 1], dtype=LD)
    R, p = [], []
    for i in range(1, n + 1):
        X = pm.jointPlacements[i]
        c, s = np.cos(LD(q[i - 1])), np.sin(LD(q[i - 1]))
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=LD)
        R.append(X.rotation.astype(LD) @ Rz)
        p.append(X.translation.astype(LD))
    w, al, a = np.zeros(3, LD), np.zeros(3, LD), -pm.gravity.linear.astype(LD)
    wrenches = []
    for i in range(n):
        Rt = R[i].T
        a = Rt @ (a + _cross(al, p[i]) + _cross(w, _cross(w, p[i])))
        wp = Rt @ w
        w = wp + z * LD(qd[i])
        al = Rt @ al + z * LD(y[i]) + _cross(wp, z * LD(qd[i]))
        f, m = np.zeros((10, 3), LD), np.zeros((10, 3), LD)
        f[0] = a  # mass: f = m a_O
        for k in range(3):  # first moments h: f = al x h + w x (w x h), n = h x a_O
            h = np.zeros(3, LD)
            h[k] = 1
            f[1 + k] = _cross(al, h) + _cross(w, _cross(w, h))
            m[1 + k] = _cross(h, a)
        for k, (r, c) in enumerate([(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)]):  # n = I al + w x (I w)
            inertia = np.zeros((3, 3), LD)
            inertia[r, c] = inertia[c, r] = 1
            m[4 + k] = inertia @ al + _cross(w, inertia @ w)
        wrenches.append((f, m))
    Y = np.zeros((n, 10 * n), LD)
    for j in range(n):
        f, m = wrenches[j]
        for i in range(j, -1, -1):
            Y[i, 10 * j:10 * j + 10] = m[:, 2]
            if i > 0:  # to the parent frame
                f, m = f @ R[i].T, m @ R[i].T + _cross(p[i], f @ R[i].T)
    return Y


@pytest.mark.parametrize("name", ["paper-5", "panda"])
def test_regressor_rounding_bound_covers_pinocchio_against_80_bit(name):
    """|fl(Y) - Y| <= regressor_error(qd, y) entrywise, at random states and at the vertices of the
    velocity and acceleration ranges; the error is not zero, so a bound of 0 fails here (checked
    once by returning 0.0 from ExactHull.regressor_error)."""
    model = _model(name)
    bound = ExactHull(model)
    pm = pinocchio_model(model)
    data = pm.createData()
    rng = np.random.default_rng(3)
    vel, acc = model.limits.velocity, np.minimum(model.limits.acceleration, 50.0)
    worst, largest = 0.0, 0.0
    for k in range(40):
        q = rng.uniform(-np.pi, np.pi, model.dof)
        corner = k % 2 == 1  # a vertex of the (qd, y) box, scaled up to 3x the limits
        scale = rng.choice([1.0, 3.0])
        qd = scale * vel * (rng.choice([-1.0, 1.0], model.dof) if corner else rng.uniform(-1, 1, model.dof))
        y = scale * acc * (rng.choice([-1.0, 1.0], model.dof) if corner else rng.uniform(-1, 1, model.dof))
        Y = pin.computeJointTorqueRegressor(pm, data, q, qd, y).copy()
        exact = regressor_long_double(pm, q, qd, y)
        assert np.abs(Y - exact.astype(float)).max() <= 1e-9 * (1 + np.abs(Y).max())  # same convention
        err = float(np.abs(Y.astype(LD) - exact).max())
        assert err <= bound.regressor_error(qd, y), (name, k)
        worst = max(worst, err / bound.regressor_error(qd, y))
        largest = max(largest, err)
    assert largest > 0.0 and worst < 1.0


# ---------------------------------------------------------------------------------------------
# The friction mismatch under velocity noise, Coulomb reversals included
# ---------------------------------------------------------------------------------------------
def _friction_only(model):
    """The model with only the friction uncertain: [Phi_ID] is then the friction mismatch bound."""
    return replace(model, inertial=Uncertain.exact(model.inertial.nominal), armature=Uncertain.exact(model.armature.nominal))


@pytest.mark.parametrize("name", ["paper-5", "panda"])
def test_friction_mismatch_under_velocity_noise_is_enclosed(name):
    """For measured velocities at and around reversals and true velocities anywhere within +-4
    sigma_qd of them (the edges and the other side of zero included), and friction parameters at
    random points and vertices of the box, f(qd_true; p) minus what the controller applies
    (f0 smoothed at the measured qd) lies within rho = the bound at the measured qd plus the
    smoothing residual. Without the noise term (velocity_noise 0) it does not: checked below."""
    model = _friction_only(_model(name))
    settings = ControlSettings(rate_hz=1000.0) if name == "panda" else ControlSettings()
    delta = settings.velocity_noise_sigmas * settings.sigma_qd
    dep = make_deployment(model, settings)
    bound = dep.bound
    rng = np.random.default_rng(11)
    n = model.dof
    q, y = np.zeros(n), np.zeros(n)
    escapes_without_noise = 0
    no_noise = make_bound(model, "exact", 0.0, 0.0)
    for k in range(300):
        qd = rng.choice([0.0, 1e-4, 0.5, 1.0, -1.0]) * delta * rng.uniform(0, 1, n) * rng.choice([-1, 1], n)
        if k % 3 == 0:
            qd = rng.uniform(-2, 2, n) * delta
        qd_true = qd + delta * rng.choice([-1.0, 1.0, 0.999, rng.uniform(-1, 1)], n)
        f0, residual = dep.friction(qd)  # what the controller applies, and its smoothing residual
        rho = bound.rho(q, qd, y) + residual
        for group in model.friction:
            box = group.params.box
            u = rng.random((8,) + box.lo.shape)
            u[:4] = np.round(u[:4])  # vertices
            params = box.lo + u * (box.hi - box.lo)
            true = FRICTION_MODELS[group.kind].evaluate(params, qd_true[group.joints])
            w = np.abs(true - f0[group.joints])
            assert np.all(w <= rho[group.joints] + 1e-12), (name, k)
            escapes_without_noise += int(np.any(w > (no_noise.rho(q, qd, y) + residual)[group.joints] + 1e-12))
    assert escapes_without_noise > 0


def test_coulomb_reversal_term_is_two_fc_inside_the_band_and_zero_outside(paper5):
    """At |qd| = 0.11 rad/s a band of 0.12 contains a reversal, one of 0.10 does not: the bounds
    differ by 2 max f_c (the reversal) plus 0.02 max f_v (the wider viscous band)."""
    model = _friction_only(paper5)
    coulomb_max = paper5.friction[0].params.box.hi[:, 1]
    viscous_max = paper5.friction[0].params.box.hi[:, 0]
    state = (np.zeros(6), np.full(6, 0.11), np.zeros(6))
    inside = make_bound(model, "exact", 0.0, 0.12).rho(*state)
    outside = make_bound(model, "exact", 0.0, 0.10).rho(*state)
    np.testing.assert_allclose(inside - outside, 2 * coulomb_max + 0.02 * viscous_max, rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# kappa floor against the sampling cap, negative masses, eq. 22
# ---------------------------------------------------------------------------------------------
def test_design_without_room_for_the_robust_term_is_refused_or_warned(paper5):
    """At 30 Hz eq. 24 asks for omega above 2 pi f_s / 30: kappa_max = 0."""
    slow = ControlSettings(rate_hz=30.0, psd_cutoff_hz=3.0, tuner_window=16)
    with pytest.raises(InputError) as err:
        make_deployment(paper5, slow)
    assert err.value.where == "control.rate_hz"
    assert "above the sampling cap" in err.value.reason and "kappa_max = 0" in err.value.reason
    dep = make_deployment(paper5, replace(slow, allow_kappa_over_cap=True))
    assert dep.gains.kappa_max == 0.0 and any("sampling cap" in w for w in dep.warnings)
    assert design_of(dep, "digest")["warnings"] == list(dep.warnings)


def test_floor_above_kappa_max_is_refused_or_warned(paper5):
    big = ControlSettings(disturbance_bound=300.0)  # 1 + ||rho|| > kappa_max everywhere
    with pytest.raises(InputError) as err:
        make_deployment(paper5, big)
    assert err.value.where == "control.allow_kappa_over_cap" and "floor of eq. 27 wins" in err.value.reason
    dep = make_deployment(paper5, replace(big, allow_kappa_over_cap=True))
    assert len(dep.warnings) == 1 and "kappa_max" in dep.warnings[0]
    assert make_deployment(paper5).warnings == ()


def test_negative_lower_mass_is_refused():
    assembly = load_assembly("paper-5")
    library = load_library(assembly.library, assembly.source_dir)
    with pytest.raises(InputError) as err:
        with_uncertainty(library, {"modules": {"21": {"absolute": {"21_body_2.mass": [-1.0, 5.0]}}}})
    assert "21_body_2.mass" in err.value.where and "negative" in err.value.reason


def test_eq22_bound_per_deployment_and_per_cycle(paper5):
    dep = make_deployment(paper5)
    g = dep.gains
    # independent: the full 3n P, its eigenvalues and B^T P's singular values
    P = np.kron(g.p_unit, np.diag(g.q_diag))
    eig = np.linalg.eigvalsh(P)
    sigma = np.linalg.svd(P[-paper5.dof:], compute_uv=False)
    expected = (1.1 * g.lambda_m_max) / (g.lambda_min_min / 1.1 * sigma.min()) * np.sqrt(eig[-1] / eig[0])
    assert dep.xi_bound_factor == pytest.approx(expected, rel=1e-9)
    # eq. 19 with phi_P = 1: kappa_P = (kappa_eff - 1) / ||rho|| >= 1 by eq. 27, so C / kappa_P <= C
    assert dep.xi_bound == dep.xi_bound_factor > 0
    ctl = make_controller(dep)
    q = np.full(6, 0.2)
    d = ctl.step(q, np.full(6, 0.5), Reference(q + 0.01, np.full(6, 0.5), np.zeros(6))).diagnostics
    kappa_p = (d.kappa_eff - 1.0) / d.rho_norm
    assert kappa_p >= 1.0 and d.xi_bound == pytest.approx(dep.xi_bound_factor / kappa_p, rel=1e-12)


def test_diagnostics_xi_bound_is_optional_on_the_wire():
    d = Diagnostics(1.0, "a", "trajectory", 40.0, 40.0, 2.0, None, 0.01, 10.0, 20.0, 0, 5, {}, [], 1, [0.0], [0.0],
                    0, 12.5)
    assert decode(encode(d), Diagnostics).xi_bound == 12.5
    raw = msgpack.unpackb(encode(d))
    del raw["xi_bound"]
    assert decode(msgpack.packb(raw), Diagnostics).xi_bound == 0.0
