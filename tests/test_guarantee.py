"""The guarantee as deployed (issue #13): every term the proof of eqs. 17-27 needs is enclosed or
checked: the rounding of Pinocchio's regressor, the friction mismatch under velocity noise (with
Coulomb reversals), the kappa floor against the sampling cap, physical mass boxes, eq. 22's bound.

The regressor reference is an independent Newton-Euler regressor in 80-bit long double; the
friction references are the library's own point models at drawn parameters and velocities.
"""
import json
import warnings
from dataclasses import replace

import msgpack
import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

from shared.control.bounds import ExactHull, make_bound
from shared.control.controller import ControlSettings, _box_vertex, make_controller, make_deployment
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.library import FRICTION_MODELS, Uncertain, with_uncertainty
from shared.model.library_loader import load_library
from shared.model.robot import build_model, friction_torque
from shared.runtime.deployment import design_of
from shared.runtime.motion import SCENARIOS_ROOT
from shared.runtime.trajectory import Reference
from shared.wire.messages import Diagnostics, decode, encode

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
    # the friction part alone (rho_noise off); a friction-only model has no room for the robust term (flags on)
    settings = replace(ControlSettings(rate_hz=1000.0) if name == "panda" else ControlSettings(), rho_noise=False,
                       allow_kappa_over_cap=True, allow_sampled_instability=True)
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
    """At 30 Hz eq. 24 asks for omega above 2 pi f_s / 30: kappa_max = 0; the sampled loop is then unstable at
    the floor's gains with the command one period late."""
    slow = ControlSettings(rate_hz=30.0, psd_cutoff_hz=3.0, tuner_window=16)
    with pytest.raises(InputError) as err:
        make_deployment(paper5, slow)
    assert err.value.where == "control.rate_hz"
    assert "above the sampling cap" in err.value.reason and "kappa_max = 0" in err.value.reason
    with pytest.raises(InputError) as err:
        make_deployment(paper5, replace(slow, allow_kappa_over_cap=True))
    assert err.value.where == "control.allow_sampled_instability" and "at delay 1" in err.value.reason
    dep = make_deployment(paper5, replace(slow, allow_kappa_over_cap=True, allow_sampled_instability=True))
    assert dep.gains.kappa_max == 0.0 and any("sampling cap" in w for w in dep.warnings)
    assert any("sampled loop" in w for w in dep.warnings) and not dep.guarantee["sampled"]["stable"]
    assert design_of(dep, "digest")["warnings"] == list(dep.warnings)


def test_floor_above_kappa_max_is_refused_or_warned(paper5):
    big = ControlSettings(disturbance_bound=300.0)  # 1 + ||rho|| > kappa_max everywhere
    with pytest.raises(InputError) as err:
        make_deployment(paper5, big)
    assert err.value.where == "control.allow_kappa_over_cap" and "floor of eq. 27 wins" in err.value.reason
    # the floor (up to ~790) then drives the sampled loop beyond its margin: refused on its own setting
    with pytest.raises(InputError) as err:
        make_deployment(paper5, replace(big, allow_kappa_over_cap=True))
    assert err.value.where == "control.allow_sampled_instability" and "gain margin" in err.value.reason
    dep = make_deployment(paper5, replace(big, allow_kappa_over_cap=True, allow_sampled_instability=True))
    assert len(dep.warnings) == 2 and "kappa_max" in dep.warnings[0] and "sampled loop" in dep.warnings[1]
    assert make_deployment(paper5).warnings == ()


def test_negative_lower_mass_is_refused():
    assembly = load_assembly("paper-5")
    library = load_library(assembly.library, assembly.source_dir)
    with pytest.raises(InputError) as err:
        with_uncertainty(library, {"modules": {"21": {"absolute": {"21_body_2.mass": [-1.0, 5.0]}}}})
    assert "21_body_2.mass" in err.value.where and "negative" in err.value.reason


def _full(g, n):
    """The full 3n P = blockdiag(m_i P_unit) in the order (int e, e, de) and its Q = -(A^T P + P A), eq. 16."""
    P = np.kron(g.p_unit, np.diag(g.q_diag))
    A = np.block([[np.zeros((n, n)), np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), np.zeros((n, n)), np.eye(n)],
                  [-g.ki[0] * np.eye(n), -g.kp[0] * np.eye(n), -g.kd[0] * np.eye(n)]])
    return P, -(A.T @ P + P @ A)


