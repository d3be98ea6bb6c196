"""Identification of a robot from its recorded joint states and torques, and the check of the
premise every guarantee rests on: the true robot lies in the interval box (pure numerics, no I/O).

- The linear parameters, their regressor and the base parameters: ``shared.model.linear_parameters``; the
  Panda's sigmoid friction (Gaz et al. 2019) is nonlinear in its parameters.
- ``excitation``: a finite Fourier series per joint (Swevers et al. 1997) whose coefficients a seeded
  L-BFGS-B search chooses to minimise the condition number of the column-scaled base regressor.
- ``identify``: zero-phase low-pass (filtfilt) of q and of the torque, qd and qdd by central
  differences, weighted least squares on the base parameters (weights: the per-joint residual noise),
  the sigmoid friction by scipy.optimize.least_squares, the covariance by Newey-West (the filtered
  residuals are correlated in time), 95 % intervals from it.
- ``conformance``: per sample, whether |tau - tau_0(q, qd, qdd)| stays within rho of the deployment's
  bound (eqs. 11-13, y = qdd), and which module parameter best explains a departure.
- ``proposal``: an uncertainty side file widened where the data lies outside, tightened where the
  intervals sit well inside.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize
import scipy.signal
import scipy.special

from shared.control.bounds import make_bound
from shared.control.controller import ControlSettings
from shared.core.errors import InputError
from shared.core.recent import Recent
from shared.model.dynamics import pinocchio_model
from shared.model.library import INERTIA_KEYS, GazSigmoid, ModuleLibrary, ViscousCoulomb
from shared.model.linear_parameters import Base, base_interval, base_of, condition_number, parameters, regressor
from shared.model.robot import RobotModel, build_model

CONDITION_LIMIT = 1e3  # above this the recording does not excite the base parameters enough
MIN_DURATION_S = 5.0  # a shorter recording is refused
CUTOFF_HZ = 5.0  # the zero-phase low-pass of q and tau
FIT_RATE_HZ = 50.0  # the filtered signals are fitted at this rate (10x the cut-off)
NW_LAGS_S = 1.0  # Newey-West window: beyond the filtered residuals' correlation time
COULOMB_MIN_SPEED = 0.2  # rad/s: rows of a Coulomb joint slower than this are not fitted
WELL_EXCITED = 0.005  # a base parameter whose CI half-width is below this fraction of its value
Z95 = 1.959963984540054
FAULT_SHARE = 0.9  # a fault candidate explains at least this share of what the best single parameter does


# ---------------------------------------------------------------------------------------------
# Identification from recorded states and torques
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Signals:
    """The recording low-passed without phase (filtfilt), edges trimmed: (k, n) each, at ``rate_hz``."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    rate_hz: float


