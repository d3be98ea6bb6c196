"""Automatic gains (paper Sec. III.B) and the sampling-rate caps (end of III.C).

Expected values come from independent computations: pin.crba with numpy's general eigenvalue
solver, a brute-force grid over the configuration space, scipy's Lyapunov solver on the full 3n
system, closed-form polynomials and a brute-force scan of the closed-loop poles.
"""
import itertools
import math
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

from shared.control.gains import (INERTIA_FLOOR, automatic_gains, inertia_eigenvalue_samples, lyapunov_unit,
                                  pole_placement, robust_gain_cap, sampling_cap)
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.library import Uncertain
from shared.model.robot import build_model

SIGMA_U_MIN, SIGMA_U, SIGMA_QD, ETA = 2.4, 2.8, 0.03, 1.1


@pytest.fixture(scope="module")
def paper1():
    return build_model(load_assembly("paper-1"))


@pytest.fixture(scope="module")
def paper5():
    return build_model(load_assembly("paper-5"))


def gains_of(model, rate_hz=500.0, integral=True, samples=1000, seed=0, q_weight=(1.0, 1.0, 1.0), q_scale=1.0):
    """Gains with Q at unit scale by default, so that P_unit is the plain Lyapunov solution."""
    return automatic_gains(model, rate_hz=rate_hz, sigma_u_min=SIGMA_U_MIN, sigma_u_max=SIGMA_U, sigma_qd=SIGMA_QD,
                           eta=ETA, samples=samples, seed=seed, kappa_init=40.0, integral=integral,
                           q_weight=q_weight, q_scale=q_scale)


def test_lambda_max_matches_an_independent_sampler(paper5):
    # the same seeded configurations, M from pin.crba mirrored by hand, numpy's general eig solver
    lo, hi = paper5.limits.position_lower, paper5.limits.position_upper
    qs = np.random.default_rng(3).uniform(lo, hi, (300, paper5.dof))
    pm = pinocchio_model(paper5)
    data = pm.createData()
    expected = []
    for q in qs:
        M = np.array(pin.crba(pm, data, q))
        M = np.triu(M) + np.triu(M, 1).T
        expected.append(np.linalg.eigvals(M).real.max())
    np.testing.assert_allclose(inertia_eigenvalue_samples(paper5, 300, 3), expected, rtol=1e-10)


def test_kd_of_eq24_matches_a_brute_force_grid(paper1):
    # M(q) does not depend on the first joint: a 15^3 grid over joints 2-4 gives lambda_M,max
    pm = pinocchio_model(paper1)
    data = pm.createData()
    lo, hi = paper1.limits.position_lower, paper1.limits.position_upper
    axes = [np.linspace(lo[i], hi[i], 15) for i in range(1, paper1.dof)]
    grid_max = 0.0
    for point in itertools.product(*axes):
        M = np.array(pin.crba(pm, data, np.concatenate([[0.0], point])))
        grid_max = max(grid_max, np.linalg.eigvalsh(np.triu(M) + np.triu(M, 1).T)[-1])
    g = gains_of(paper1)
    assert g.lambda_m_max == pytest.approx(grid_max, rel=0.02)
    assert g.kd[0] == pytest.approx(SIGMA_U / (SIGMA_QD * ETA * grid_max), rel=0.02)
    np.testing.assert_array_equal(g.kd, np.full(paper1.dof, g.kd[0]))


def test_monte_carlo_maximum_is_monotone_in_the_sample_count(paper5):
    g = gains_of(paper5)
    assert g.mc_curve.shape == (1000,)
    assert np.all(np.diff(g.mc_curve) >= 0.0)
    assert g.mc_curve[-1] == g.lambda_m_max
    # fewer samples of the same seed: the maximum over a prefix, never above the longer run's
    for count in (10, 100, 500):
        short = inertia_eigenvalue_samples(paper5, count, 0).max()
        assert short == pytest.approx(g.mc_curve[count - 1], rel=1e-12)
        assert short <= g.lambda_m_max


@pytest.mark.parametrize("integral", [True, False])
def test_gains_put_every_closed_loop_pole_at_minus_omega(paper5, integral):
    g = gains_of(paper5, integral=integral)
    char = [1.0, g.kd[0], g.kp[0], g.ki[0]] if integral else [1.0, g.kd[0], g.kp[0]]
    roots = np.roots(char)
    assert len(roots) == (3 if integral else 2)
    # a numerically computed multiple root is accurate to about eps^(1/m)
    np.testing.assert_allclose(roots, -g.omega, atol=1e-4 * g.omega)
    if not integral:
        assert g.ki[0] == 0.0 and g.p_unit.shape == (2, 2)


def test_sampling_rate_caps_the_poles(paper5):
    slow = gains_of(paper5, rate_hz=20.0)
    omega_max = 2.0 * math.pi * 20.0 / 30.0
    assert sampling_cap(20.0) == pytest.approx(omega_max)
    fast = gains_of(paper5)
    assert omega_max < fast.omega  # eq. 24 asks for more than 20 Hz allows
    assert slow.omega == pytest.approx(omega_max)
    assert slow.kd[0] == pytest.approx(3 * omega_max) and slow.ki[0] == pytest.approx(omega_max ** 3)
    assert slow.kappa_max == pytest.approx(0.0, abs=1e-9)  # no room left for the robust term


