"""Reference joint trajectories q_d(t), twice differentiable with analytic q_d, qd_d, qdd_d (paper
Sec. II.B), and their check against the joint limits.

- ``SinSquared``: the paper's eq. 32, q_d = C sin^2(omega t) + q(t0), per joint.
- ``sin_squared_within``: our choice for the IMPROV assemblies (the paper's Fig. 5 trajectory is
  not given): the same sin^2 form from a rest configuration, each joint's amplitude a fraction
  ``scale`` of the largest amplitude its position range, velocity and acceleration limits allow.
- ``PointToPoint``: a quintic (zero velocity and acceleration at both ends) whose duration follows
  from the velocity and acceleration limits.
- ``Hold``: stand still.
- ``FourierSeries``: a finite Fourier series per joint (Swevers et al. 1997) that starts and ends each
  period at rest; ``kind: excitation`` takes the coefficients shared/control/identification.py optimises for
  a well-conditioned regressor, scaled per joint to the limits from the start.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from shared.core.errors import InputError
from shared.core.validation import check_keys, number
from shared.model.robot import Limits, RobotModel, rest_configuration

# quintic s(x) = 10x^3 - 15x^4 + 6x^5 on x in [0, 1]: max s' = 15/8 (x = 1/2), max |s''| = 10/sqrt(3)
_QUINTIC_PEAK_VELOCITY = 15.0 / 8.0
_QUINTIC_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)


def _vector(x, n: int | None, where: str) -> np.ndarray:
    try:
        v = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise InputError(where, "must be a list of numbers") from None
    if v.ndim != 1 or (n is not None and v.shape[0] != n):
        raise InputError(where, f"must be a list of {n if n is not None else 'joint'} numbers, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(where, "must be finite")
    return v


class Reference(NamedTuple):
    """Desired joint position, velocity, acceleration (n,) each."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


@dataclass(frozen=True, eq=False)
class Envelope:
    """Per joint: the position range a trajectory covers and its peak |velocity|, |acceleration|."""

    q_min: np.ndarray
    q_max: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


@dataclass(frozen=True, eq=False)
class SinSquared:
    """q_d = q0 + C sin^2(omega t); qd_d = C omega sin(2 omega t); qdd_d = 2 C omega^2 cos(2 omega t)."""

    C: np.ndarray
    omega: np.ndarray
    q0: np.ndarray
    duration: float = field(default=math.inf, init=False)

    def __post_init__(self):
        C = _vector(self.C, None, "trajectory.C")
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "omega", _vector(self.omega, C.size, "trajectory.omega"))
        object.__setattr__(self, "q0", _vector(self.q0, C.size, "trajectory.q0"))
        if np.any(self.omega < 0):
            raise InputError("trajectory.omega", "must not be negative")

    @classmethod
    def within(cls, model: RobotModel, C, omega, q0=None) -> "SinSquared":
        """The trajectory, checked against ``model``'s limits."""
        traj = cls(C, omega, rest_configuration(model.limits) if q0 is None else q0)
        check_within_limits(traj, model)
        return traj

    @property
    def dof(self) -> int:
        return self.C.size

    def sample(self, t: float) -> Reference:
        # eq. 32 and its first two time derivatives
        wt = self.omega * t
        s = np.sin(wt)
        return Reference(self.q0 + self.C * s * s, self.C * self.omega * np.sin(2.0 * wt),
                         2.0 * self.C * self.omega ** 2 * np.cos(2.0 * wt))

    def sample_many(self, ts) -> Reference:
        """(k, n) arrays for the times ``ts`` (k,)."""
        return self.sample(np.asarray(ts, dtype=float)[:, None])

    def envelope(self) -> Envelope:
        # eq. 32 spans q0..q0 + C with |qd| <= |C| omega and |qdd| <= 2 |C| omega^2 (attained)
        ends = np.stack([self.q0, self.q0 + self.C])
        A = np.abs(self.C)
        return Envelope(ends.min(axis=0), ends.max(axis=0), A * self.omega, 2.0 * A * self.omega ** 2)