def test_paper_formula_eq22_is_kept_under_its_label_and_its_step_fails_on_the_null_space(paper5):
    """eq. 22's number is the paper's formula only: its step ||xi|| <= ||z|| / sigma_min(B^T P) fails for any xi
    in the null space of B^T P (n x 3n, rank n), where z = 0 and ||xi|| is as large as one likes."""
    dep = make_deployment(paper5)
    g, n = dep.gains, paper5.dof
    P, _ = _full(g, n)
    eig = np.linalg.eigvalsh(P)
    BtP = P[-n:]
    sigma = np.linalg.svd(BtP, compute_uv=False)
    expected = (1.1 * g.lambda_m_max) / (g.lambda_min_min / 1.1 * sigma.min()) * np.sqrt(eig[-1] / eig[0])
    assert dep.guarantee["paper_formula_eq22"] == pytest.approx(expected, rel=1e-9)
    null = scipy.linalg.null_space(BtP)
    assert null.shape[1] == 2 * n
    xi = 1e3 * null[:, 0]  # ||xi|| = 1000 with z = B^T P xi = 0
    z = BtP @ xi
    assert np.linalg.norm(z) <= 1e-9 * np.linalg.norm(xi)
    assert np.linalg.norm(xi) > np.linalg.norm(z) / sigma.min() + 999.0  # the step of eq. 22 fails
    # and the true dynamics move it: with u_r = kappa z = 0 there, V decreases only by xi^T Q xi, not by kappa
    _, Q = _full(g, n)
    assert xi @ Q @ xi > 0


def test_ultimate_bound_per_deployment_and_per_cycle_from_the_full_matrices(paper5):
    """The bound of docs/guarantee.md from the full 3n P and Q: sqrt(lambda_max(P) / lambda_min(P)) (c + sqrt(c^2 +
    lambda_min(Q) r)) / lambda_min(Q), r = (||rho|| + kappa nu)^2 / (2 kappa lambda_m)."""
    dep = make_deployment(paper5)
    s, g, n = dep.settings, dep.gains, paper5.dof
    P, Q = _full(g, n)
    eig_p, lam_q = np.linalg.eigvalsh(P), np.linalg.eigvalsh(Q)[0]
    k = s.velocity_noise_sigmas
    noise = np.concatenate([np.zeros(n), np.full(n, k * s.sigma_q), np.full(n, k * s.sigma_qd)])  # e, de measured
    nu = np.linalg.norm(np.abs(P[-n:]) @ noise)  # max ||B^T P n|| over the noise box: at a corner, signs aligned
    c = np.linalg.norm(P[:, :n] @ np.full(n, k * s.sigma_q))  # P E n_e: the integrator integrates the noisy e
    lam_m = dep.guarantee["lambda_m"]
    assert lam_m <= g.lambda_min_min / s.eta and lam_m <= dep.guarantee["lambda_min_box_vertices"]

    def bound(rho, kappa):
        r = (rho + kappa * nu) ** 2 / (2 * kappa * lam_m)
        return np.sqrt(eig_p[-1] / eig_p[0]) * (c + np.sqrt(c * c + lam_q * r)) / lam_q
    assert dep.ultimate.nu >= nu * (1 - 1e-12)  # per joint |p_e| n_e + |p_de| n_de: the same corner
    assert dep.ultimate.c >= c * (1 - 1e-12)
    for rho, kappa in [(10.0, 40.0), (55.0, 56.0), (0.0, 100.0)]:
        assert dep.ultimate(rho, kappa) == pytest.approx(bound(rho, kappa), rel=1e-9)
    gt = dep.guarantee
    floor, top = gt["kappa_floor_max"], max(g.kappa_max, gt["kappa_floor_max"])
    assert gt["xi_bound"] == pytest.approx(max(bound(gt["rho_max"], floor), bound(gt["rho_max"], top)), rel=1e-9)
    assert gt["xi_bound_noise_floor"] == pytest.approx(bound(0.0, top), rel=1e-9)
    kappas = np.linspace(floor, g.kappa_max, 400)
    best = kappas[np.argmin([bound(gt["rho_max"], kk) for kk in kappas])]
    assert abs(gt["kappa_best"] - best) <= kappas[1] - kappas[0]
    ctl = make_controller(dep)
    q = np.full(6, 0.2)
    d = ctl.step(q, np.full(6, 0.5), Reference(q + 0.01, np.full(6, 0.5), np.zeros(6))).diagnostics
    assert d.xi_bound == pytest.approx(bound(d.rho_norm, d.kappa_eff), rel=1e-9)


