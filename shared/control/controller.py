"""The robust inverse-dynamics PID controller of the paper (Sec. III, eqs. 6-28) and its baselines.

- ``robust``: u = M0(q) y + n0(q, qd) + kappa_eff z, y = qdd_d + K_D de + K_P e + K_I int e (eqs. 6, 7),
  z = B^T P xi with one constant P per deployment (eqs. 15-17), kappa_eff = max(kappa_C, 1 + ||rho||)
  (eqs. 26, 27) with rho from the interval bound (eq. 11) at (q, qd, y) every cycle, and kappa_C
  regulated online (``shared.control.tuner``); M0 y + n0 and rho come from one regressor (``nominal_and_rho``).
- ``id_pid``: the same law without the robust term (the paper's "standard" controller).
- ``classical``: the unit-vector robust inverse-dynamics controller (Siciliano et al. 2010 §8.5.3, as
  revised by Bascetta & Rocco 2010), the paper's Fig. 10 comparison.

Deployment-time values are immutable (``ControlSettings``, ``Gains``, ``Deployment``); the per-cycle
state (integral of e, tuner buffers, kappa_C, last valid q, Pinocchio data) lives in one
``Controller``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from shared.control.bounds import BOUND_METHODS, make_bound
from shared.control.gains import Gains, automatic_gains, sample_configurations
from shared.control.guarantee import UltimateBound, sampled_check
from shared.control.tuner import TUNER_PSD, KappaTuner, check_band
from shared.core.errors import InputError
from shared.core.ranges import CONTROL_RANGES
from shared.core.validation import check_keys
from shared.model.dynamics import mass_matrix, pinocchio_model
from shared.model.library import FRICTION_MODELS, ViscousCoulomb
from shared.model.robot import RobotModel

__all__ = ["ControlSettings", "Gains", "Deployment", "ClassicalConstants", "Diagnostics",
           "StepResult", "Controller", "RobustController", "IdPidController", "ClassicalController",
           "make_deployment", "make_controller", "NominalFriction", "CONTROLLERS"]

CONTROLLERS = ("robust", "id_pid", "classical")
# Monte Carlo sizes for the classical controller's constants (deployment time only)
CLASSICAL_CONFIGURATIONS = 200
CLASSICAL_PARAMETER_DRAWS = 8
FLOOR_STATES = 200  # Monte Carlo states of the kappa-floor check (deployment time only)
_new = tuple.__new__  # a NamedTuple from a tuple of all its fields (what its generated __new__ calls)


@dataclass(frozen=True)
class ControlSettings:
    """Everything a deployment of the controller can be told; defaults are the paper's Sec. IV."""

    rate_hz: float = 500.0
    controller: str = "robust"  # "robust" | "id_pid" | "classical"
    integral: bool = True  # PID (True) or PD (False)
    sigma_u_min: float = 2.4  # N m, lower edge of the torque-noise band of the tuner (eq. 31)
    sigma_u_max: float = 2.8  # N m, upper edge; also the torque-noise budget of K_D (eq. 24)
    sigma_qd: float = 0.03  # rad/s, velocity-measurement noise sigma (eq. 24)
    eta: float = 1.1  # conservativeness on lambda_M,max (eq. 24) and the classical constants
    mc_samples: int = 1000  # Monte Carlo configurations for lambda_M,max
    seed: int = 0
    kappa_init: float = 40.0
    tuner_window: int = 128  # samples per PSD batch
    tuner_lambda: float = 0.02  # gain of eq. 31
    # PSD bins kept above this frequency; None: f_s / 10. The closed loop (PID poles and the robust
    # term, see gains.robust_gain_cap) is capped at f_s / 30, so the noise-free part of u_r lies
    # below f_s / 30 and f_s / 10 keeps 80 % of the bins (51 of 64 at 128 samples) for the estimate.
    psd_cutoff_hz: float | None = None
    tuner_pause_speed: float = 0.02  # rad/s: the tuner pauses while ||qd_d|| is below this
    bound_method: str = "exact"  # "exact" | "ianea": how rho of eq. 11 is computed
    disturbance_bound: float | tuple = 0.0  # N m, |d_i| bound: scalar or one per joint
    # rad s, anti-windup clamp on |int e_i|; None: tau_max,i / (K_I min_q M0_ii(q)) per joint (gains.py)
    integral_limit: float | None = None
    # per-joint Q block weights on (omega^2 int e, omega e, de), times the constant m_i: gains.scaled_weights
    q_weight: tuple = (1.0, 1.0, 1.0)
    # overall scale of Q (free in the paper); None: gains.noise_matched_scale from the noise band
    q_scale: float | None = None
    friction_smoothing: float = 0.1  # rad/s: n0 uses tanh(qd / this) for Coulomb's sign(qd)
    classical_boundary_layer: float = 0.01  # epsilon of the classical controller, units of z
    watchdog_periods: int = 20  # the controller faults after this many control periods without a valid state
    # rho covers the friction mismatch for true velocities within this many sigma_qd of the measured one
    velocity_noise_sigmas: float = 4.0
    tuner_psd: str = "paper"  # "paper" (one batch, eq. 29) | "welch" (the last batches, overlapping segments)
    # accept a design whose kappa floor can exceed kappa_max (the fastest pole leaves the sampling rule)
    allow_kappa_over_cap: bool = False
    sigma_q: float = 4e-4  # rad, position-measurement noise sigma (rho's noise term and the bound's)
    # rho (robust) encloses the measurement noise entering through y, M0 (K_D n_de + K_P n_e), for noise
    # within velocity_noise_sigmas sigma; the ultimate bound then covers the robust term's own noise
    rho_noise: bool = True
    # accept a design whose sampled loop (zero-order hold, command delay 0 or 1 period) is not stable
    # with the margin over the robust gain's range (shared.control.guarantee.sampled_check)
    allow_sampled_instability: bool = False

    def __post_init__(self):
        w = "control"
        check = lambda name: CONTROL_RANGES[name].check(getattr(self, name), f"{w}.{name}")  # noqa: E731
        check("rate_hz")
        if not isinstance(self.controller, str) or self.controller not in CONTROLLERS:
            raise InputError(f"{w}.controller", f"must be one of {list(CONTROLLERS)}, got {self.controller!r}")
        if not isinstance(self.integral, bool):
            raise InputError(f"{w}.integral", f"must be true or false, got {self.integral!r}")
        for name in ("sigma_u_min", "sigma_u_max", "sigma_qd", "friction_smoothing", "classical_boundary_layer",
                     "tuner_lambda", "eta", "mc_samples", "seed", "tuner_window", "watchdog_periods", "kappa_init",
                     "tuner_pause_speed"):
            check(name)
        for name in ("integral_limit", "q_scale", "psd_cutoff_hz"):  # None: derived (psd_cutoff_hz: below)
            if getattr(self, name) is not None:
                check(name)
        if self.sigma_u_min >= self.sigma_u_max:
            raise InputError(f"{w}.sigma_u_min", f"must be below sigma_u_max ({self.sigma_u_max}), "
                                                 f"got {self.sigma_u_min}")
        if self.psd_cutoff_hz is None:  # f_s / 10: inside its range for every rate in range
            object.__setattr__(self, "psd_cutoff_hz", self.rate_hz / 10.0)
        check_band(self.tuner_window, self.rate_hz, self.psd_cutoff_hz)
        if not isinstance(self.bound_method, str) or self.bound_method not in BOUND_METHODS:
            raise InputError(f"{w}.bound_method", f"must be one of {sorted(BOUND_METHODS)}, got {self.bound_method!r}")
        d = self.disturbance_bound
        if isinstance(d, (list, tuple)):
            object.__setattr__(self, "disturbance_bound", tuple(CONTROL_RANGES["disturbance_bound"].check(
                x, f"{w}.disturbance_bound[{k}]") for k, x in enumerate(d)))
        else:
            check("disturbance_bound")
        qw = self.q_weight
        if not isinstance(qw, (list, tuple)) or len(qw) != 3:
            raise InputError(f"{w}.q_weight", f"must be 3 positive weights on (omega^2 int e, omega e, de), "
                                              f"got {qw!r}")
        object.__setattr__(self, "q_weight", tuple(CONTROL_RANGES["q_weight"].check(x, f"{w}.q_weight[{k}]")
                                                   for k, x in enumerate(qw)))
        _check_guarantee_settings(self, w)

    @classmethod
    def from_dict(cls, d: dict, where: str = "control") -> "ControlSettings":
        check_keys(d, {f.name for f in fields(cls)}, where)
        try:
            return cls(**d)
        except InputError as e:
            raise InputError(e.where.replace("control", where, 1), e.reason) from None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["q_weight"] = list(self.q_weight)
        if isinstance(self.disturbance_bound, tuple):
            d["disturbance_bound"] = list(self.disturbance_bound)
        return d