def sin_squared_within(model: RobotModel, omega, scale: float, q0=None) -> SinSquared:
    """eq. 32 with amplitudes from the limits: C_i = +-scale * min(room_i, v_i / omega_i,
    a_i / (2 omega_i^2)), room_i the larger distance from q0 to a position limit (C points that way).
    ``omega`` may hold more entries than joints: the first dof are used."""
    lim = model.limits
    omega = _vector(omega, None, "trajectory.omega")
    if omega.size < model.dof:
        raise InputError("trajectory.omega", f"needs at least {model.dof} entries, got {omega.size}")
    omega = omega[:model.dof]
    if np.any(omega <= 0):
        raise InputError("trajectory.omega", "must be positive")
    if not 0.0 < number(scale, "trajectory.scale") <= 1.0:
        raise InputError("trajectory.scale", f"must be in (0, 1], got {scale!r}")
    q0 = rest_configuration(lim) if q0 is None else _vector(q0, model.dof, "trajectory.q0")
    up, down = lim.position_upper - q0, q0 - lim.position_lower
    room = np.maximum(up, down)
    amplitude = scale * np.minimum(room, np.minimum(lim.velocity / omega, lim.acceleration / (2.0 * omega ** 2)))
    return SinSquared.within(model, np.where(up >= down, amplitude, -amplitude), omega, q0)


@dataclass(frozen=True, eq=False)
class PointToPoint:
    """A quintic move from ``q_start`` to ``q_goal`` (rest to rest), then a hold at the goal. The
    duration is the shortest for which every joint stays within ``fraction`` of its velocity and
    acceleration limits; positions stay between start and goal."""

    q_start: np.ndarray
    q_goal: np.ndarray
    limits: Limits
    fraction: float = 0.5
    duration: float = field(default=0.0, init=False)

    def __post_init__(self):
        start = _vector(self.q_start, self.limits.velocity.size, "trajectory.q_start")
        goal = _vector(self.q_goal, start.size, "trajectory.q_goal")
        if not 0.0 < number(self.fraction, "trajectory.fraction") <= 1.0:
            raise InputError("trajectory.fraction", f"must be in (0, 1], got {self.fraction!r}")
        for name, q in (("q_start", start), ("q_goal", goal)):
            bad = np.flatnonzero((q < self.limits.position_lower) | (q > self.limits.position_upper))
            if bad.size:
                i = int(bad[0])
                raise InputError(f"trajectory.{name}[{i}]", f"{q[i]} outside the joint range "
                                 f"[{self.limits.position_lower[i]}, {self.limits.position_upper[i]}]")
        object.__setattr__(self, "q_start", start)
        object.__setattr__(self, "q_goal", goal)
        dist = np.abs(goal - start)
        v, a = self.fraction * self.limits.velocity, self.fraction * self.limits.acceleration
        duration = max(float(np.max(_QUINTIC_PEAK_VELOCITY * dist / v)),
                       float(np.max(np.sqrt(_QUINTIC_PEAK_ACCELERATION * dist / a))))
        object.__setattr__(self, "duration", duration)

    @property
    def dof(self) -> int:
        return self.q_start.size

    def sample(self, t: float) -> Reference:
        r = self.sample_many(np.array([t]))
        return Reference(r.q[0], r.qd[0], r.qdd[0])

    def sample_many(self, ts) -> Reference:
        # quintic rest-to-rest polynomial s(x) = 10x^3 - 15x^4 + 6x^5, x = t / T
        ts = np.asarray(ts, dtype=float)[:, None]
        delta = self.q_goal - self.q_start
        if self.duration == 0.0:
            zeros = np.zeros((ts.shape[0], self.dof))
            return Reference(zeros + self.q_goal, zeros, zeros.copy())
        T = self.duration
        x = np.clip(ts / T, 0.0, 1.0)
        s = x ** 3 * (10.0 - 15.0 * x + 6.0 * x * x)
        ds = 30.0 * x * x * (1.0 - x) ** 2 / T
        dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (T * T)
        return Reference(self.q_start + s * delta, ds * delta, dds * delta)

    def envelope(self) -> Envelope:
        # peaks of the quintic: 15/8 and 10/sqrt(3) times distance / T (resp. T^2)
        dist = np.abs(self.q_goal - self.q_start)
        T = self.duration if self.duration > 0 else 1.0
        return Envelope(np.minimum(self.q_start, self.q_goal), np.maximum(self.q_start, self.q_goal),
                        _QUINTIC_PEAK_VELOCITY * dist / T, _QUINTIC_PEAK_ACCELERATION * dist / (T * T))


