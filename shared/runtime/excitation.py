"""The named trajectory ``excitation`` (identification, docs/identification.md): a finite Fourier series
per joint, at rest at the start of each period, whose coefficients are chosen (seeded L-BFGS-B) to keep
the stacked base regressor well conditioned, scaled within the joints' limits. ``trajectory_of`` builds
any scenario trajectory spec, this kind included (the plain kinds: shared/runtime/trajectory.py)."""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import scipy.optimize

from shared.core.errors import InputError
from shared.core.validation import check_keys
from shared.model.dynamics import pinocchio_model
from shared.model.linear_parameters import base_of, condition_number, parameters, regressor
from shared.model.robot import RobotModel, rest_configuration
from shared.runtime.trajectory import (FourierSeries, Trajectory, check_within_limits, fourier_within,
                                       trajectory_from_dict)

EXCITATION_SAMPLES = 48  # states per period the excitation's condition number is taken over
EXCITATION_EVALUATIONS = 400
KEYS = {"kind", "q0", "harmonics", "period_s", "scale", "seed"}


def _shape(x: np.ndarray, n: int, harmonics: int) -> tuple[np.ndarray, np.ndarray]:
    """Free coefficients (harmonics >= 2) -> (a, b) with sum a = 0 and sum l b = 0 (at rest at t = 0)."""
    free = x.reshape(2, n, harmonics - 1)
    ls = np.arange(2, harmonics + 1)
    a = np.concatenate([-free[0].sum(axis=1, keepdims=True), free[0]], axis=1)
    b = np.concatenate([-(free[1] * ls).sum(axis=1, keepdims=True), free[1]], axis=1)
    return a, b


@lru_cache(maxsize=16)
def excitation_shape(model: RobotModel, harmonics: int, period: float, scale: float, seed: int):
    """(a, b, condition number) of the optimised series, scaled from the middle of the joint ranges."""
    n = model.dof
    params, base = parameters(model), base_of(model)
    pm = pinocchio_model(model)
    data = pm.createData()
    lim = model.limits
    middle = np.where(np.isfinite(lim.position_lower + lim.position_upper),
                      0.5 * (lim.position_lower + lim.position_upper), 0.0)
    ts = np.arange(EXCITATION_SAMPLES) * (period / EXCITATION_SAMPLES)

    def series(x):
        a, b = _shape(x, n, harmonics)
        return fourier_within(model, a, b, period, middle, scale)

    def cost(x):
        r = series(x).sample_many(ts)
        c = condition_number(regressor(pm, data, params, r.q, r.qd, r.qdd)[:, base.independent])
        return math.log(c) if math.isfinite(c) else 50.0

    x0 = np.random.default_rng(seed).standard_normal(2 * n * (harmonics - 1))
    best = scipy.optimize.minimize(cost, x0, method="L-BFGS-B",
                                   options={"maxfun": EXCITATION_EVALUATIONS, "eps": 1e-4})
    x = best.x if best.fun < cost(x0) else x0
    a, b = _shape(x, n, harmonics)  # fourier_within scales each joint: the shape's size does not matter
    return a, b, math.exp(cost(x))


def excitation(model: RobotModel, q0, harmonics=5, period_s=10.0, scale=0.8, seed=0) -> FourierSeries:
    """The named trajectory ``excitation``: the optimised Fourier series from ``q0``, each joint within
    ``scale`` of its position range, velocity and acceleration limits."""
    if isinstance(harmonics, bool) or not isinstance(harmonics, int) or not 2 <= harmonics <= 10:
        raise InputError("trajectory.harmonics", f"must be an integer in 2..10, got {harmonics!r}")
    if not isinstance(period_s, (int, float)) or not 1.0 <= period_s <= 120.0:
        raise InputError("trajectory.period_s", f"must be in [1, 120] s, got {period_s!r}")
    if not isinstance(scale, (int, float)) or not 0.0 < scale <= 1.0:
        raise InputError("trajectory.scale", f"must be in (0, 1], got {scale!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError("trajectory.seed", f"must be a non-negative integer, got {seed!r}")
    a, b, _ = excitation_shape(model, harmonics, float(period_s), float(scale), seed)
    return fourier_within(model, a, b, float(period_s), q0, float(scale))


def trajectory_of(d: dict, model: RobotModel, where: str = "trajectory") -> Trajectory:
    """A scenario's trajectory spec: ``kind: excitation`` here, the others by ``trajectory_from_dict``."""
    if not (isinstance(d, dict) and d.get("kind") == "excitation"):
        return trajectory_from_dict(d, model, where)
    check_keys(d, KEYS, where)
    try:
        traj = excitation(model, d.get("q0", rest_configuration(model.limits)), d.get("harmonics", 5),
                          d.get("period_s", 10.0), d.get("scale", 0.8), d.get("seed", 0))
    except InputError as e:
        raise InputError(e.where.replace("trajectory", where, 1), e.reason) from None
    check_within_limits(traj, model, where)
    return traj