def test_lyapunov_solution_of_the_full_system(paper5):
    g = gains_of(paper5, q_weight=(0.5, 1.0, 2.0))
    n = paper5.dof
    P_unit = g.p_unit
    assert np.allclose(P_unit, P_unit.T)
    assert np.linalg.eigvalsh(P_unit).min() > 0
    # eq. 15 with K = k I on the 3n state (int e, e, de); eq. 16 with Q = diag(q_weight scaled to
    # (w^2 int e, w e, de)) x diag(M0(q))
    pm = pinocchio_model(paper5)
    D = np.diag(np.diag(np.array(pin.crba(pm, pm.createData(), np.array([0.2, -0.5, 1.0, 0.3, -0.7, 0.4])))))
    I, Z = np.eye(n), np.zeros((n, n))
    A = np.block([[Z, I, Z], [Z, Z, I], [-g.ki[0] * I, -g.kp[0] * I, -g.kd[0] * I]])
    w = g.omega
    Q = np.kron(np.diag([0.5 * w ** 4, w ** 2, 2.0]), D)
    P = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
    np.testing.assert_allclose(np.kron(P_unit, D), P, rtol=1e-8, atol=1e-12 * np.abs(P).max())
    np.testing.assert_allclose(A.T @ P + P @ A, -Q, atol=1e-9 * np.abs(Q).max())
    assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0


@pytest.mark.parametrize("integral", [True, False])
def test_kappa_max_is_where_the_fastest_pole_reaches_the_cap(paper5, integral):
    g = gains_of(paper5, integral=integral)
    char = np.array([1.0, g.kd[0], g.kp[0], g.ki[0]] if integral else [1.0, g.kd[0], g.kp[0]])
    zpoly = np.concatenate([[0.0], g.p_unit[-1][::-1]])  # kappa (p33 s^2 + p32 s + p31) (PD: p22 s + p21)

    def fastest(kappa):
        return np.abs(np.roots(char + kappa * zpoly)).max()

    cap = g.kappa_max_decoupled  # III.C's per-joint loop; the coupled cap divides it by mu (test_coupled_loop)
    kappas = np.linspace(0.0, 2.0 * cap, 2001)
    inside = np.array([fastest(k) <= g.omega_max * (1 + 1e-9) for k in kappas])
    largest = kappas[inside].max()
    step = kappas[1] - kappas[0]
    assert abs(largest - cap) <= step
    assert inside[kappas <= cap].all()  # no earlier crossing: the cap is the first one
    assert np.all(np.roots(char + cap * zpoly).real < 0)
    assert robust_gain_cap(g.p_unit, g.kp[0], g.ki[0], g.kd[0], g.omega_max) == cap
    assert g.kappa_max == cap / g.coupling and g.coupling > 1.0
    assert g.kappa_init == 40.0 < g.kappa_max


def test_pole_placement_and_lyapunov_closed_forms():
    kp, ki, kd, omega = pole_placement(30.0, 100.0, integral=True)
    assert (kp, ki, kd, omega) == pytest.approx((300.0, 1000.0, 30.0, 10.0))
    kp, ki, kd, omega = pole_placement(30.0, 100.0, integral=False)
    assert (kp, ki, kd, omega) == pytest.approx((225.0, 0.0, 30.0, 15.0))
    # PD, Q = I: P of [[0, 1], [-kp, -kd]] in closed form
    P = lyapunov_unit(kp, 0.0, kd, (1.0, 1.0), integral=False)
    p22 = (1.0 + 1.0 / kp) / (2.0 * kd)
    p12 = 1.0 / (2.0 * kp)
    p11 = (kd ** 2 + kp + kp ** 2) / (2.0 * kp * kd)
    np.testing.assert_allclose(P, [[p11, p12], [p12, p22]], rtol=1e-10)


@pytest.mark.parametrize("integral", [True, False])
def test_robust_term_dynamics_sit_near_the_designed_poles(paper5, integral):
    # the roots of z_i = 0 (p33 s^2 + p32 s + p31, PD p22 s + p21) with the default weights
    # PD by hand: Q = diag(w^2, 1) gives p21 = 1/2, p22 = 1/(2w), the root -w; PID: near w
    g = gains_of(paper5, integral=integral)
    roots = np.roots(g.p_unit[-1][::-1])
    assert np.all(roots.real < 0)
    if integral:
        assert np.all((0.9 * g.omega < np.abs(roots)) & (np.abs(roots) < 1.2 * g.omega))
    else:
        np.testing.assert_allclose(g.p_unit[-1], [0.5, 0.5 / g.omega], rtol=1e-10)
        np.testing.assert_allclose(roots, [-g.omega], rtol=1e-10)


