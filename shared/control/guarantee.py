"""What the robust design guarantees on the loop that runs (docs/guarantee.md): the sampled loop's
stability over the robust gain's range (zero-order hold, the command 0 or 1 period late) and the
ultimate bound on ||xi||, its noise floor and the kappa that minimises it.

Deployment time only, but for ``UltimateBound.__call__`` (scalars, every cycle).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.control.gains import Gains, error_dynamics_matrix

SAMPLED_GAIN_MARGIN = 2.0  # the sampled loop must stay stable up to this factor over the robust loop gain's top
SAMPLED_GRID = 64  # loop gains checked, geometric between the range's ends (both included)
DELAYS = (0, 1)  # command delays checked, in periods
_MARGIN_SEARCH_MAX = 100.0  # the gain margin is searched up to this factor


def _mode_gains(gains: Gains, loop_gain: float) -> tuple[float, float, float]:
    """(c_I, c_P, c_D): the PID gains of one mode with the robust term's loop gain kappa lambda_k."""
    # eqs. 7, 26 in a mode of M0^-1 diag(m) (gains.coupled_gain): K + kappa lambda_k P_unit[-1]
    p = gains.p_unit[-1]
    if gains.integral:
        return gains.ki[0] + loop_gain * p[0], gains.kp[0] + loop_gain * p[1], gains.kd[0] + loop_gain * p[2]
    return 0.0, gains.kp[0] + loop_gain * p[0], gains.kd[0] + loop_gain * p[1]


def sampled_radius(gains: Gains, rate_hz: float, loop_gain: float, delay: int) -> float:
    """Spectral radius of one mode's sampled loop: e'' = -a with a held over each period (zero-order hold),
    a = c_I ie + c_P e + c_D de from the state sampled ``delay`` periods earlier, ie_k = ie_k-1 + T e_k (the
    controller's rectangle rule; PD: no ie)."""
    # eq. 15 sampled: exact ZOH of the double integrator, Phi = [[1, T], [0, 1]], Gamma = -[T^2 / 2, T]
    T = 1.0 / rate_hz
    ci, cp, cd = _mode_gains(gains, loop_gain)
    phi = np.array([[1.0, T], [0.0, 1.0]])
    gamma = np.array([-0.5 * T * T, -T])
    if gains.integral:  # state (ie_k-1, e_k, de_k): ie_k = ie_k-1 + T e_k, a_k = (c_I, c_I T + c_P, c_D) . state
        integrate, feedback = np.array([1.0, T, 0.0]), np.array([ci, ci * T + cp, cd])
    else:
        integrate, feedback = None, np.array([cp, cd])
    k = feedback.size
    plant = np.zeros((k, k))
    plant[-2:, -2:] = phi
    if integrate is not None:
        plant[0] = integrate
    inject = np.zeros(k)
    inject[-2:] = gamma
    if delay == 0:
        closed = plant + np.outer(inject, feedback)
    else:  # the command of the previous state is applied now: one more state, the command in flight
        closed = np.zeros((k + delay, k + delay))
        closed[:k, :k] = plant
        closed[:k, k + delay - 1] = inject
        closed[k, :k] = feedback
        for j in range(1, delay):
            closed[k + j, k + j - 1] = 1.0
    return float(np.abs(np.linalg.eigvals(closed)).max())


def _worst_radius(gains: Gains, rate_hz: float, loop_gain: float) -> float:
    return max(sampled_radius(gains, rate_hz, loop_gain, d) for d in DELAYS)


@dataclass(frozen=True)
class SampledCheck:
    """The sampled loop over kappa in [kappa_lo, kappa_hi] and every Monte Carlo mode."""

    kappa_lo: float
    kappa_hi: float
    loop_gain_lo: float  # kappa_lo times the least mode gain
    loop_gain_hi: float  # kappa_hi times mu (eta included)
    radius: dict  # delay (periods) -> max spectral radius over the grid
    gain_margin: float  # the factor over loop_gain_hi at which the worst delay first loses stability (>= 100: 100)

    @property
    def stable(self) -> bool:
        return max(self.radius.values()) < 1.0 and self.gain_margin >= SAMPLED_GAIN_MARGIN

    def to_dict(self) -> dict:
        return {"kappa_range": [self.kappa_lo, self.kappa_hi], "loop_gain_range": [self.loop_gain_lo, self.loop_gain_hi],
                "spectral_radius": {f"delay_{d}": r for d, r in self.radius.items()}, "gain_margin": self.gain_margin,
                "required_gain_margin": SAMPLED_GAIN_MARGIN, "grid": SAMPLED_GRID, "stable": self.stable}