def _check_guarantee_settings(s: ControlSettings, w: str) -> None:
    """The checks of velocity_noise_sigmas, sigma_q, tuner_psd and the flags."""
    object.__setattr__(s, "velocity_noise_sigmas", CONTROL_RANGES["velocity_noise_sigmas"].check(
        s.velocity_noise_sigmas, f"{w}.velocity_noise_sigmas"))
    object.__setattr__(s, "sigma_q", CONTROL_RANGES["sigma_q"].check(s.sigma_q, f"{w}.sigma_q"))
    if not isinstance(s.tuner_psd, str) or s.tuner_psd not in TUNER_PSD:
        raise InputError(f"{w}.tuner_psd", f"must be one of {list(TUNER_PSD)}, got {s.tuner_psd!r}")
    for name in ("allow_kappa_over_cap", "rho_noise", "allow_sampled_instability"):
        if not isinstance(getattr(s, name), bool):
            raise InputError(f"{w}.{name}", f"must be true or false, got {getattr(s, name)!r}")


@dataclass(frozen=True, eq=False)
class ClassicalConstants:
    """Constants of the classical bound rho_c = (alpha Q_M + alpha ||K|| ||xi|| + M_M Phi) / (1 - alpha)."""

    alpha: float  # eta * max ||I - M(q, D)^-1 M0(q)||_2 over the Monte Carlo, < 1
    inverse_inertia_max: float  # M_M = eta * max 1 / lambda_min(M(q, D))
    perturbation_max: float  # Phi = eta * max ||rho(q, qd, 0) + r(qd)|| (bound of |n~ - d|)
    acceleration_max: float  # Q_M = ||qdd limits||, bound on ||qdd_d||
    gain_norm: float  # ||[K_I K_P K_D]||_2 = sqrt(ki^2 + kp^2 + kd^2) (PD: without K_I)
    boundary_layer: float


@dataclass(frozen=True, eq=False)
class Deployment:
    """One deployed controller design. ``bound`` (``shared.control.bounds``) holds its own work buffers:
    use the controllers of one deployment from one thread."""

    id: str
    model: RobotModel
    settings: ControlSettings
    gains: Gains
    disturbance: np.ndarray  # (n,) N m
    friction: NominalFriction  # f0 of n0
    bound: object | None  # shared.control.bounds bound (None for id_pid, which needs none)
    classical: ClassicalConstants | None  # only for the classical controller
    warnings: tuple[str, ...] = ()  # what the design accepted against the sampling rule (allow_kappa_over_cap)
    ultimate: UltimateBound | None = None  # the ultimate bound on ||xi|| (robust only, shared.control.guarantee)
    xi_bound: float = 0.0  # that bound at the largest ||rho|| of the floor check, the worst kappa of its range
    guarantee: dict = field(default_factory=dict)  # the design's verdicts (robust: _guarantee), JSON values