def test_automatic_integral_limit_lets_the_integral_action_just_reach_the_torque_limit(paper5):
    g = gains_of(paper5, samples=300, seed=3)
    lo, hi = paper5.limits.position_lower, paper5.limits.position_upper
    pm = pinocchio_model(paper5)
    data = pm.createData()
    diagonal_min = np.min([np.diag(np.array(pin.crba(pm, data, q)))
                           for q in np.random.default_rng(3).uniform(lo, hi, (300, paper5.dof))], axis=0)
    np.testing.assert_allclose(g.ki[0] * diagonal_min * g.integral_limit, paper5.limits.torque, rtol=1e-10)
    explicit = automatic_gains(paper5, rate_hz=500.0, sigma_u_min=SIGMA_U_MIN, sigma_u_max=SIGMA_U,
                               sigma_qd=SIGMA_QD, eta=ETA, samples=10, seed=0, kappa_init=40.0, integral=True,
                               integral_limit=0.2)
    np.testing.assert_array_equal(explicit.integral_limit, np.full(paper5.dof, 0.2))
    np.testing.assert_array_equal(gains_of(paper5, integral=False, samples=10).integral_limit, np.zeros(paper5.dof))


def test_q_scale_is_linear_and_the_automatic_scale_matches_the_noise_band(paper5):
    unit = gains_of(paper5, samples=300)
    doubled = gains_of(paper5, samples=300, q_scale=2.0)
    np.testing.assert_allclose(doubled.p_unit, 2.0 * unit.p_unit, rtol=1e-12)  # eq. 16 is linear in Q
    auto = gains_of(paper5, samples=300, q_scale=None)
    # independent: max M0_ii over the same seeded configurations, by pin.crba
    pm = pinocchio_model(paper5)
    data = pm.createData()
    qs = np.random.default_rng(0).uniform(paper5.limits.position_lower, paper5.limits.position_upper, (300, paper5.dof))
    m = np.min([np.diag(np.array(pin.crba(pm, data, q))) for q in qs], axis=0)  # min_q M0_ii per joint
    np.testing.assert_allclose(auto.q_diag, m, rtol=1e-12)  # the constant weights of Q (and P)
    # kappa_init times the velocity-noise gain of u_r = kappa m_i (... + p33 de) on the joint of
    # largest m_i: half the band's lower edge
    noise = auto.kappa_init * m.max() * auto.p_unit[-1, -1] * SIGMA_QD
    assert noise == pytest.approx(SIGMA_U_MIN / 2, rel=1e-9)


def test_p_is_one_matrix_at_every_q_and_keeps_the_robust_poles_within_the_cap(paper5):
    """eqs. 16-17 with Q_i = m_i Q_unit: P = blockdiag(m_i P_unit) solves the full Lyapunov equation
    and does not depend on q; at any sampled q the decoupled robust loop at kappa_max, with gain
    kappa m_i / M0_ii(q) <= kappa, keeps every pole within |s| <= omega_max."""
    g = gains_of(paper5, samples=300)
    n = paper5.dof
    P = np.kron(g.p_unit, np.diag(g.q_diag))  # state (int e, e, de), each n joints
    A = np.block([[np.zeros((n, n)), np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), np.zeros((n, n)), np.eye(n)],
                  [-g.ki[0] * np.eye(n), -g.kp[0] * np.eye(n), -g.kd[0] * np.eye(n)]])
    Q = -(A.T @ P + P @ A)
    assert np.allclose(Q, np.diag(np.diag(Q)), atol=1e-9) and np.all(np.diag(Q) > 0)  # diagonal, positive
    pm = pinocchio_model(paper5)
    data = pm.createData()
    for q in np.random.default_rng(0).uniform(paper5.limits.position_lower, paper5.limits.position_upper, (50, n)):
        ratio = g.q_diag / np.diag(np.array(pin.crba(pm, data, q)))
        assert np.all(ratio <= 1.0 + 1e-12)
        for r in ratio:  # char(s) + kappa_max r (p33 s^2 + p32 s + p31) = 0
            roots = np.roots(np.polyadd([1.0, g.kd[0], g.kp[0], g.ki[0]], g.kappa_max * r * g.p_unit[-1, ::-1]))
            assert np.abs(roots).max() <= g.omega_max * (1 + 1e-9)


def test_integral_limit_and_q_weights_stay_finite_for_a_massless_link(paper5):
    """A link with no mass and no armature: M0_ii can be 0 at some q; the floor keeps the integral
    clamp finite and P positive definite."""
    massless = replace(paper5, armature=Uncertain.exact(np.zeros(paper5.dof)),
                       inertial=Uncertain.exact(np.where(np.arange(paper5.dof)[:, None] == paper5.dof - 1, 0.0,
                                                         paper5.inertial.nominal)))
    g = gains_of(massless, samples=50)
    assert np.all(np.isfinite(g.integral_limit)) and np.all(g.q_diag > 0)
    assert g.q_diag[-1] == pytest.approx(INERTIA_FLOOR * g.lambda_m_max)
