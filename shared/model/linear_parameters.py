"""The linear parameters of a robot and their joint-torque regressor, and its base parameters (pure
numerics): Pinocchio's regressor Y(q, qd, qdd) (10 standard inertial parameters per link), the armature
(qdd_i), viscous and Coulomb friction (qd_i, sign qd_i); the base parameters by QR with column pivoting
of the regressor stacked over random states (Gautier 1990): the independent columns P1, and
b = pi_P1 + beta pi_P2 with beta = R11^-1 R12. Used by the identification and the excitation design."""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin
import scipy.linalg

from shared.model.dynamics import pinocchio_model
from shared.model.library import GazSigmoid, ViscousCoulomb
from shared.model.robot import RobotModel

PIN_NAMES = ("m", "mx", "my", "mz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
STRUCTURE_SAMPLES = 64  # random states whose stacked regressor gives the base parameters
RANK_TOLERANCE = 1e-8  # |R_ii| / |R_00| below this: a dependent column


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Parameters:
    """The linear parameters of a model: names, module, nominal, box; the sigmoid joints apart."""

    names: tuple[str, ...]
    modules: tuple[str, ...]  # the module each parameter belongs to (its joint's)
    nominal: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    viscous: np.ndarray  # joints with viscous-Coulomb friction (two columns each, after the armature)
    sigmoid: np.ndarray  # joints with sigmoid friction (nonlinear, fitted apart)
    sigmoid_nominal: np.ndarray  # (k, 3)
    sigmoid_lo: np.ndarray
    sigmoid_hi: np.ndarray


def parameters(model: RobotModel) -> Parameters:
    n = model.dof
    names = [f"{j}.{p}" for j in model.joint_names for p in PIN_NAMES] + [f"{j}.armature" for j in model.joint_names]
    modules = [m for m in model.joint_modules for _ in PIN_NAMES] + list(model.joint_modules)
    nominal = [model.inertial.nominal.reshape(-1), model.armature.nominal]
    lo, hi = [model.inertial.box.lo.reshape(-1), model.armature.box.lo], [model.inertial.box.hi.reshape(-1),
                                                                          model.armature.box.hi]
    viscous, sigmoid = np.zeros(0, int), np.zeros(0, int)
    sig = (np.zeros((0, 3)),) * 3
    for g in model.friction:
        if g.kind == ViscousCoulomb.kind:
            viscous = g.joints
            for k, what in enumerate(ViscousCoulomb.names):
                names += [f"{model.joint_names[j]}.friction.{what}" for j in g.joints]
                modules += [model.joint_modules[j] for j in g.joints]
                nominal.append(g.params.nominal[:, k])
                lo.append(g.params.box.lo[:, k])
                hi.append(g.params.box.hi[:, k])
        elif g.kind == GazSigmoid.kind:
            sigmoid, sig = g.joints, (g.params.nominal, g.params.box.lo, g.params.box.hi)
    assert len(names) == 11 * n + 2 * viscous.size
    return Parameters(tuple(names), tuple(modules), np.concatenate(nominal), np.concatenate(lo), np.concatenate(hi),
                      viscous, sigmoid, *sig)


def regressor(pm: pin.Model, data: pin.Data, params: Parameters, q, qd, qdd) -> np.ndarray:
    """(k n, p) the linear parameters' regressor stacked over k states (rows joint-major within a state):
    tau = W p (eq. 4 is linear in the standard parameters, the armature and viscous-Coulomb friction)."""
    q, qd, qdd = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (q, qd, qdd))
    k, n = q.shape
    p = len(params.names)
    W = np.zeros((k, n, p))
    for s in range(k):
        W[s, :, :10 * n] = pin.computeJointTorqueRegressor(pm, data, q[s], qd[s], qdd[s])
    idx = np.arange(n)
    W[:, idx, 10 * n + idx] = qdd
    v = params.viscous
    if v.size:
        W[:, v, 11 * n + np.arange(v.size)] = qd[:, v]
        W[:, v, 11 * n + v.size + np.arange(v.size)] = np.sign(qd[:, v])
    return W.reshape(k * n, p)


@dataclass(frozen=True, eq=False)
class Base:
    """The identifiable combinations b = K p of the linear parameters (K: rank x p)."""

    K: np.ndarray
    independent: np.ndarray  # the pivot column of each base parameter
    names: tuple[str, ...]  # each named after its pivot column
    modules: tuple[str, ...]


def random_states(model: RobotModel, count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lim = model.limits
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(lim.position_lower), lim.position_lower, -math.pi)
    hi = np.where(np.isfinite(lim.position_upper), lim.position_upper, math.pi)
    acc = np.where(np.isfinite(lim.acceleration), lim.acceleration, 10.0)
    shape = (count, model.dof)
    return (rng.uniform(lo, hi, shape), rng.uniform(-1, 1, shape) * lim.velocity, rng.uniform(-1, 1, shape) * acc)


@lru_cache(maxsize=16)
def base_of(model: RobotModel) -> Base:
    """The base parameters of ``model``'s structure (QR with pivoting of the stacked regressor)."""
    params = parameters(model)
    pm = pinocchio_model(model)
    W = regressor(pm, pm.createData(), params, *random_states(model, STRUCTURE_SAMPLES, 12345))
    norms = np.linalg.norm(W, axis=0)
    W = W / np.maximum(norms, 1e-300)  # scale-free pivoting
    _, R, P = scipy.linalg.qr(W, mode="economic", pivoting=True)
    diag = np.abs(np.diag(R))
    r = int(np.sum(diag > RANK_TOLERANCE * diag[0]))
    beta = scipy.linalg.solve_triangular(R[:r, :r], R[:r, r:])
    K = np.zeros((r, W.shape[1]))
    K[np.arange(r), P[:r]] = 1.0
    # beta relates the scaled columns: back to the parameters' own units
    K[:, P[r:]] = beta * norms[P[r:]][None, :] / np.maximum(norms[P[:r]], 1e-300)[:, None]
    K[np.abs(K) < 1e-10] = 0.0
    return Base(K, P[:r], tuple(params.names[c] for c in P[:r]), tuple(params.modules[c] for c in P[:r]))


def base_interval(base: Base, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The declared interval of each base parameter: the image K [p] of the box (interval product)."""
    mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
    c, r = base.K @ mid, np.abs(base.K) @ rad
    return c - r, c + r


def condition_number(W_base: np.ndarray) -> float:
    """2-norm condition number of the base regressor with unit-norm columns."""
    norms = np.linalg.norm(W_base, axis=0)
    if np.any(norms == 0):
        return math.inf
    s = np.linalg.svd(W_base / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else math.inf