class Diagnostics(NamedTuple):
    kappa_c: float  # the tuner's kappa_C (0 for the baselines)
    kappa_eff: float  # max(kappa_C, 1 + ||rho||) actually applied (0 for the baselines)
    rho_norm: float  # ||rho|| of eq. 11 (robust), rho_c (classical), 0 (id_pid: no bound evaluated)
    psd_max: float | None  # max_j PSD_m of the last tuner batch, None before the first
    error_norm: float  # ||q_d - q||
    bound_method: str
    flags: tuple[str, ...]  # "nonfinite_input", "saturated", "rate_limited", "kappa_floor", "tuner_paused"
    # the ultimate bound on ||xi|| at this cycle's ||rho|| and kappa_eff (robust; 0 for the baselines); NaN with
    # the flag "xi_bound_void" where its premise failed (the command was saturated or rate-limited)
    xi_bound: float = 0.0


class StepResult(NamedTuple):
    tau: np.ndarray  # (n,) commanded torque, finite, within the torque limits and the torque rate
    tau_robust: np.ndarray  # (n,) the robust torque applied: u_r less what saturation and the rate limit cut
    diagnostics: Diagnostics
    # (n,) the robust torque commanded, kappa_eff z before saturation and the rate limit (what the tuner gets)
    tau_robust_commanded: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------
# Deployment
# ---------------------------------------------------------------------------------------------
def make_deployment(model: RobotModel, settings: ControlSettings | None = None, deployment_id: str = "", *,
                    gains: Gains | None = None, classical: ClassicalConstants | None = None) -> Deployment:
    """Gains by Monte Carlo (Sec. III.B), the bound evaluator, and the classical constants if needed;
    ``gains`` and ``classical`` given: that design (made once elsewhere, ``shared.runtime.deployment``)."""
    settings = ControlSettings() if settings is None else settings
    n = model.dof
    if not np.all(np.isfinite(model.limits.torque)) or np.any(model.limits.torque <= 0):
        raise InputError(f"model {model.name!r} limits.torque", "every joint needs a finite positive torque limit")
    d = settings.disturbance_bound
    if isinstance(d, tuple) and len(d) != n:
        raise InputError("control.disturbance_bound", f"needs 1 or {n} values (one per joint), got {len(d)}")
    disturbance = np.broadcast_to(np.asarray(d, dtype=float), (n,)).copy()
    gains = gains or automatic_gains(model, rate_hz=settings.rate_hz, sigma_u_min=settings.sigma_u_min,
                            sigma_u_max=settings.sigma_u_max, sigma_qd=settings.sigma_qd, eta=settings.eta,
                            samples=settings.mc_samples, seed=settings.seed, kappa_init=settings.kappa_init,
                            integral=settings.integral, q_weight=settings.q_weight, q_scale=settings.q_scale,
                            integral_limit=settings.integral_limit)
    friction = NominalFriction.of(model, settings.friction_smoothing)
    robust = settings.controller == "robust"
    bound = None if settings.controller == "id_pid" else make_bound(
        model, method=settings.bound_method, disturbance=disturbance + (noise_torque(gains, settings) if robust else 0.0),
        velocity_noise=settings.velocity_noise_sigmas * settings.sigma_qd)
    warnings, ultimate, guarantee = [], None, {}
    if robust:
        rho_max = _floor_check(model, settings, gains, bound, friction, warnings)
        ultimate, guarantee = _guarantee(model, settings, gains, rho_max, warnings)
    if settings.controller != "classical":
        classical = None
    elif classical is None:
        classical = classical_constants(model, gains, settings, bound, friction)
    return Deployment(str(deployment_id), model, settings, gains, disturbance, friction, bound, classical,
                      tuple(warnings), ultimate, guarantee.get("xi_bound", 0.0), guarantee)


def noise_torque(gains: Gains, settings: ControlSettings) -> np.ndarray:
    """(n,) what measurement noise within velocity_noise_sigmas sigma adds to the mismatch through y:
    |M0 (K_D n_de + K_P n_e)|_i <= eta max_q sum_j |M0_ij(q)| (K_D k sigma_qd + K_P k sigma_q) (0 with
    rho_noise off). The integral of e is the controller's own state: its noise enters the bound, not rho."""
    # eqs. 7, 10: y from measured e, de; eta on the Monte Carlo maximum as in eq. 24
    if not settings.rho_noise:
        return np.zeros(gains.kp.size)
    k = settings.velocity_noise_sigmas
    acceleration = gains.kd[0] * k * settings.sigma_qd + gains.kp[0] * k * settings.sigma_q
    return settings.eta * gains.inertia_row_sum * acceleration