def test_xi_bound_is_void_with_a_flag_where_the_command_is_cut(paper5):
    ctl = make_controller(make_deployment(paper5))
    q = np.full(6, 0.2)
    d = ctl.step(q, np.zeros(6), Reference(q + 0.5, np.full(6, 3.0), np.zeros(6))).diagnostics  # far: saturates
    assert "saturated" in d.flags and "xi_bound_void" in d.flags and np.isnan(d.xi_bound)
    ctl = make_controller(make_deployment(paper5))
    d = ctl.step(q, np.zeros(6), Reference(q, np.zeros(6), np.zeros(6))).diagnostics
    assert not {"saturated", "rate_limited", "xi_bound_void"} & set(d.flags) and np.isfinite(d.xi_bound)


def test_diagnostics_xi_bound_is_optional_on_the_wire_and_void_is_left_out():
    d = Diagnostics(1.0, "a", "trajectory", 40.0, 40.0, 2.0, None, 0.01, 10.0, 20.0, 0, 5, {}, [], 1, [0.0], [0.0],
                    0, 12.5)
    assert decode(encode(d), Diagnostics).xi_bound == 12.5
    raw = msgpack.unpackb(encode(d))
    del raw["xi_bound"]
    assert np.isnan(decode(msgpack.packb(raw), Diagnostics).xi_bound)  # absent: void (a v1 reader takes 0.0)
    void = replace(d, xi_bound=float("nan"))
    assert "xi_bound" not in msgpack.unpackb(encode(void)) and np.isnan(decode(encode(void), Diagnostics).xi_bound)


# ---------------------------------------------------------------------------------------------
# The coupled, sampled, delayed loop, built here (scipy's matrix exponential), not by the design code
# ---------------------------------------------------------------------------------------------
def _scenario_settings(name):
    scenario = {"paper-5": "paper-assemblies", "panda": "panda"}[name]
    return ControlSettings(**json.loads((SCENARIOS_ROOT / f"{scenario}.json").read_text())["control"])


def _loops(dep, M0, kappa):
    """(continuous A_cl of (int e, e, de), sampled delay-1 loop of (int e_k-1, e_k, de_k, a_k-1)) of the nominal
    plant M0 qdd = u, u = M0 y + kappa diag(m) P_unit[-1] xi, the command held over T (zero-order hold)."""
    g, n, T = dep.gains, len(M0), 1.0 / dep.settings.rate_hz
    G = np.linalg.solve(M0, np.diag(g.q_diag))
    p = g.p_unit[-1]
    I, Z = np.eye(n), np.zeros((n, n))
    F = [g.ki[0] * I + kappa * p[0] * G, g.kp[0] * I + kappa * p[1] * G, g.kd[0] * I + kappa * p[2] * G]
    A_cl = np.block([[Z, I, Z], [Z, Z, I], [-F[0], -F[1], -F[2]]])
    # plant (e, de): e'' = -a, a held: exp([[A_p, B_p], [0, 0]] T) = [[Phi, Gamma], [0, I]]
    aug = np.zeros((3 * n, 3 * n))
    aug[:n, n:2 * n], aug[n:2 * n, 2 * n:] = I, -I
    E = scipy.linalg.expm(aug * T)
    Phi, Gamma = E[:2 * n, :2 * n], E[:2 * n, 2 * n:]
    # ie_k = ie_k-1 + T e_k; a_k = F0 ie_k + F1 e_k + F2 de_k, applied over the next period
    integrate = np.hstack([I, T * I, Z])
    feedback = np.hstack([F[0], F[0] * T + F[1], F[2]])
    S = np.zeros((4 * n, 4 * n))
    S[:n, :3 * n] = integrate
    S[n:3 * n, n:3 * n] = Phi
    S[n:3 * n, 3 * n:] = Gamma
    S[3 * n:, :3 * n] = feedback
    return A_cl, S


