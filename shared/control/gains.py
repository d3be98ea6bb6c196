"""Automatic, conservative gains of the inverse-dynamics PID (or PD) controller (paper Sec. III.B)
and the sampling-rate caps on them and on the robust gain kappa_C (end of Sec. III.C).

Everything here runs once per deployment; nothing runs in the control cycle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from shared.core.errors import InputError
from shared.model.dynamics import mass_matrix, pinocchio_model
from shared.model.robot import RobotModel

# Sampling-rate rule of thumb (paper end of III.C, Astrom & Wittenmark ch. 3): closed-loop bandwidth
# at most f_s / 30.
BANDWIDTH_FRACTION = 30.0
# Floor on the diagonal weights of Q and on the M0_ii of the integral clamp, relative to lambda_M,max:
# a near-massless link (no armature) keeps a finite clamp and a positive definite P.
INERTIA_FLOOR = 1e-6


@dataclass(frozen=True, eq=False)
class Gains:
    """Decoupled scalar gains (the same on every joint), their design values and the caps."""

    kp: np.ndarray  # (n,)
    ki: np.ndarray  # (n,) zeros for the PD variant
    kd: np.ndarray  # (n,)
    omega: float  # rad/s, the coincident closed-loop pole -omega of the error dynamics
    omega_max: float  # rad/s, the sampling-rate cap on every closed-loop pole magnitude
    lambda_m_max: float  # max over the Monte Carlo of lambda_max(M0(q)), armature included
    kappa_init: float
    kappa_max: float
    p_unit: np.ndarray  # (3, 3) PID / (2, 2) PD: A1^T P + P A1 = -q_scale Q_unit (scaled_weights), per joint
    mc_curve: np.ndarray  # (samples,) running max of lambda_max(M0(q)) (paper Fig. 3)
    integral_limit: np.ndarray  # (n,) rad s, anti-windup clamp on |int e_i| (0 for PD)
    q_diag: np.ndarray  # (n,) constant weights m_i of Q (and P): min over the Monte Carlo of M0_ii(q), floored
    lambda_min_min: float  # min over the Monte Carlo of lambda_min(M0(q)), armature included
    omega_requested: float  # rad/s, the pole eq. 24 asks for (above omega_max: capped, kappa_max = 0)
    # eta max over the Monte Carlo of lambda_max(diag(m)^1/2 M0(q)^-1 diag(m)^1/2): the robust term's loop
    # gain kappa M0^-1 diag(m) is at most kappa mu in every mode (coupled_gain)
    coupling: float = 1.0
    coupling_min: float = 1.0  # min over the Monte Carlo of lambda_min(diag(m)^1/2 M0(q)^-1 diag(m)^1/2)
    kappa_max_decoupled: float = 0.0  # III.C's per-joint cap (robust_gain_cap), reported beside kappa_max
    inertia_row_sum: np.ndarray | None = None  # (n,) max over the Monte Carlo of sum_j |M0_ij(q)|

    @property
    def integral(self) -> bool:
        return self.p_unit.shape[0] == 3

    def paper_bound_factor(self, eta: float) -> float:
        """C of the paper's formula, eq. 22 (||xi|| <= C / kappa_P), for P = blockdiag(m_i P_unit), lambda_M =
        eta lambda_M,max and lambda_m = lambda_min_min / eta. Not a bound: its step ||xi|| <= ||z|| /
        sigma_min(B^T P) fails on the null space of B^T P (docs/guarantee.md); ``ultimate_bound`` is one."""
        # eq. 22: lambda_M / (kappa_P lambda_m sigma_min(B^T P)) sqrt(lambda_max(P) / lambda_min(P))
        eig = np.linalg.eigvalsh(self.p_unit)
        m = self.q_diag
        sigma_min = float(m.min() * np.linalg.norm(self.p_unit[-1]))  # B^T P = blockdiag(m_i P_unit[-1])
        cond = float(m.max() * eig[-1] / (m.min() * eig[0]))
        return eta * eta * self.lambda_m_max / (self.lambda_min_min * sigma_min) * math.sqrt(cond)


def sample_configurations(model: RobotModel, samples: int, seed: int) -> np.ndarray:
    """(samples, n) joint positions uniform in [position_lower, position_upper] ([-pi, pi] where a
    limit is not finite)."""
    # III.B: random joint vectors for the Monte Carlo over M0(q)
    lo = np.where(np.isfinite(model.limits.position_lower), model.limits.position_lower, -math.pi)
    hi = np.where(np.isfinite(model.limits.position_upper), model.limits.position_upper, math.pi)
    return np.random.default_rng(seed).uniform(lo, hi, (samples, model.dof))


def mass_matrix_samples(model: RobotModel, samples: int = 1000, seed: int = 0) -> np.ndarray:
    """(samples, n, n) M0(q), armature included, at seeded random configurations."""
    # III.B: M0(q) over the Monte Carlo configurations
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise InputError("control.mc_samples", f"must be a positive integer, got {samples!r}")
    pm = pinocchio_model(model)
    data = pm.createData()
    qs = sample_configurations(model, samples, seed)
    masses = np.empty((samples, model.dof, model.dof))
    for k in range(samples):
        masses[k] = mass_matrix(pm, data, qs[k])
    return masses


def inertia_eigenvalue_samples(model: RobotModel, samples: int = 1000, seed: int = 0) -> np.ndarray:
    """lambda_max(M0(q)) at ``samples`` seeded random configurations (the Monte Carlo of III.B)."""
    # eq. 23: lambda_m |x|^2 <= x^T M0 x <= lambda_M |x|^2, worst case over q by Monte Carlo
    return np.linalg.eigvalsh(mass_matrix_samples(model, samples, seed))[:, -1]


def sampling_cap(rate_hz: float) -> float:
    """Largest allowed closed-loop pole magnitude, rad/s."""
    # end of III.C: bandwidth <= f_s/30. Interpretation: the natural frequency omega (magnitude of
    # every closed-loop pole) is at most 2*pi*f_s/30 rad/s. The -3 dB bandwidth of omega^3/(s+omega)^3
    # is 0.51*omega, so this also keeps the bandwidth below f_s/30 with margin.
    return 2.0 * math.pi * rate_hz / BANDWIDTH_FRACTION


def pole_placement(kd_target: float, omega_max: float, integral: bool = True):
    """(kp, ki, kd, omega) for coincident poles -omega: PID (s+omega)^3, PD (s+omega)^2."""
    # III.B: K_D = 3w, K_P = 3w^2, K_I = w^3 (PID); K_D = 2w, K_P = w^2 (PD); w capped at omega_max
    order = 3 if integral else 2
    omega = min(kd_target / order, omega_max)
    if integral:
        return 3.0 * omega ** 2, omega ** 3, 3.0 * omega, omega
    return omega ** 2, 0.0, 2.0 * omega, omega


def error_dynamics_matrix(kp: float, ki: float, kd: float, integral: bool = True) -> np.ndarray:
    """Per-joint block of A in eq. 15: state (int e, e, de) for PID, (e, de) for PD."""
    # eq. 15: A = [[0, I, 0], [0, 0, I], [-K_I, -K_P, -K_D]]
    if integral:
        return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -kp, -kd]])
    return np.array([[0.0, 1.0], [-kp, -kd]])


def scaled_weights(q_weight, omega: float, integral: bool = True) -> tuple:
    """diag of the per-joint Q block: ``q_weight`` weighs (omega^2 int e, omega e, de), the error
    components in the same units at the designed bandwidth, i.e. Q_unit = diag(q1 omega^4,
    q2 omega^2, q3) (PD: diag(q2 omega^2, q3)).

    With (1, 1, 1) the robust term's own dynamics, the roots of p33 s^2 + p32 s + p31 that the loop
    approaches as kappa grows, sit at |s| = 1.07 omega (PD: p22 s + p21 at -omega); with Q = I they
    would be at -2.3 and -0.025 rad/s for paper-5's omega = 6.7 rad/s, a very slow integral mode."""
    # end of III.A: Q diagonal (then scaled by diag M0); eq. 16
    q1, q2, q3 = (float(w) for w in q_weight)
    return (q1 * omega ** 4, q2 * omega ** 2, q3) if integral else (q2 * omega ** 2, q3)