def _guarantee(model: RobotModel, settings: ControlSettings, gains: Gains, rho_max: float,
               warnings: list) -> tuple[UltimateBound, dict]:
    """The ultimate bound and the design's verdicts on the loop that runs (docs/guarantee.md): M(q, Delta)
    positive definite at the box's vertices (``vertex_inertia_min``), the sampled loop stable for every
    kappa in [1, max(kappa_max, 1 + max ||rho||)] (refused, or with ``allow_sampled_instability`` warned),
    the bound per deployment (at max ||rho||, the worst kappa of that range), its noise floor and the
    kappa minimising it."""
    # eqs. 20-22 replaced by a valid ultimate bound; end of III.C on the sampled, delayed loop
    lambda_box = vertex_inertia_min(model, settings)
    lambda_m = min(gains.lambda_min_min / settings.eta, lambda_box)
    k = settings.velocity_noise_sigmas if settings.rho_noise else 0.0
    ultimate = UltimateBound(gains, lambda_m, k * settings.sigma_q, k * settings.sigma_qd)
    floor = 1.0 + rho_max
    kappa_hi = max(gains.kappa_max, floor)
    check = sampled_check(gains, settings.rate_hz, 1.0, kappa_hi)
    if not check.stable:
        radius = ", ".join(f"{r:.6g} at delay {d}" for d, r in check.radius.items())
        reason = (f"the sampled loop at rate_hz {settings.rate_hz:g} (zero-order hold, the command 0 or 1 period late) "
                  f"over kappa in [1, {kappa_hi:.4g}] (mu = {gains.coupling:.4g}) has spectral radius up to {radius} "
                  f"and gain margin {check.gain_margin:.3g} (needs < 1 and >= {check.to_dict()['required_gain_margin']:g})")
        if not settings.allow_sampled_instability:
            raise InputError("control.allow_sampled_instability", reason + " (allow_sampled_instability: true accepts it)")
        warnings.append(reason)
    best = min(max(ultimate.best_kappa(rho_max), floor), max(gains.kappa_max, floor))
    return ultimate, {
        "mu": gains.coupling, "kappa_max": gains.kappa_max, "kappa_max_decoupled": gains.kappa_max_decoupled,
        "rho_max": rho_max, "kappa_floor_max": floor, "sampled": check.to_dict(),
        "lambda_m": lambda_m, "lambda_min_box_vertices": lambda_box,
        "xi_bound": max(ultimate(rho_max, floor), ultimate(rho_max, kappa_hi)),
        "xi_bound_noise_floor": ultimate(0.0, kappa_hi), "kappa_best": best, "xi_bound_at_kappa_best": ultimate(rho_max, best),
        "noise_sigmas": k, "rho_noise_nm": noise_torque(gains, settings).tolist(),
        "paper_formula_eq22": gains.paper_bound_factor(settings.eta)}


def _floor_check(model: RobotModel, settings: ControlSettings, gains: Gains, bound, friction, warnings: list) -> float:
    """max ||rho|| over FLOOR_STATES Monte Carlo states (q in range, qd and y uniform within the
    velocity and acceleration limits, 10 rad/s^2 where none is given). A design where kappa_max is
    0 (eq. 24 capped by the sampling rule) or where 1 + ||rho|| can exceed kappa_max (the floor of
    eq. 27 wins, and the fastest pole leaves |s| <= 2 pi f_s / 30) is refused, or with
    ``allow_kappa_over_cap`` accepted with the reason appended to ``warnings``."""
    # eqs. 11, 27 over the Monte Carlo states; end of III.C: the sampling cap kappa_max
    rng = np.random.default_rng(settings.seed + 2)
    limits = model.limits
    acc = np.where(np.isfinite(limits.acceleration), limits.acceleration, 10.0)
    qs = sample_configurations(model, FLOOR_STATES, settings.seed + 2)
    rho_max = 0.0
    for q in qs:
        qd = rng.uniform(-1.0, 1.0, model.dof) * limits.velocity
        rho = bound.rho(q, qd, rng.uniform(-1.0, 1.0, model.dof) * acc) + friction(qd)[1]
        rho_max = max(rho_max, float(np.linalg.norm(rho)))
    problems = []
    if gains.omega_requested > gains.omega_max:
        problems.append(("control.rate_hz", f"eq. 24 asks for omega = {gains.omega_requested:.4g} rad/s, above the "
                         f"sampling cap 2 pi f_s / 30 = {gains.omega_max:.4g} rad/s at rate_hz {settings.rate_hz:g}: "
                         f"the poles sit on the cap, kappa_max = {gains.kappa_max:.4g} and kappa_init = "
                         f"{gains.kappa_init:.4g}, so the floor 1 + ||rho|| is the robust gain at every cycle"))
    if 1.0 + rho_max > gains.kappa_max:
        problems.append(("control.allow_kappa_over_cap", f"1 + ||rho|| reaches {1.0 + rho_max:.4g} over "
                         f"{FLOOR_STATES} Monte Carlo states (velocities and accelerations within the limits), above "
                         f"kappa_max = {gains.kappa_max:.4g}: there the floor of eq. 27 wins and the fastest pole "
                         f"leaves the sampling rule (|s| <= 2 pi f_s / 30 = {gains.omega_max:.4g} rad/s)"))
    if problems and not settings.allow_kappa_over_cap:
        where, reason = problems[0]
        raise InputError(where, "; ".join(r for _, r in problems) + " (allow_kappa_over_cap: true accepts it)")
    warnings += [reason for _, reason in problems]
    return rho_max


def _box_vertex(model: RobotModel, rng: np.random.Generator):
    """Inertial (n, 10) and armature (n,) parameters at a random vertex of the box [Delta].
    Parameters whose box is only the outward rounding of an exact value (a massless link's zeros)
    keep the nominal value."""
    # Delta in [Delta] (Sec. II.B), the set eq. 12 encloses
    def pick(u):
        lo, hi = u.box.lo, u.box.hi
        exact = hi - lo <= 8.0 * np.finfo(float).eps * np.abs(u.nominal) + 1e-300
        return np.where(exact, u.nominal, np.where(rng.random(lo.shape) < 0.5, lo, hi))
    return pick(model.inertial), pick(model.armature)


def vertex_mass_matrices(model: RobotModel, qs: np.ndarray, rng: np.random.Generator) -> list:
    """[(M(q, Delta_v) at every q of ``qs``, its least eigenvalue)] at CLASSICAL_PARAMETER_DRAWS random
    vertices Delta_v of the inertial/armature box; InputError if one is not positive definite."""
    # Sec. II.B: M(q, Delta) > 0 over [Delta], checked at vertices
    out = []
    for _ in range(CLASSICAL_PARAMETER_DRAWS):
        inertial, armature = _box_vertex(model, rng)
        pm = pinocchio_model(model, inertial, armature)
        data = pm.createData()
        true = np.array([mass_matrix(pm, data, q) for q in qs])
        lam_min = float(np.linalg.eigvalsh(true)[:, 0].min())
        if lam_min <= 0:
            raise InputError(f"model {model.name!r} inertial box", "a vertex of the box gives an inertia matrix "
                                                                   "that is not positive definite")
        out.append((true, lam_min))
    return out