@dataclass(frozen=True, eq=False)
class Hold:
    """q_d = q, zero velocity and acceleration."""

    q: np.ndarray
    duration: float = field(default=math.inf, init=False)

    def __post_init__(self):
        object.__setattr__(self, "q", _vector(self.q, None, "trajectory.q"))

    @property
    def dof(self) -> int:
        return self.q.size

    def sample(self, t: float) -> Reference:
        return Reference(self.q.copy(), np.zeros(self.dof), np.zeros(self.dof))

    def sample_many(self, ts) -> Reference:
        zeros = np.zeros((np.asarray(ts).shape[0], self.dof))
        return Reference(zeros + self.q, zeros, zeros.copy())

    def envelope(self) -> Envelope:
        return Envelope(self.q, self.q, np.zeros(self.dof), np.zeros(self.dof))


@dataclass(frozen=True, eq=False)
class FourierSeries:
    """q = q0 + sum_l a_l/(w l) sin(w l t) - b_l/(w l) (cos(w l t) - 1) per joint, w = 2 pi / period;
    ``a``, ``b`` (n, L). With sum_l a_l = 0 and sum_l l b_l = 0 it starts at rest (q0, zero velocity and
    acceleration), and every period ends there."""

    q0: np.ndarray
    a: np.ndarray
    b: np.ndarray
    period: float
    duration: float = field(default=math.inf, init=False)

    def __post_init__(self):
        q0 = _vector(self.q0, None, "trajectory.q0")
        a, b = np.asarray(self.a, dtype=float), np.asarray(self.b, dtype=float)
        if a.shape != b.shape or a.ndim != 2 or a.shape[0] != q0.size or not np.all(np.isfinite(a) & np.isfinite(b)):
            raise InputError("trajectory.coefficients", f"a and b must be finite ({q0.size}, L) arrays, got "
                                                        f"{a.shape}, {b.shape}")
        if not number(self.period, "trajectory.period_s") > 0:
            raise InputError("trajectory.period_s", f"must be positive, got {self.period!r}")
        object.__setattr__(self, "q0", q0)
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)

    @property
    def dof(self) -> int:
        return self.q0.size

    @property
    def omega(self) -> np.ndarray:
        """(L,) the harmonics' angular frequencies w l."""
        return 2.0 * math.pi / self.period * np.arange(1, self.a.shape[1] + 1)

    def sample(self, t: float) -> Reference:
        r = self.sample_many(np.array([t]))
        return Reference(r.q[0], r.qd[0], r.qdd[0])

    def sample_many(self, ts) -> Reference:
        # Swevers' finite Fourier series and its two time derivatives
        wl = self.omega
        phase = np.asarray(ts, dtype=float)[:, None] * wl  # (k, L)
        s, c = np.sin(phase), np.cos(phase)
        q = self.q0 + (s / wl) @ self.a.T - ((c - 1.0) / wl) @ self.b.T
        return Reference(q, c @ self.a.T + s @ self.b.T, (-s * wl) @ self.a.T + (c * wl) @ self.b.T)

    def envelope(self) -> Envelope:
        # triangle inequality on each harmonic's amplitude hypot(a, b): guaranteed, not attained
        return fourier_envelope(self.q0, self.a, self.b, self.omega)


def fourier_envelope(q0: np.ndarray, a: np.ndarray, b: np.ndarray, wl: np.ndarray) -> Envelope:
    """Bounds on a FourierSeries' range, |velocity| and |acceleration| (triangle inequality)."""
    amp = np.hypot(a, b)
    centre, reach = q0 + (b / wl).sum(axis=1), (amp / wl).sum(axis=1)
    return Envelope(centre - reach, centre + reach, amp.sum(axis=1), (amp * wl).sum(axis=1))