def sampled_check(gains: Gains, rate_hz: float, kappa_lo: float, kappa_hi: float) -> SampledCheck:
    """The sampled loop at ``rate_hz``, delays 0 and 1, for every kappa in [kappa_lo, kappa_hi] in every
    mode of the Monte Carlo states: their loop gains kappa lambda_k all lie in [kappa_lo lambda_lo,
    kappa_hi mu], checked on a geometric grid of SAMPLED_GRID gains with both ends; and the gain margin,
    the factor over the top at which the loop first loses stability (geometric search, then bisection)."""
    # end of III.C on the sampled, delayed loop: spectral radius < 1 over the robust gain's range
    lo = max(kappa_lo * gains.coupling_min, 1e-12)
    hi = max(kappa_hi * gains.coupling, lo)
    grid = np.geomspace(lo, hi, SAMPLED_GRID)
    radius = {d: max(sampled_radius(gains, rate_hz, float(g), d) for g in grid) for d in DELAYS}
    stable_at, factor = 1.0, 1.0
    while factor < _MARGIN_SEARCH_MAX and _worst_radius(gains, rate_hz, hi * factor) < 1.0:
        stable_at, factor = factor, factor * 1.25
    if factor >= _MARGIN_SEARCH_MAX and _worst_radius(gains, rate_hz, hi * _MARGIN_SEARCH_MAX) < 1.0:
        margin = _MARGIN_SEARCH_MAX
    elif stable_at == factor:  # unstable at the top itself
        margin = 0.0 if _worst_radius(gains, rate_hz, hi) >= 1.0 else 1.0
    else:
        a, b = stable_at, min(factor, _MARGIN_SEARCH_MAX)
        for _ in range(30):
            mid = math.sqrt(a * b)
            a, b = (mid, b) if _worst_radius(gains, rate_hz, hi * mid) < 1.0 else (a, mid)
        margin = a
    return SampledCheck(float(kappa_lo), float(kappa_hi), float(lo), float(hi), radius, float(margin))


class UltimateBound:
    """The ultimate bound on the true ||xi|| (docs/guarantee.md, eq. 20 with the square completed):

    Vdot <= -xi^T Q xi + 2 c ||xi|| + r, r = (||rho|| + kappa nu)^2 / (2 kappa lambda_m), so ||xi||
    ultimately <= sqrt(lambda_max(P) / lambda_min(P)) (c + sqrt(c^2 + lambda_min(Q) r)) / lambda_min(Q).

    nu >= ||B^T P n|| is the robust term's own noise (kappa B^T P n, measured e and de within the band),
    c >= ||P E n_e|| the noise the integrator integrates (E: into int e); both 0 without noise."""

    def __init__(self, gains: Gains, lambda_m: float, noise_e: float = 0.0, noise_de: float = 0.0):
        m, P = gains.q_diag, gains.p_unit
        k, i, d = gains.kp[0], gains.ki[0], gains.kd[0]
        A1 = error_dynamics_matrix(k, i, d, gains.integral)
        Q_unit = -(A1.T @ P + P @ A1)
        eig_p, eig_q = np.linalg.eigvalsh(P), np.linalg.eigvalsh(0.5 * (Q_unit + Q_unit.T))
        self.lambda_m = float(lambda_m)
        self.lambda_q = float(m.min() * eig_q[0])
        self.gain = math.sqrt(float(m.max() * eig_p[-1]) / float(m.min() * eig_p[0]))
        p = P[-1]
        # |(B^T P n)_i| = m_i |p_e n_e + p_de n_de| (the integral is the controller's own state: no noise)
        self.nu = float(np.linalg.norm(m * (abs(p[-2]) * noise_e + abs(p[-1]) * noise_de)))
        self.c = float(np.linalg.norm(m * np.linalg.norm(P[:, 0]) * noise_e)) if gains.integral else 0.0

    def __call__(self, rho_norm: float, kappa: float) -> float:
        """The bound at ||rho|| and the applied robust gain kappa (kappa_eff)."""
        noisy = rho_norm + kappa * self.nu
        r = noisy * noisy / (2.0 * kappa * self.lambda_m)
        c = self.c
        return self.gain * (c + math.sqrt(c * c + self.lambda_q * r)) / self.lambda_q

    def best_kappa(self, rho_norm: float) -> float:
        """The kappa minimising the bound at ``rho_norm``: ||rho|| / nu (inf without noise)."""
        # d/dkappa (rho + kappa nu)^2 / kappa = 0
        return rho_norm / self.nu if self.nu > 0 else math.inf