def vertex_inertia_min(model: RobotModel, settings: ControlSettings) -> float:
    """The least eigenvalue of M(q, Delta) over CLASSICAL_CONFIGURATIONS configurations x the box vertices of
    ``vertex_mass_matrices`` (the classical constants' states); InputError if one is not positive definite."""
    rng = np.random.default_rng(settings.seed)
    qs = sample_configurations(model, CLASSICAL_CONFIGURATIONS, settings.seed + 1)
    return min(lam for _, lam in vertex_mass_matrices(model, qs, rng))


def classical_constants(model: RobotModel, gains: Gains, settings: ControlSettings, bound,
                        friction: "NominalFriction") -> ClassicalConstants:
    """The classical controller's constants, estimated conservatively at deployment.

    Siciliano et al. (2010) §8.5.3 require ||I - M^-1 M0|| <= alpha < 1, ||M^-1|| <= M_M,
    ||n~|| <= Phi and ||qdd_d|| <= Q_M, and take rho_c >= (alpha Q_M + alpha ||K|| ||xi|| + M_M Phi)
    / (1 - alpha). Here: alpha and M_M are the maxima over 200 seeded configurations (uniform in the
    joint ranges) x 8 random vertices of the inertial/armature box, times eta; Phi is eta times the
    maximum over 200 seeded states (q uniform in range, qd uniform within the velocity limits) of
    ||rho(q, qd, 0) + r(qd)||, the interval bound of |n~ - d| (eq. 11 at zero acceleration) plus
    the friction-smoothing residual of n0 (``NominalFriction``); Q_M is the norm of the joint
    acceleration limits.
    """
    # Siciliano et al. 2010 eq. 8.5.3 constants, estimated over the interval box
    n, eta = model.dof, settings.eta
    rng = np.random.default_rng(settings.seed)
    qs = sample_configurations(model, CLASSICAL_CONFIGURATIONS, settings.seed + 1)
    pm0 = pinocchio_model(model)
    data0 = pm0.createData()
    nominal = np.array([mass_matrix(pm0, data0, q) for q in qs])
    alpha = inverse_max = 0.0
    for true, lam_min in vertex_mass_matrices(model, qs, rng):
        mismatch = np.eye(n) - np.linalg.solve(true, nominal)
        alpha = max(alpha, float(np.linalg.norm(mismatch, ord=2, axis=(1, 2)).max()))
        inverse_max = max(inverse_max, 1.0 / lam_min)
    alpha *= eta
    if alpha >= 1.0:
        raise InputError("control.controller", f"classical controller needs ||I - M^-1 M0|| < 1 over the "
                                               f"uncertainty box, estimated {alpha:.3g}")
    velocity = np.where(np.isfinite(model.limits.velocity), model.limits.velocity, 0.0)
    qds = rng.uniform(-velocity, velocity, (CLASSICAL_CONFIGURATIONS, n))
    zero = np.zeros(n)
    phi = max(float(np.linalg.norm(bound.rho(q, qd, zero) + friction(qd)[1])) for q, qd in zip(qs, qds))
    acc = model.limits.acceleration
    if not np.all(np.isfinite(acc)):
        raise InputError(f"model {model.name!r} limits.acceleration", "the classical controller needs finite "
                                                                      "acceleration limits (its Q_M)")
    ks = (gains.ki[0], gains.kp[0], gains.kd[0]) if gains.integral else (gains.kp[0], gains.kd[0])
    return ClassicalConstants(alpha=alpha, inverse_inertia_max=float(eta * inverse_max), perturbation_max=eta * phi,
                              acceleration_max=float(np.linalg.norm(acc)),
                              gain_norm=float(np.sqrt(np.sum(np.square(ks)))),
                              boundary_layer=settings.classical_boundary_layer)


# ---------------------------------------------------------------------------------------------
# The nominal friction term of n0
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class NominalFriction:
    """f0(qd) of n0 with Coulomb's sign(qd) replaced by tanh(qd / smoothing), and the bound
    r = |f_c| |sign(qd) - tanh(qd / smoothing)| on its difference to the model's own friction.

    A Coulomb step on a noisy velocity would chatter by +-f_c around qd = 0 (7 N m on the IMPROV
    joints), so n0 uses the smooth version. The difference at the measured velocity is known and is
    part of the perturbation w of eq. 10 (the bound's nominal uses sign(qd)), so it is added to rho.
    What eq. 27 then guarantees is conditional on the measurement: the bound (``shared.control.bounds``)
    covers the friction mismatch for true velocities within ``velocity_noise_sigmas`` sigma_qd of
    the measured one (a Coulomb reversal inside that band: up to 2 |f_c|), not beyond; the
    Coriolis and centrifugal terms are taken at the measured velocity. Other friction models (the
    Panda's sigmoid) are smooth and used as they are."""

    viscous: np.ndarray  # (n,) viscous coefficient of the viscous-Coulomb joints, 0 elsewhere
    coulomb: np.ndarray  # (n,) Coulomb coefficient of the viscous-Coulomb joints, 0 elsewhere
    smoothing: float  # rad/s
    others: tuple  # ((kind, joints, nominal params), ...) of the other friction models
    rounding: np.ndarray  # (n,) 4 eps |f_c|: floating-point margin of the residual

    @classmethod
    def of(cls, model: RobotModel, smoothing: float) -> "NominalFriction":
        viscous, coulomb, others = np.zeros(model.dof), np.zeros(model.dof), []
        for group in model.friction:
            if group.kind == ViscousCoulomb.kind:
                viscous[group.joints] = group.params.nominal[:, 0]
                coulomb[group.joints] = group.params.nominal[:, 1]
            else:
                others.append((group.kind, group.joints, group.params.nominal))
        return cls(viscous, coulomb, float(smoothing), tuple(others), 4.0 * np.finfo(float).eps * np.abs(coulomb))

    def __call__(self, qd: np.ndarray):
        """(f0, r) at velocity ``qd``."""
        # eq. 6: f0(qd) of n0; eqs. 10, 13: the smoothing residual enlarges the perturbation bound
        if self.others and len(self.others[0][1]) == len(qd):  # one smooth model on all joints (Panda)
            kind, _, params = self.others[0]
            return FRICTION_MODELS[kind].evaluate(params, qd), np.zeros(len(qd))
        smooth = np.tanh(qd / self.smoothing)
        tau = self.viscous * qd + self.coulomb * smooth
        residual = np.abs(self.coulomb * (np.sign(qd) - smooth))
        residual += self.rounding  # tanh is faithful: covers its rounding and the cancellation
        for kind, joints, params in self.others:
            tau[joints] += FRICTION_MODELS[kind].evaluate(params, qd[joints])
        return tau, residual

    def correction(self, qd: np.ndarray):
        """(f_c (tanh(qd / smoothing) - sign(qd)), r): what n0 adds to the model's own friction
        (the bound's ``nominal_and_rho``), and the residual r as in ``__call__``."""
        # eq. 6: the smoothed Coulomb term of f0; eqs. 10, 13: r enlarges the perturbation bound
        corr = np.tanh(qd / self.smoothing)
        corr -= np.sign(qd)
        corr *= self.coulomb
        residual = np.abs(corr)
        residual += self.rounding
        return corr, residual