def filtered(t, q, tau, rate_hz: float, cutoff_hz: float = CUTOFF_HZ) -> Signals:
    """q and the torque through one zero-phase Butterworth low-pass (the same for both, so that the
    regressor and the torque see the same filter), qd and qdd by central differences of the filtered
    q. Each command acts over the period after its state: the torque at a state's time is the mean of
    the command before and its own. Half a second is trimmed at both ends (the filter's edges)."""
    q, tau = np.asarray(q, dtype=float), np.asarray(tau, dtype=float)
    centred = np.concatenate([tau[:1], 0.5 * (tau[1:] + tau[:-1])])
    b, a = scipy.signal.butter(4, cutoff_hz / (0.5 * rate_hz))
    q_f = scipy.signal.filtfilt(b, a, q, axis=0)
    tau_f = scipy.signal.filtfilt(b, a, centred, axis=0)
    dt = 1.0 / rate_hz
    qd = np.gradient(q_f, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    trim = int(round(0.5 * rate_hz))
    keep = slice(trim, q.shape[0] - trim)
    return Signals(np.asarray(t, dtype=float)[keep], q_f[keep], qd[keep], qdd[keep], tau_f[keep], rate_hz)


@dataclass(frozen=True, eq=False)
class Identified:
    """Estimates of the base parameters (and the sigmoid friction), their covariance and 95 % intervals,
    beside the declared intervals of the model's box."""

    model: RobotModel
    base: Base
    estimate: np.ndarray  # (r,)
    covariance: np.ndarray  # (r + 3 k, r + 3 k): base parameters, then the sigmoid's (phi1, phi2, phi3) per joint
    declared_lo: np.ndarray
    declared_hi: np.ndarray
    nominal: np.ndarray  # (r,) the model's nominal base parameters
    sigmoid: np.ndarray  # (k, 3) estimates for the sigmoid joints
    condition: float
    noise: np.ndarray  # (n,) N m, residual standard deviation per joint
    samples: int  # states fitted
    signals: Signals

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

    @property
    def ci_lo(self) -> np.ndarray:
        return self.estimate - Z95 * self.std[:self.estimate.size]

    @property
    def ci_hi(self) -> np.ndarray:
        return self.estimate + Z95 * self.std[:self.estimate.size]

    @property
    def well_excited(self) -> np.ndarray:
        """(r,) bool: the 95 % interval's half-width is below WELL_EXCITED of the estimate."""
        return Z95 * self.std[:self.estimate.size] < WELL_EXCITED * np.abs(self.estimate)


def _sigmoid_and_jacobian(phi: np.ndarray, qd: np.ndarray):
    """tau_f (m, k) of the Gaz sigmoid at velocities qd (m, k) and its derivatives (m, k, 3) in phi (k, 3)."""
    p1, p2, p3 = phi[:, 0], phi[:, 1], phi[:, 2]
    s1 = scipy.special.expit(p2 * (qd + p3))
    s0 = scipy.special.expit(p2 * p3)
    f = p1 * (s1 - s0)
    d1, d0 = s1 * (1 - s1), s0 * (1 - s0)
    J = np.stack([s1 - s0, p1 * (d1 * (qd + p3) - d0 * p3), p1 * p2 * (d1 - d0)], axis=-1)
    return f, J


def _newey_west(J: np.ndarray, r: np.ndarray, per_sample: int, lags: int) -> np.ndarray:
    """The covariance of a least-squares solution with rows (samples x per_sample) whose residuals are
    correlated over up to ``lags`` samples (Newey & West 1987, Bartlett weights)."""
    G = (J * r[:, None]).reshape(-1, per_sample, J.shape[1]).sum(axis=1)  # per-sample scores
    S = G.T @ G
    for lag in range(1, lags + 1):
        C = G[lag:].T @ G[:-lag]
        S += (1.0 - lag / (lags + 1.0)) * (C + C.T)
    A_inv = np.linalg.pinv(J.T @ J)
    return A_inv @ S @ A_inv


def identify(model: RobotModel, signals: Signals, condition_limit: float = CONDITION_LIMIT) -> Identified:
    """Weighted least squares of the base parameters (and the sigmoid friction) on the filtered signals
    at FIT_RATE_HZ; InputError if they are too short or do not excite the base parameters enough."""
    n = model.dof
    if signals.q.ndim != 2 or signals.q.shape[1] != n:
        raise InputError("recording", f"states of {signals.q.shape[-1]} joints, the model {model.name!r} has {n}")
    duration = signals.t.size / signals.rate_hz
    if duration < MIN_DURATION_S:
        raise InputError("recording", f"{duration:.3g} s of states and commands after filtering; identification "
                                      f"needs at least {MIN_DURATION_S:g} s")
    params, base = parameters(model), base_of(model)
    pm = pinocchio_model(model)
    data = pm.createData()
    step = max(1, int(round(signals.rate_hz / FIT_RATE_HZ)))
    q, qd, qdd, tau = (x[::step] for x in (signals.q, signals.qd, signals.qdd, signals.tau))
    m = q.shape[0]
    Wb = regressor(pm, data, params, q, qd, qdd)[:, base.independent]
    y = tau.reshape(-1)
    weight = np.ones((m, n))
    coulomb = params.viscous  # near a reversal Coulomb friction is stiction (MuJoCo's frictionloss too)
    weight[:, coulomb] = np.abs(qd[:, coulomb]) >= COULOMB_MIN_SPEED
    w = weight.reshape(-1)
    condition = condition_number(Wb[w > 0])
    if not condition <= condition_limit:
        raise InputError("recording excitation", f"the base regressor's condition number is {condition:.3g}, above "
                                                 f"the limit {condition_limit:g}: the motion does not excite the "
                                                 "robot's parameters; record the named trajectory 'excitation'")
    sig = params.sigmoid
    phi = params.sigmoid_nominal.copy()

    def residual(theta):
        pred = (Wb @ theta[:Wb.shape[1]]).reshape(m, n)
        if sig.size:
            pred[:, sig] += _sigmoid_and_jacobian(theta[Wb.shape[1]:].reshape(-1, 3), qd[:, sig])[0]
        return (pred - tau).reshape(-1)

    def residual_and_jacobian(theta):
        b, phi_ = theta[:Wb.shape[1]], theta[Wb.shape[1]:].reshape(-1, 3)
        pred = (Wb @ b).reshape(m, n)
        J = np.zeros((m, n, theta.size))
        J[:, :, :Wb.shape[1]] = Wb.reshape(m, n, -1)
        if sig.size:
            f, Jf = _sigmoid_and_jacobian(phi_, qd[:, sig])
            pred[:, sig] += f
            for k, j in enumerate(sig):
                J[:, j, Wb.shape[1] + 3 * k:Wb.shape[1] + 3 * k + 3] = Jf[:, k]
        return (pred - tau).reshape(-1), J.reshape(m * n, -1)

    # first pass: ordinary least squares (sigmoid at nominal) for the per-joint noise
    f0 = np.zeros((m, n))
    if sig.size:
        f0[:, sig] = _sigmoid_and_jacobian(phi, qd[:, sig])[0]
    b0 = np.linalg.lstsq(Wb[w > 0], (y - f0.reshape(-1))[w > 0], rcond=None)[0]
    theta = np.concatenate([b0, phi.reshape(-1)])
    # the weights: each joint's residual noise after that pass; then the fit with them
    r = residual(theta)
    noise = np.sqrt(np.sum((r.reshape(m, n) ** 2) * weight, axis=0) / np.maximum(weight.sum(axis=0), 1))
    rw = np.repeat(1.0 / np.maximum(noise, 1e-12)[None, :], m, axis=0).reshape(-1) * w
    if sig.size:
        theta = scipy.optimize.least_squares(lambda th: residual(th) * rw, theta,
                                             jac=lambda th: residual_and_jacobian(th)[1] * rw[:, None],
                                             method="trf", x_scale="jac").x
    else:
        theta = np.linalg.lstsq(Wb * rw[:, None], y * rw, rcond=None)[0]
    r, J = residual_and_jacobian(theta)
    lags = max(1, int(round(NW_LAGS_S * signals.rate_hz / step)))
    cov = _newey_west(J * rw[:, None], r * rw, n, lags)
    rb = Wb.shape[1]
    lo, hi = base_interval(base, params.lo, params.hi)
    return Identified(model, base, theta[:rb], cov, lo, hi, base.K @ params.nominal, theta[rb:].reshape(-1, 3),
                      condition, noise, m, signals)


# ---------------------------------------------------------------------------------------------
# Conformance: the recorded torque against the enclosure rho is computed from
# ---------------------------------------------------------------------------------------------
def deployment_bound(model: RobotModel, settings: ControlSettings):
    """The bound a deployment of ``settings`` computes rho with (as shared.control.controller.make_deployment)."""
    disturbance = np.broadcast_to(np.asarray(settings.disturbance_bound, dtype=float), (model.dof,))
    return make_bound(model, settings.bound_method, disturbance, settings.velocity_noise_sigmas * settings.sigma_qd)


@dataclass(frozen=True, eq=False)
class Conformance:
    """Per sample and joint, whether |tau - tau_0(q, qd, qdd)| exceeded rho (eqs. 11-13 at y = qdd)."""

    outside: np.ndarray  # (k, n) bool
    excess: np.ndarray  # (k, n) N m beyond the enclosure (0 inside)
    rho_norm: np.ndarray  # (k,) ||rho|| of eq. 11 at the samples

    @property
    def fraction(self) -> np.ndarray:
        return self.outside.mean(axis=0) if self.outside.size else np.zeros(self.outside.shape[1])


def conformance(model: RobotModel, settings: ControlSettings, signals: Signals, bound=None) -> Conformance:
    """The enclosure check at every sample of ``signals`` (a Coulomb joint's samples slower than
    COULOMB_MIN_SPEED are not judged: there the filtered torque smooths the friction's step)."""
    bound = deployment_bound(model, settings) if bound is None else bound
    k, n = signals.q.shape
    excess, rho = np.zeros((k, n)), np.zeros(k)
    coulomb = parameters(model).viscous
    judged = np.ones((k, n), dtype=bool)  # the low-pass smooths Coulomb's step: not judged near a reversal
    judged[:, coulomb] = np.abs(signals.qd[:, coulomb]) >= COULOMB_MIN_SPEED
    for s in range(k):  # the controller's own call: tau_0 and rho of eq. 11 at the state, y = qdd
        tau0, r = bound.nominal_and_rho(signals.q[s], signals.qd[s], signals.qdd[s])
        excess[s] = np.abs(signals.tau[s] - tau0) - r
        rho[s] = math.hypot(*r.tolist())
    excess = np.maximum(excess, 0.0) * judged
    return Conformance(excess > 0, excess, rho)


# ---------------------------------------------------------------------------------------------
# Module parameters: which one explains a departure, and the proposed side file
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ModuleParameter:
    """One parameter of the uncertainty side file (``<body>.mass``, ``<joint>.friction.viscous``, ...)."""

    module: str
    key: str
    nominal: float
    lo: float
    hi: float
    direction: np.ndarray  # d(linear parameters)/d(this), (p,); zeros for the sigmoid's
    sigmoid: tuple[int, int] | None = None  # (row, column) of Identified.sigmoid


def _with_value(library: ModuleLibrary, module_id: str, key: str, value: float) -> ModuleLibrary:
    from dataclasses import replace  # noqa: PLC0415
    module = library.modules[module_id]
    name, _, what = key.partition(".")
    bodies, joints = list(module.bodies), list(module.joints)
    for i, b in enumerate(bodies):
        if b.id == name:
            if what == "mass":
                bodies[i] = replace(b, mass=b.mass.with_nominal(value))
            elif what.startswith("com."):
                c = b.com.nominal.copy()
                c["xyz".index(what[-1])] = value
                bodies[i] = replace(b, com=b.com.with_nominal(c))
            else:
                I = b.inertia.nominal.copy()
                a, c = ("xyz".index(what[-2]), "xyz".index(what[-1]))
                I[a, c] = I[c, a] = value
                bodies[i] = replace(b, inertia=b.inertia.with_nominal(I))
    for i, j in enumerate(joints):
        if j.id == name:
            if what == "motor_inertia":
                joints[i] = replace(j, motor_inertia=j.motor_inertia.with_nominal(value))
    modules = dict(library.modules)
    modules[module_id] = replace(module, bodies=tuple(bodies), joints=tuple(joints))
    return replace(library, modules=modules)


def module_parameters(assembly, library: ModuleLibrary, model: RobotModel, inertial: bool = True,
                      directions: dict | None = None) -> list[ModuleParameter]:
    """Every parameter the side file bounds, of the modules of ``assembly``, with its effect on the
    model's linear parameters (a finite difference of the model built with it moved, unless
    ``directions`` has it by (module, key), where it is kept: the effect does not depend on the bounds);
    ``inertial`` false: the friction parameters only."""
    p0 = parameters(model)
    out = []
    n = model.dof
    joint_index = 0
    seen = set()
    for mid in assembly.modules:
        module = library.modules[mid]
        first = mid not in seen
        seen.add(mid)
        for j in module.joints:
            jx = joint_index
            joint_index += 1
            if not first:
                continue
            for k, what in enumerate(("viscous", "coulomb") if j.friction_kind == ViscousCoulomb.kind else ()):
                d = np.zeros(p0.nominal.size)
                pos = list(p0.viscous).index(jx)
                d[11 * n + k * p0.viscous.size + pos] = 1.0
                out.append(ModuleParameter(mid, f"{j.id}.friction.{what}", float(j.friction.nominal[k]),
                                           float(j.friction.box.lo[k]), float(j.friction.box.hi[k]), d))
            if j.friction_kind == GazSigmoid.kind:
                row = list(p0.sigmoid).index(jx)
                for k, what in enumerate(GazSigmoid.names):
                    out.append(ModuleParameter(mid, f"{j.id}.friction.{what}", float(j.friction.nominal[k]),
                                               float(j.friction.box.lo[k]), float(j.friction.box.hi[k]),
                                               np.zeros(p0.nominal.size), (row, k)))
        if not first or not inertial:
            continue
        entries = [(b.id, "mass", float(b.mass.nominal), b.mass.box.lo, b.mass.box.hi) for b in module.bodies]
        entries += [(b.id, f"com.{ax}", float(b.com.nominal[k]), b.com.box.lo[k], b.com.box.hi[k])
                    for b in module.bodies for k, ax in enumerate("xyz")]
        entries += [(b.id, f"inertia.{key}", float(b.inertia.nominal["xyz".index(key[0]), "xyz".index(key[1])]),
                     b.inertia.box.lo["xyz".index(key[0]), "xyz".index(key[1])],
                     b.inertia.box.hi["xyz".index(key[0]), "xyz".index(key[1])])
                    for b in module.bodies for key in INERTIA_KEYS]
        entries += [(j.id, "motor_inertia", float(j.motor_inertia.nominal), j.motor_inertia.box.lo,
                     j.motor_inertia.box.hi) for j in module.joints]
        for name, what, value, lo, hi in entries:
            d = None if directions is None else directions.get((mid, f"{name}.{what}"))
            if d is None:
                h = max(1e-4 * abs(value), 1e-6)
                moved = parameters(build_model(assembly, _with_value(library, mid, f"{name}.{what}", value + h))).nominal
                d = (moved - p0.nominal) / h
                if directions is not None:
                    directions[(mid, f"{name}.{what}")] = d
            if np.any(d):
                out.append(ModuleParameter(mid, f"{name}.{what}", value, float(lo), float(hi), d))
    return out


@dataclass(frozen=True)
class Fault:
    """The module parameter that alone best explains the departure of the estimates from the nominal."""

    module: str
    parameter: str
    estimate: float
    std: float
    lo: float
    hi: float
    outside_half_widths: float  # how far the estimate lies outside [lo, hi], in half-widths (0: inside)
    explained: float  # fraction of the departure's chi-square it explains alone


def _outside(value: float, lo: float, hi: float) -> float:
    half = 0.5 * (hi - lo)
    beyond = max(lo - value, value - hi, 0.0)
    return beyond / half if half > 0 else (math.inf if beyond > 0 else 0.0)


def faults(ident: Identified, candidates: list[ModuleParameter], delta: np.ndarray | None = None) -> list[Fault]:
    """Each candidate's single-parameter explanation of the departure (weighted by the covariance),
    best first: the ones explaining at least FAULT_SHARE as much as the best, by how far outside they lie.
    ``delta``: the departure of the base parameters to explain (default: the estimates' from the nominal)."""
    r = ident.estimate.size
    delta = ident.estimate - ident.nominal if delta is None else delta
    info = np.linalg.pinv(ident.covariance[:r, :r])
    total = float(delta @ info @ delta)
    out = []
    for c in candidates:
        if c.sigmoid is not None:
            row, k = c.sigmoid
            idx = r + 3 * row + k
            est, std = float(ident.sigmoid[row, k]), float(ident.std[idx])
            explained = ((est - c.nominal) / std) ** 2 / max(total + ((est - c.nominal) / std) ** 2, 1e-300)
        else:
            D = ident.base.K @ c.direction
            v = float(D @ info @ D)
            if v <= 0:
                continue
            s = float(D @ info @ delta)
            est, std, explained = c.nominal + s / v, 1.0 / math.sqrt(v), (s * s / v) / max(total, 1e-300)
        out.append(Fault(c.module, c.key, est, std, c.lo, c.hi, _outside(est, c.lo, c.hi), explained))
    best = max((f.explained for f in out), default=0.0)
    strong = sorted((f for f in out if f.explained >= FAULT_SHARE * best), key=lambda f: -f.outside_half_widths)
    return strong + sorted((f for f in out if f.explained < FAULT_SHARE * best), key=lambda f: -f.explained)


def base_outside(ident: Identified, lo: np.ndarray, hi: np.ndarray, factor: float = 1.0) -> np.ndarray:
    """(r,) bool: the 95 % interval (times ``factor``) is not inside the declared [lo, hi]."""
    half = factor * Z95 * ident.std[:ident.estimate.size]
    return (ident.estimate - half < lo) | (ident.estimate + half > hi)


def base_excluded(ident: Identified, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(r,) bool: the data excludes the declared interval (the 95 % interval does not meet [lo, hi])."""
    return (ident.ci_hi < lo) | (ident.ci_lo > hi)


TIGHTEN_GRID = (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2)  # factors tried on the relative bounds, largest first
TIGHTEN_MARGIN = 2.0  # the 95 % intervals, this many times as wide, must stay inside the tightened box
WIDEN_MARGIN = 3.0  # a widened interval reaches the estimate +- this many standard errors (and 10 % more)
WIDEN_ROUNDS = 6
_directions = Recent(4)  # (assembly, library) -> {(module, key): d(linear parameters)/d(parameter)}
_SCALED = ("mass", "inertia", "com", "motor_inertia")


def _scaled(spec: dict, factor: float) -> dict:
    out = {**spec, "relative": {c: (v * factor if c in _SCALED else v) for c, v in spec["relative"].items()},
           "com_floor_m": spec.get("com_floor_m", 0.0) * factor, "modules": {}}
    for mid, ov in spec.get("modules", {}).items():
        out["modules"][mid] = {**ov, "relative": {c: (v * factor if c in _SCALED else v)
                                                  for c, v in ov.get("relative", {}).items()},
                               "com_floor_m": ov.get("com_floor_m", 0.0) * factor}
    return out


def _set_absolute(spec: dict, module: str, key: str, lo: float, hi: float) -> dict:
    modules = {m: dict(ov) for m, ov in spec.get("modules", {}).items()}
    entry = modules.setdefault(module, {})
    entry["absolute"] = {**entry.get("absolute", {}), key: [float(lo), float(hi)]}
    return {**spec, "modules": modules}


def directions_of(assembly, library: ModuleLibrary) -> dict:
    """The module parameters' effects found so far for this assembly and library (filled by module_parameters'
    callers; the effect of a nominal value does not depend on the bounds)."""
    return _directions.get_or_make((json.dumps(assembly.to_dict(), sort_keys=True), library.name), dict)


@dataclass(frozen=True)
class Proposal:
    """An uncertainty side file (the body of PUT /libraries/{library}/uncertainty) and why it changed."""

    uncertainty: dict
    changes: list = field(default_factory=list)  # {"module", "parameter", "from", "to", "reason"}
    still_outside: list = field(default_factory=list)  # joints whose samples still leave the widened enclosure


def propose(assembly, library: ModuleLibrary, spec: dict, ident: Identified, settings: ControlSettings) -> Proposal:
    """Widen, one module parameter at a time, while samples of the recording leave the enclosure of
    rho (the parameter that best explains what the earlier rounds left of the departure, to its
    estimate +- WIDEN_MARGIN standard errors); if none leaves it, tighten: the relative bounds of
    mass, inertia, CoM and motor inertia scaled by the least factor of TIGHTEN_GRID that puts no base
    parameter's 95 % interval (TIGHTEN_MARGIN times as wide) outside its declared interval that was
    inside before, and each friction parameter to its own interval (as wide) around the nominal."""
    from shared.model.library import with_uncertainty  # noqa: PLC0415
    changes, current = [], spec
    widened, exhausted = False, set()
    directions = directions_of(assembly, library)
    departure = ident.estimate - ident.nominal  # what the widened parameters have not explained yet
    for _ in range(WIDEN_ROUNDS):
        lib = with_uncertainty(library, current, "proposed uncertainty")
        model = build_model(assembly, lib)
        conf = conformance(model, settings, ident.signals)
        if not conf.outside.any():
            break
        widened = True
        sig_out = [c for c in module_parameters(assembly, lib, model, False)
                   if c.sigmoid is not None and _outside(float(ident.sigmoid[c.sigmoid]), c.lo, c.hi) > 0]
        candidates = sig_out or module_parameters(assembly, lib, model, directions=directions)
        fault, new = None, None
        for f in faults(ident, [c for c in candidates if (c.module, c.key) not in exhausted], departure):
            if f.outside_half_widths <= 0:
                break
            chosen = next(c for c in candidates if c.key == f.parameter and c.module == f.module)
            reach = WIDEN_MARGIN * f.std + 0.1 * abs(f.estimate - chosen.nominal)
            new = (min(f.lo, f.estimate - reach), max(f.hi, f.estimate + reach))
            if f.parameter.endswith(".mass"):  # a mass stays non-negative
                new = (max(new[0], 0.0), new[1])
            exhausted.add((f.module, f.parameter))
            if new != (f.lo, f.hi):
                fault = f
                break
        if fault is None:  # no single parameter lies outside: widening one would not help
            break
        departure = departure - (ident.base.K @ chosen.direction) * (fault.estimate - chosen.nominal)  # explained
        changes.append({"module": fault.module, "parameter": fault.parameter, "from": [fault.lo, fault.hi],
                        "to": list(new), "reason": f"widened: {100 * conf.outside.any(axis=1).mean():.3g} % of the "
                        f"samples leave the enclosure of rho; the data puts it at {fault.estimate:.6g} +- "
                        f"{Z95 * fault.std:.3g} (95 %), {fault.outside_half_widths:.3g} half-widths outside its "
                        f"interval; alone it explains {100 * fault.explained:.3g} % of what is left of the departure "
                        "from the nominal model"})
        current = _set_absolute(current, fault.module, fault.parameter, *new)
    if widened:
        model = build_model(assembly, with_uncertainty(library, current, "proposed uncertainty"))
        left = conformance(model, settings, ident.signals).outside
        return Proposal(current, changes, [model.joint_names[j] for j in np.flatnonzero(left.any(axis=0))])
    inertial = np.array([".friction." not in name for name in ident.base.names])
    before = parameters(build_model(assembly, with_uncertainty(library, current, "proposed uncertainty")))
    already = base_outside(ident, *base_interval(ident.base, before.lo, before.hi), TIGHTEN_MARGIN)
    chosen = None
    for factor in TIGHTEN_GRID:
        model = build_model(assembly, with_uncertainty(library, _scaled(current, factor), "proposed uncertainty"))
        lo, hi = base_interval(ident.base, parameters(model).lo, parameters(model).hi)
        if (base_outside(ident, lo, hi, TIGHTEN_MARGIN) & ~already & inertial).any():
            break
        chosen = factor
    if chosen is not None:
        changes.append({"module": "*", "parameter": "relative " + ", ".join(_SCALED), "from": current["relative"],
                        "to": _scaled(current, chosen)["relative"],
                        "reason": f"tightened by {chosen:g}: no sample leaves the enclosure, and every inertial "
                                  f"base parameter's 95 % interval, {TIGHTEN_MARGIN:g} times as wide, that was inside "
                                  f"its declared interval stays inside (the next factor of {list(TIGHTEN_GRID)} "
                                  "does not keep them all)"})
        current = _scaled(current, chosen)
    lib = with_uncertainty(library, current, "proposed uncertainty")
    model = build_model(assembly, lib)
    for c in module_parameters(assembly, lib, model, False):
        if c.sigmoid is not None:
            idx = ident.estimate.size + 3 * c.sigmoid[0] + c.sigmoid[1]
            est, std = float(ident.sigmoid[c.sigmoid]), float(ident.std[idx])
        else:
            rows = np.flatnonzero(ident.base.K @ c.direction)
            if rows.size != 1 or np.count_nonzero(ident.base.K[rows[0]]) != 1:
                continue  # not identified on its own
            est, std = float(ident.estimate[rows[0]]), float(ident.std[rows[0]])
        reach = TIGHTEN_MARGIN * Z95 * std
        new = (min(c.nominal, est - reach), max(c.nominal, est + reach))
        if new[0] > c.lo or new[1] < c.hi:
            new = (max(new[0], c.lo), min(new[1], c.hi))
            changes.append({"module": c.module, "parameter": c.key, "from": [c.lo, c.hi], "to": list(new),
                            "reason": f"tightened: the data puts it at {est:.6g} +- {Z95 * std:.3g} (95 %); the new "
                                      f"interval holds the nominal and {TIGHTEN_MARGIN:g} times that interval"})
            current = _set_absolute(current, c.module, c.key, *new)
    return Proposal(current, changes)