def lyapunov_unit(kp: float, ki: float, kd: float, weights, integral: bool = True) -> np.ndarray:
    """P_unit solving A1^T P + P A1 = -diag(weights) for one joint's error dynamics."""
    # eq. 16 per joint; with Q_i = M0_ii(q) diag(weights) the full P is blockwise M0_ii(q) P_unit
    A1 = error_dynamics_matrix(kp, ki, kd, integral)
    P = scipy.linalg.solve_continuous_lyapunov(A1.T, -np.diag(np.asarray(weights, dtype=float)))
    return 0.5 * (P + P.T)


def robust_gain_cap(p_unit: np.ndarray, kp: float, ki: float, kd: float, omega_max: float) -> float:
    """kappa_max: the largest kappa_C for which every pole of the decoupled per-joint error
    dynamics with the robust term stays within |s| <= omega_max.

    Per joint (M ~ diag(M0), the decoupled model of III.C), u_r,i = kappa M0_ii (p31 int e + p32 e
    + p33 de) adds kappa p3k to the integral / proportional / derivative gains, so the closed loop is
    char(s) + kappa zpoly(s) = 0 with char(s) = (s + omega)^3 (PID) and zpoly(s) = p33 s^2 + p32 s
    + p31 (PD: (s + omega)^2 and p22 s + p21). As kappa grows one real pole runs to -inf while the
    others settle on the roots of zpoly (inside the cap), so the limit is that real pole reaching
    -omega_max: kappa_max = -char(-omega_max) / zpoly(-omega_max).
    """
    # end of III.C: bandwidth cap on the gains, applied to the robust term of eq. 26
    char = np.array([1.0, kd, kp, ki]) if p_unit.shape[0] == 3 else np.array([1.0, kd, kp])
    zpoly = p_unit[-1, ::-1]  # highest power first: (p33, p32, p31) / (p22, p21)
    denominator = float(np.polyval(zpoly, -omega_max))
    numerator = -float(np.polyval(char, -omega_max))
    if denominator == 0.0 or numerator / denominator <= 0.0:
        return 0.0
    return numerator / denominator