# ---------------------------------------------------------------------------------------------
# Controllers
# ---------------------------------------------------------------------------------------------
class Controller:
    """The inverse-dynamics PID law (eqs. 6, 7) with anti-windup, saturation, the torque-rate limit
    (each command within ``limits.torque_rate`` x period of the previous one) and a safe fallback.
    Subclasses add their robust term through ``_robust``; the tuner sees the robust torque commanded,
    kappa_eff z before saturation and the rate limit (eq. 29), the diagnostics the one applied. Per-cycle arrays are preallocated, and the cycle's linear algebra is two small
    matrix products over one workspace (a handful of numpy calls: their overhead is the cost at n = 7)."""

    robust_term = False  # whether _robust adds a term (the cuts of saturation and rate are taken off it)

    def __init__(self, deployment: Deployment):
        self.deployment = deployment
        model, settings, gains = deployment.model, deployment.settings, deployment.gains
        n = self.n = model.dof
        self._pm = pinocchio_model(model)
        self._data = self._pm.createData()
        self._friction = deployment.friction
        dt = 1.0 / settings.rate_hz
        self._kd = float(gains.kd[0])
        ki, kp, kd = (float(k[0]) for k in (gains.ki, gains.kp, gains.kd))
        # (p31, p32, p33) of the per-joint P_unit; PD: (0, p21, p22) so that xi keeps int e = 0
        self._p3 = gains.p_unit[-1] if gains.integral else np.concatenate([[0.0], gains.p_unit[-1]])
        self._integral_on = gains.integral
        self._limit = gains.integral_limit
        self._limit_neg = -gains.integral_limit
        self._tau_max = model.limits.torque.astype(float)
        self._tau_min = -self._tau_max
        self.max_step = model.limits.torque_rate * dt  # (n,) N m per command; inf: no rate limit
        self._lower, self._upper = np.empty(n), np.empty(n)  # the window of the next command
        self._applied = np.zeros(n)  # the last command (the rate limit's start)
        self._bound_method = settings.bound_method if deployment.bound is not None else ""
        # the workspace: rows (int e candidate, e, de, qdd_d | q, qd, q_d, qd_d, int e so far)
        work = np.zeros((9, n))
        self._xi, self._terms, self._measured = work[0:3], work[0:4], work[3:9]  # xi = (int e, e, de), eq. 15
        self._inputs = work[3:8].reshape(-1)  # qdd_d, q, qd, q_d, qd_d (a view)
        self._ie, _, _, self._qdd_d, self._q, self._qd, self._q_d, self._qd_d, self._integral = work
        # eq. 15 over the rows (qdd_d, q, qd, q_d, qd_d, int e so far): e, de, and int e by the rectangle rule
        self._affine = np.array([[0.0, -dt, 0.0, dt, 0.0, 1.0] if gains.integral else [0.0] * 6,
                                 [0.0, -1.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0, 1.0, 0.0]])
        # eq. 7 (y = qdd_d + K_D de + K_P e + K_I int e) and eq. 16 before the weights m_i (P_unit[-1] . xi)
        # over the rows (int e, e, de, qdd_d)
        self._linear = np.array([[ki, kp, kd, 1.0], [*self._p3, 0.0]])
        self._yz = np.empty((2, n))
        self._y, self._z_unit = self._yz
        self._keep = np.empty(n, dtype=bool)
        self._wanted, self._held = np.empty(n), np.empty(n)
        self._valid = None  # the last valid inputs as one list (qdd_d, q, qd, q_d, qd_d), None before any
        self._q_at, self._q_d_at, self._qd_d_at = slice(n, 2 * n), slice(3 * n, 4 * n), slice(4 * n, 5 * n)  # in it
        self.reset()

    def reset(self) -> None:
        """Zero the integral of e (and re-initialise the tuner). The last valid q and the last
        command (the rate limit's start) are kept."""
        self._integral[:] = 0.0

    @property
    def applied(self) -> np.ndarray:
        """A copy of the last command."""
        return self._applied.copy()

    def start_from(self, tau) -> None:
        """The rate limit starts from ``tau`` (the command the plant applies now: bumpless switch),
        within the torque limits."""
        np.clip(tau, self._tau_min, self._tau_max, out=self._applied)

    def _command(self, wanted: np.ndarray, flags: tuple) -> tuple[np.ndarray | None, bool, tuple]:
        """(command, whether it differs from ``wanted``, ``flags`` and what was cut): ``wanted`` within
        the torque limits, then within max_step of the last command (which is within the limits: so is
        every point between them); (None, True, flags) if ``wanted`` is not finite. The command is a
        new array."""
        # eq. 4: the input u a plant really applies, bounded in value and in rate
        np.subtract(self._applied, self.max_step, out=self._lower)  # (two contiguous calls: faster than one broadcast)
        np.add(self._applied, self.max_step, out=self._upper)
        held = np.minimum(wanted, self._tau_max, out=self._held)  # what saturation alone would command
        np.maximum(held, self._tau_min, out=held)
        tau = np.maximum(held, self._lower)
        np.minimum(tau, self._upper, out=tau)
        commanded, asked = tau.tolist(), wanted.tolist()
        cut = commanded != asked  # (NaN differs from itself)
        if cut:
            if not math.isfinite(sum(asked)):
                return None, True, flags
            held = held.tolist()
            if held != asked:
                flags += ("saturated",)
            if commanded != held:
                flags += ("rate_limited",)
        self._applied[:] = tau
        return tau, cut, flags

    @property
    def integral(self) -> np.ndarray:
        """A copy of the current integral of e (rad s)."""
        return self._integral.copy()

    @property
    def y(self) -> np.ndarray:
        """A copy of the last y of eq. 7 (the acceleration the bound was evaluated at)."""
        return self._y.copy()

    def step(self, q, qd, ref) -> StepResult:
        """One control cycle: torque for the measured (q, qd) and the reference ``ref``, its desired
        (q, qd, qdd) (a ``shared.runtime.trajectory.Reference``, or any triple)."""
        n = self.n
        try:
            q_d, qd_d, qdd_d = ref
            if not len(q) == len(qd) == len(q_d) == len(qd_d) == len(qdd_d) == n:
                raise ValueError
            self._q[:], self._qd[:], self._q_d[:], self._qd_d[:], self._qdd_d[:] = q, qd, q_d, qd_d, qdd_d
        except (ValueError, TypeError):
            raise InputError("controller.step", f"q, qd and the reference q, qd, qdd must be {n} numbers "
                                                "each") from None
        values = self._inputs.tolist()
        if not math.isfinite(sum(values)):  # non-finite input (or so large that the sum overflows)
            return self._safe()
        q, xi, ie = self._q, self._xi, self._ie
        # eq. 15: xi = (int e, e, de), e = q_d - q; int e by the rectangle rule, clamped (anti-windup)
        np.dot(self._affine, self._measured, out=xi)
        if self._integral_on:
            np.minimum(ie, self._limit, out=ie)
            np.maximum(ie, self._limit_neg, out=ie)
        # eq. 7: y = qdd_d + K_D de + K_P e + K_I int e
        np.dot(self._linear, self._terms, out=self._yz)
        try:
            # eq. 6: M0(q) y + c0 + g0 (armature included) + f0(qd), and the robust term
            tau0, rho = self._nominal(q, self._qd, self._y)
            u_r, kappa_c, kappa_eff, rho_norm, xi_bound, flags = self._robust(q, xi, rho)
        except InputError:  # the bound refuses a non-finite y (finite but absurdly large input)
            return self._safe()
        wanted = np.add(tau0, u_r, out=self._wanted)
        tau, cut, flags = self._command(wanted, flags)
        if tau is None:  # not finite
            return self._safe()
        commanded = u_r
        if not cut:
            self._integral[:] = ie
        else:  # joints whose command was cut: no integration there (anti-windup)
            if self.robust_term:  # what saturation and the rate limit cut is not applied
                u_r = np.subtract(tau, tau0)
            np.putmask(self._integral, np.equal(tau, wanted, out=self._keep), ie)
            if xi_bound > 0.0:  # the bound's premise (u_r = kappa_eff z applied) failed on this cycle
                xi_bound, flags = math.nan, flags + ("xi_bound_void",)
        self._valid = values
        psd, flags = self._after(commanded, rho_norm, values, flags)
        # tau and u_r are new arrays every cycle (a caller may keep them); the NamedTuples are built
        # without their Python-level __new__ (the same tuples)
        return _new(StepResult, (tau, u_r, _new(Diagnostics, (
            kappa_c, kappa_eff, rho_norm, psd, math.dist(values[self._q_d_at], values[self._q_at]), self._bound_method,
            flags, xi_bound)), commanded))

    def _nominal(self, q, qd, y):
        """(M0(q) y + c0 + g0 + f0(qd), rho or None): Pinocchio's RNEA and the smoothed friction."""
        tau = pin.rnea(self._pm, self._data, q, qd, y) + self._friction(qd)[0]
        return tau, None

    def _robust(self, q, xi, rho):
        """(u_r, kappa_C, kappa_eff, rho-norm, xi bound, flags) of the robust term, u_r a new array:
        none for the plain ID-PID."""
        return np.zeros(self.n), 0.0, 0.0, 0.0, 0.0, ()

    def _after(self, u_r, rho_norm, values: list, flags: tuple) -> tuple[float | None, tuple]:
        """End-of-cycle bookkeeping (the tuner) with the cycle's inputs ``values`` (qdd_d, q, qd, q_d,
        qd_d as one list); returns the last PSD value and ``flags`` with what it adds."""
        return None, flags

    def _safe(self) -> StepResult:
        """Finite in-limit command for non-finite input: nominal gravity at the current q if it is
        finite (else the last valid q; zero torque before any), damped by K_D M0_ii qd if qd is
        finite. No state is updated."""
        q, qd = self._q, self._qd
        if np.isfinite(q).all():
            q_safe = q.copy()
        else:
            q_safe = None if self._valid is None else np.array(self._valid[self._q_at])
        if q_safe is None:
            tau = np.zeros(self.n)
        else:
            tau = pin.computeGeneralizedGravity(self._pm, self._data, q_safe).copy()
            if np.isfinite(qd).all():
                tau -= self._kd * np.diag(pin.crba(self._pm, self._data, q_safe)) * qd
            np.clip(tau, -self._tau_max, self._tau_max, out=tau)
            tau[~np.isfinite(tau)] = 0.0
        tau, _, flags = self._command(tau, ("nonfinite_input",))
        kappa = self._kappa_c()
        return StepResult(tau, np.zeros(self.n), Diagnostics(kappa, kappa, 0.0, self._last_psd(), 0.0,
                                                             self._bound_method, flags, 0.0))

    def _kappa_c(self) -> float:
        return 0.0

    def _last_psd(self) -> float | None:
        return None