def fourier_within(model: RobotModel, a: np.ndarray, b: np.ndarray, period: float, q0, scale: float) -> FourierSeries:
    """The series of shape (``a``, ``b``) started at ``q0``, each joint scaled (and mirrored if that
    leaves more room) to ``scale`` of the most its position range, velocity and acceleration limits allow."""
    lim = model.limits
    q0 = _vector(q0, model.dof, "trajectory.q0")
    wl = 2.0 * math.pi / period * np.arange(1, a.shape[1] + 1)
    env = fourier_envelope(np.zeros(model.dof), a, b, wl)
    up, down = lim.position_upper - q0, q0 - lim.position_lower
    with np.errstate(divide="ignore", invalid="ignore"):
        motion = np.minimum(lim.velocity / env.velocity, lim.acceleration / env.acceleration)
        keep = np.minimum(np.minimum(up / env.q_max, down / -env.q_min), motion)
        flip = np.minimum(np.minimum(up / -env.q_min, down / env.q_max), motion)
    factor = scale * np.where(flip > keep, -np.nan_to_num(flip, posinf=0.0), np.nan_to_num(keep, posinf=0.0))
    return FourierSeries(q0, a * factor[:, None], b * factor[:, None], period)


Trajectory = SinSquared | PointToPoint | Hold | FourierSeries


def check_within_limits(trajectory: Trajectory, model: RobotModel, where: str = "trajectory") -> None:
    """InputError naming the first joint whose position range, peak velocity or peak acceleration
    exceeds the model's limits."""
    if trajectory.dof != model.dof:
        raise InputError(where, f"has {trajectory.dof} joints, the assembly {model.name!r} has {model.dof}")
    env, lim = trajectory.envelope(), model.limits
    for i, name in enumerate(model.joint_names):
        w = f"{where} joint {i + 1} ({name!r})"
        if env.q_min[i] < lim.position_lower[i] or env.q_max[i] > lim.position_upper[i]:
            raise InputError(w, f"positions [{env.q_min[i]:.4g}, {env.q_max[i]:.4g}] rad leave the joint range "
                                f"[{lim.position_lower[i]:.4g}, {lim.position_upper[i]:.4g}]")
        if env.velocity[i] > lim.velocity[i]:
            raise InputError(w, f"peak velocity {env.velocity[i]:.4g} rad/s above the limit {lim.velocity[i]:.4g}")
        if env.acceleration[i] > lim.acceleration[i]:
            raise InputError(w, f"peak acceleration {env.acceleration[i]:.4g} rad/s^2 above the limit "
                                f"{lim.acceleration[i]:.4g}")


_KINDS = {"sin_squared": {"kind", "C", "omega", "q0"},
          "sin_squared_within": {"kind", "omega", "scale", "q0"},
          "point_to_point": {"kind", "q_start", "q_goal", "fraction"},
          "hold": {"kind", "q"}}


def trajectory_from_dict(d: dict, model: RobotModel, where: str = "trajectory") -> Trajectory:
    """A trajectory from JSON (``kind`` one of sin_squared, sin_squared_within, point_to_point,
    hold; excitation: shared/runtime/excitation.py), checked against the model's limits; a missing ``q0``/``q``
    is the rest configuration."""
    if not isinstance(d, dict) or d.get("kind") not in _KINDS:
        raise InputError(f"{where}.kind", f"must be one of {sorted([*_KINDS, 'excitation'])}")
    check_keys(d, _KINDS[d["kind"]], where)
    rest = rest_configuration(model.limits)
    try:
        if d["kind"] == "sin_squared":
            traj = SinSquared(d.get("C"), d.get("omega"), d.get("q0", rest))
        elif d["kind"] == "sin_squared_within":
            traj = sin_squared_within(model, d.get("omega"), d.get("scale", 0.3), d.get("q0"))
        elif d["kind"] == "point_to_point":
            traj = PointToPoint(d.get("q_start", rest), d.get("q_goal"), model.limits, d.get("fraction", 0.5))
        else:
            traj = Hold(d.get("q", rest))
    except InputError as e:
        raise InputError(e.where.replace("trajectory", where, 1), e.reason) from None
    check_within_limits(traj, model, where)
    return traj