def coupled_gain(masses: np.ndarray, q_diag: np.ndarray, eta: float) -> tuple[float, float]:
    """(mu, lambda_lo): mu = eta max over the Monte Carlo of lambda_max(diag(m)^1/2 M0(q)^-1 diag(m)^1/2),
    lambda_lo the least eigenvalue of those matrices (without eta).

    With M ~ M0(q) the robust term adds kappa M0^-1 diag(m) P_unit[-1] to the error dynamics; M0^-1 diag(m)
    is similar to the symmetric S = diag(m)^1/2 M0^-1 diag(m)^1/2, so in S's eigenvectors the loop splits
    into per-mode loops char(s) + kappa lambda_k zpoly(s) = 0: the decoupled loop of robust_gain_cap with
    kappa lambda_k for kappa. eta covers the true M's distance from M0 as in eq. 24."""
    # end of III.C: the sampling cap on the coupled loop (the modes of M0^-1 diag(m))
    root = np.sqrt(q_diag)
    try:
        inverse = np.linalg.inv(masses)
    except np.linalg.LinAlgError:  # M0 singular somewhere (a massless link without armature): no room at all
        return math.inf, 0.0
    eig = np.linalg.eigvalsh(root[None, :, None] * inverse * root[None, None, :])
    return float(eta * eig[:, -1].max()), float(eig[:, 0].min())


def noise_matched_scale(p_unit: np.ndarray, m0_diag_max: float, sigma_qd: float, kappa_init: float,
                        sigma_u_min: float) -> float:
    """The overall scale of Q that the paper leaves free (P scales with it, and kappa_C inversely).

    Chosen so that at kappa_init the robust torque's predicted velocity-noise level,
    kappa_init · max m_i · p_33 · sigma_qd (u_r = kappa m_i (... + p_33 de), white noise above the
    closed-loop bandwidth), is half of sigma_u,min: the tuner starts a factor 4 in PSD below the band
    of eq. 31 and rises into it, whatever the assembly, instead of starting orders of magnitude away."""
    # eqs. 26, 30, 31: PSD(kappa z) = 2 sigma^2 T_s with sigma = kappa M0_ii p33 sigma_qd
    return 0.5 * sigma_u_min / (kappa_init * m0_diag_max * p_unit[-1, -1] * sigma_qd)