@pytest.mark.parametrize("name", ["paper-5", "panda"])
def test_coupled_pole_within_the_cap_and_sampled_delayed_loop_stable_up_to_kappa_max(name):
    """At 40 random states with the scenario's settings: the coupled loop's fastest pole is <= 1.05 omega_max at
    kappa_max, and the sampled loop with the command one period late is stable for every kappa up to kappa_max.
    At III.C's decoupled cap the Panda's coupled pole is far beyond omega_max: the check can fail."""
    model = _model(name)
    dep = make_deployment(model, _scenario_settings(name))
    g = dep.gains
    pm = pinocchio_model(model)
    data = pm.createData()
    qs = np.random.default_rng(24).uniform(model.limits.position_lower, model.limits.position_upper, (40, model.dof))
    kappas = np.linspace(1.0, g.kappa_max, 9)
    fastest_decoupled = 0.0
    for q in qs:
        M0 = np.array(pin.crba(pm, data, q))
        M0 = np.triu(M0) + np.triu(M0, 1).T
        A_cl, _ = _loops(dep, M0, g.kappa_max)
        assert np.abs(np.linalg.eigvals(A_cl)).max() <= 1.05 * g.omega_max
        for kappa in kappas:
            _, S = _loops(dep, M0, kappa)
            assert np.abs(np.linalg.eigvals(S)).max() < 1.0, (q, kappa)
        A_dec, _ = _loops(dep, M0, g.kappa_max_decoupled)
        fastest_decoupled = max(fastest_decoupled, np.abs(np.linalg.eigvals(A_dec)).max())
    if name == "panda":
        assert fastest_decoupled > 3.0 * g.omega_max


def _applied_nominal(dep, q, qd, y):
    """(tau_0 the robust controller applies, rho) at the measured state: the bound's regressor, the Coulomb
    smoothing correction and its residual (RobustController._nominal)."""
    tau0, rho = (a.copy() for a in dep.bound.nominal_and_rho(q, qd, y))
    if dep.friction.coulomb.any():
        corr, residual = dep.friction.correction(qd)
        tau0, rho = tau0 + corr, rho + residual
    return tau0, rho


@pytest.mark.parametrize("name", ["paper-5", "panda"])
def test_measurement_noise_within_k_sigma_is_enclosed_by_rho(name):
    """The true robot at a vertex of the box, at the true q, qd, with y from the true errors, against the nominal
    torque the controller applies from measurements k sigma off (signs drawn): the mismatch, y's noise included,
    leaves the noise-free rho on some states and stays within rho with the noise term on all of them."""
    model = _model(name)
    settings = _scenario_settings(name)
    dep, old = make_deployment(model, settings), make_deployment(model, replace(settings, rho_noise=False))
    g, k = dep.gains, settings.velocity_noise_sigmas
    lo, hi = model.limits.position_lower, model.limits.position_upper
    rng = np.random.default_rng(7)
    n, escapes = model.dof, 0
    for _ in range(60):
        inertial, armature = _box_vertex(model, rng)
        friction = [np.where(rng.random(gr.params.box.lo.shape) < 0.5, gr.params.box.lo, gr.params.box.hi)
                    for gr in model.friction]
        pm = pinocchio_model(model, inertial, armature)
        data = pm.createData()
        q_t = rng.uniform(lo, hi)
        qd_t = rng.uniform(-0.5, 0.5, n) * model.limits.velocity
        q_d, qd_d, qdd_d = q_t + rng.normal(0, 0.01, n), qd_t + rng.normal(0, 0.05, n), rng.normal(0, 1, n)
        ie = rng.normal(0, 1e-3, n)  # the controller's own integral of e
        q_m = q_t + k * settings.sigma_q * rng.choice([-1.0, 1.0], n)
        qd_m = qd_t + k * settings.sigma_qd * rng.choice([-1.0, 1.0], n)

        def y(q, qd):
            return qdd_d + g.kd * (qd_d - qd) + g.kp * (q_d - q) + g.ki * ie
        true = pin.rnea(pm, data, q_t, qd_t, y(q_t, qd_t)) + friction_torque(model, qd_t, friction)
        tau0, rho = _applied_nominal(dep, q_m, qd_m, y(q_m, qd_m))
        _, rho_old = _applied_nominal(old, q_m, qd_m, y(q_m, qd_m))
        w = np.abs(true - tau0)
        assert np.all(w <= rho), (name, w - rho)
        escapes += int(np.any(w > rho_old))
    assert escapes > 0