class IdPidController(Controller):
    """The inverse-dynamics PID without a robust term (the paper's "standard" controller)."""


class RobustController(Controller):
    """The proposed controller: u_r = kappa_eff z, z_i = m_i (P_unit[-1] . xi_i) with the constant
    weights m_i = gains.q_diag, so that P = blockdiag(m_i P_unit) is one matrix for every q (eqs.
    15-17, 26-27)."""

    robust_term = True

    def __init__(self, deployment: Deployment):
        s, g = deployment.settings, deployment.gains
        self.tuner = KappaTuner(deployment.model.dof, rate_hz=s.rate_hz, window=s.tuner_window,
                                gain=s.tuner_lambda, sigma_u_min=s.sigma_u_min, sigma_u_max=s.sigma_u_max,
                                cutoff_hz=s.psd_cutoff_hz, pause_speed=s.tuner_pause_speed,
                                kappa_init=g.kappa_init, kappa_max=g.kappa_max, psd=s.tuner_psd)
        super().__init__(deployment)
        self._bound = deployment.bound
        self._q_diag = g.q_diag
        self._gain, self._gain_kappa = np.empty(self.n), math.nan  # kappa_eff m_i, and the kappa_eff it is for
        self._ultimate = deployment.ultimate
        # 1 + ||rho|| rounded up: the n-term dot product and the square root (eq. 27 to the last bit)
        self._floor_scale = 1.0 + (self.n + 4) * np.finfo(float).eps
        coulomb = deployment.friction.coulomb.any()
        self._correction = deployment.friction.correction if coulomb else None

    def reset(self) -> None:
        super().reset()
        self.tuner.reset()

    def _nominal(self, q, qd, y):
        # eq. 12: tau_0 and rho from one regressor, plus the friction-smoothing residual (NominalFriction)
        tau0, rho = self._bound.nominal_and_rho(q, qd, y)
        if self._correction is None:
            return tau0, rho
        corr, residual = self._correction(qd)
        rho += residual
        return tau0 + corr, rho

    def _robust(self, q, xi, rho):
        rho_norm = math.hypot(*rho.tolist())
        kappa_c = self.tuner.kappa
        # eq. 27: kappa_eff = max(kappa_C, 1 + ||rho||)
        kappa_eff = (1.0 + rho_norm) * self._floor_scale
        if kappa_c >= kappa_eff:
            kappa_eff, flags = kappa_c, ()
        else:
            flags = ("kappa_floor",)
        # eqs. 15-16: z = B^T P xi with the constant P = blockdiag(m_i P_unit) (Q_i = m_i Q_unit), P_unit[-1] . xi
        # from step's product; eqs. 19, 26: u = ... - nu_ID with nu_ID = -kappa z, i.e. u_r = +kappa_eff z
        # (makes dV/dt < 0), as (P_unit[-1] . xi) (kappa_eff m_i): kappa_eff m changes when kappa_C does (once a
        # tuner batch) or while the floor binds
        if kappa_eff != self._gain_kappa:
            np.multiply(self._q_diag, kappa_eff, out=self._gain)
            self._gain_kappa = kappa_eff
        u_r = np.multiply(self._z_unit, self._gain)
        # the ultimate bound at this cycle's ||rho|| and kappa_eff (docs/guarantee.md)
        xi_bound = self._ultimate(rho_norm, kappa_eff)
        return u_r, kappa_c, kappa_eff, rho_norm, xi_bound, flags

    def _after(self, u_r, rho_norm, values, flags):
        tuner = self.tuner
        tuner.push(u_r, rho_norm, math.hypot(*values[self._qd_d_at]))
        if tuner.paused:
            flags += ("tuner_paused",)
        return tuner.last_psd, flags

    def _kappa_c(self) -> float:
        return self.tuner.kappa

    def _last_psd(self) -> float | None:
        return self.tuner.last_psd


class ClassicalController(Controller):
    """Unit-vector robust ID control: y += w = rho_c z / max(||z||, epsilon), z = B^T P_unit xi,
    i.e. u_r = M0(q) w."""

    robust_term = True

    def _robust(self, q, xi, rho):
        # Siciliano et al. 2010 eq. 8.5.3 (Bascetta & Rocco 2010): w = rho_c z / ||z|| (z / epsilon inside)
        c = self.deployment.classical
        flat = xi.reshape(-1)
        rho_c = (c.alpha * c.acceleration_max + c.alpha * c.gain_norm * math.sqrt(flat @ flat)
                 + c.inverse_inertia_max * c.perturbation_max) / (1.0 - c.alpha)
        z = self._p3 @ xi
        w = z * (rho_c / max(math.sqrt(z @ z), c.boundary_layer))
        return mass_matrix(self._pm, self._data, q) @ w, 0.0, 0.0, rho_c, 0.0, ()


_CLASSES = {"robust": RobustController, "id_pid": IdPidController, "classical": ClassicalController}


def make_controller(deployment: Deployment) -> Controller:
    """The controller the deployment's settings name."""
    return _CLASSES[deployment.settings.controller](deployment)