def automatic_gains(model: RobotModel, *, rate_hz: float, sigma_u_min: float, sigma_u_max: float,
                    sigma_qd: float, eta: float, samples: int, seed: int, kappa_init: float, integral: bool,
                    q_weight=(1.0, 1.0, 1.0), q_scale: float | None = None,
                    integral_limit: float | None = None) -> Gains:
    """All deployment-time gains of Sec. III.B and the caps of III.C (``q_weight``: see
    ``scaled_weights``; ``q_scale``: the overall scale of Q, None for ``noise_matched_scale``).
    ``integral_limit`` (rad s) clamps |int e_i|; None: per joint tau_max,i / (K_I min_q M0_ii(q))
    over the Monte Carlo, so that the integral action alone can just reach the torque limit.

    Q is constant per deployment, as eqs. 17-22 assume: Q_i = m_i Q_unit with m_i = min over the Monte
    Carlo of M0_ii(q) (floored at INERTIA_FLOOR lambda_M,max), so P = blockdiag(m_i P_unit). The
    minimum (not the maximum) keeps the sampling rule: on joint i the robust term adds kappa m_i /
    M0_ii(q) <= kappa times P_unit's row to the decoupled loop. kappa_max is that loop's cap divided by the
    coupling mu (``coupled_gain``): the coupled loop's fastest pole stays within omega_max at every sampled q."""
    # eq. 24: K_D = sigma_u,max / (sigma_e' * eta * lambda_M,max) * I, then coincident poles
    masses = mass_matrix_samples(model, samples, seed)
    eigenvalues = np.linalg.eigvalsh(masses)
    curve = np.maximum.accumulate(eigenvalues[:, -1])
    lambda_m_max = float(curve[-1])
    kd_target = sigma_u_max / (sigma_qd * eta * lambda_m_max)
    omega_max = sampling_cap(rate_hz)
    kp, ki, kd, omega = pole_placement(kd_target, omega_max, integral)
    p_unit = lyapunov_unit(kp, ki, kd, scaled_weights(q_weight, omega, integral), integral)
    # end of III.A: Q diagonal proportional to M0_ii, here its Monte Carlo minimum (constant P, eq. 17)
    m0_min = np.maximum(masses.diagonal(axis1=1, axis2=2).min(axis=0), INERTIA_FLOOR * lambda_m_max)
    scale = q_scale if q_scale is not None else noise_matched_scale(
        p_unit, float(m0_min.max()), sigma_qd, kappa_init, sigma_u_min)
    p_unit = scale * p_unit  # eq. 16 is linear: Q -> s Q gives P -> s P
    kappa_decoupled = robust_gain_cap(p_unit, kp, ki, kd, omega_max)
    mu, mu_min = coupled_gain(masses, m0_min, eta)
    kappa_max = kappa_decoupled / mu  # every mode's loop gain kappa lambda_k <= kappa mu within the decoupled cap
    n = model.dof
    if integral_limit is not None:
        limit = np.full(n, float(integral_limit))
    elif integral:
        # anti-windup: the integral action alone may reach the torque limit, K_I M0_ii int e_i <= tau_max,i
        limit = model.limits.torque / (ki * m0_min)
    else:
        limit = np.zeros(n)
    return Gains(kp=np.full(n, kp), ki=np.full(n, ki), kd=np.full(n, kd), omega=omega, omega_max=omega_max,
                 lambda_m_max=lambda_m_max, kappa_init=min(float(kappa_init), kappa_max), kappa_max=kappa_max,
                 p_unit=p_unit, mc_curve=curve, integral_limit=limit, q_diag=m0_min,
                 lambda_min_min=float(eigenvalues[:, 0].min()),
                 omega_requested=kd_target / (3 if integral else 2), coupling=mu, coupling_min=mu_min,
                 kappa_max_decoupled=kappa_decoupled, inertia_row_sum=np.abs(masses).sum(axis=2).max(axis=0))
