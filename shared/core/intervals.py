"""Vectorised interval arithmetic with outward rounding (paper Sec. II.A, defs. 1-3).

Every operation returns a guaranteed enclosure of the exact real result: IEEE-754 basic
operations are correctly rounded, so widening each bound by one ulp (``np.nextafter``) after the
operation covers the rounding error; sums and point-matrix products use an a-priori error bound.
"""
from __future__ import annotations

import numpy as np

_U = np.finfo(float).eps / 2  # unit round-off
_TINY = np.finfo(float).tiny  # covers underflow in products


def _down(x):
    return np.nextafter(x, -np.inf)


def _up(x):
    return np.nextafter(x, np.inf)


def _gamma(n: int) -> float:
    """Bound on the relative error of an n-term floating-point sum (Higham's gamma_n), rounded up."""
    n = max(int(n), 1)
    return float(_up(n * _U / (1.0 - n * _U) * (1.0 + 4 * _U)))


class Interval:
    """An array of closed intervals ``[lo, hi]`` (def. 1), broadcasting like numpy."""

    __slots__ = ("lo", "hi")
    __array_priority__ = 1000  # make ``ndarray op Interval`` defer to Interval

    def __init__(self, lo, hi=None):
        lo = np.asarray(lo, dtype=float)
        hi = lo if hi is None else np.asarray(hi, dtype=float)
        if lo.shape != hi.shape:
            lo, hi = np.broadcast_arrays(lo, hi)
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError("interval bound is NaN")
        if np.any(lo > hi):
            raise ValueError("interval lower bound above upper bound")
        self.lo = lo
        self.hi = hi

    # construction -----------------------------------------------------------------------------
    @classmethod
    def _raw(cls, lo, hi) -> "Interval":
        obj = cls.__new__(cls)
        obj.lo = lo
        obj.hi = hi
        return obj

    @classmethod
    def from_mid_rad(cls, mid, rad) -> "Interval":
        mid = np.asarray(mid, dtype=float)
        rad = np.asarray(rad, dtype=float)
        return cls._raw(_down(mid - rad), _up(mid + rad))

    @classmethod
    def relative(cls, nominal, fraction, floor=0.0) -> "Interval":
        """``nominal ± max(fraction·|nominal|, floor)``, outward rounded."""
        nominal = np.asarray(nominal, dtype=float)
        scaled = np.abs(nominal) * fraction
        # only a zero nominal or fraction is exact; an underflowed product still needs widening
        rad = np.maximum(np.where((nominal == 0) | (np.asarray(fraction) == 0), 0.0, _up(scaled)), floor)
        box = cls.from_mid_rad(nominal, rad)
        exact = rad == 0  # a zero-width bound needs no widening: the nominal is exact
        return cls._raw(np.where(exact, nominal, box.lo), np.where(exact, nominal, box.hi))

    # views --------------------------------------------------------------------------------------
    @property
    def shape(self):
        return self.lo.shape

    @property
    def mid(self) -> np.ndarray:
        return 0.5 * self.lo + 0.5 * self.hi

    @property
    def rad(self) -> np.ndarray:
        """Radius rounded up, so that ``[mid - rad, mid + rad]`` contains the interval."""
        mid = self.mid
        return _up(np.maximum(self.hi - mid, mid - self.lo))

    @property
    def mag(self) -> np.ndarray:
        """``max(|lo|, |hi|)``: the largest absolute value in the interval (eq. 11)."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def contains(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return (self.lo <= x) & (x <= self.hi)

    def __getitem__(self, key) -> "Interval":
        return Interval._raw(self.lo[key], self.hi[key])

    def __len__(self):
        return len(self.lo)

    def __repr__(self):
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    def reshape(self, *shape) -> "Interval":
        return Interval._raw(self.lo.reshape(*shape), self.hi.reshape(*shape))

    @property
    def T(self) -> "Interval":
        return Interval._raw(self.lo.T, self.hi.T)

    # arithmetic (def. 3), each outward rounded -------------------------------------------------
    def __neg__(self):
        return Interval._raw(-self.hi, -self.lo)

    def __add__(self, other):
        o = _as_interval(other)
        return Interval._raw(_down(self.lo + o.lo), _up(self.hi + o.hi))

    __radd__ = __add__

    def __sub__(self, other):
        o = _as_interval(other)
        return Interval._raw(_down(self.lo - o.hi), _up(self.hi - o.lo))

    def __rsub__(self, other):
        return _as_interval(other) - self

    def __mul__(self, other):
        if not isinstance(other, Interval):
            p = np.asarray(other, dtype=float)
            a, b = self.lo * p, self.hi * p
            return Interval._raw(_down(np.minimum(a, b)), _up(np.maximum(a, b)))
        c = np.stack(np.broadcast_arrays(self.lo * other.lo, self.lo * other.hi,
                                         self.hi * other.lo, self.hi * other.hi))
        return Interval._raw(_down(c.min(axis=0)), _up(c.max(axis=0)))

    __rmul__ = __mul__

    def __truediv__(self, other):
        o = _as_interval(other)
        if np.any((o.lo <= 0) & (o.hi >= 0)):
            raise ZeroDivisionError("interval division by an interval containing zero")
        c = np.stack(np.broadcast_arrays(self.lo / o.lo, self.lo / o.hi,
                                         self.hi / o.lo, self.hi / o.hi))
        return Interval._raw(_down(c.min(axis=0)), _up(c.max(axis=0)))

    def __rtruediv__(self, other):
        return _as_interval(other) / self

    def sqr(self) -> "Interval":
        """Square with the dependency removed (tighter than ``x * x``)."""
        a, b = self.lo * self.lo, self.hi * self.hi
        hi = _up(np.maximum(a, b))
        lo = np.where((self.lo <= 0) & (self.hi >= 0), 0.0, np.maximum(_down(np.minimum(a, b)), 0.0))
        return Interval._raw(lo, hi)

    def sum(self, axis=None) -> "Interval":
        n = self.lo.size if axis is None else self.lo.shape[axis]
        g = _gamma(n)
        slo = np.sum(self.lo, axis=axis)
        shi = np.sum(self.hi, axis=axis)
        elo = g * np.sum(np.abs(self.lo), axis=axis) + _TINY
        ehi = g * np.sum(np.abs(self.hi), axis=axis) + _TINY
        return Interval._raw(_down(slo - _up(elo)), _up(shi + _up(ehi)))

    def intersect(self, other: "Interval") -> "Interval":
        lo = np.maximum(self.lo, other.lo)
        hi = np.minimum(self.hi, other.hi)
        if np.any(lo > hi):
            raise ValueError("empty intersection")
        return Interval._raw(lo, hi)

    def hull(self, other: "Interval") -> "Interval":
        return Interval._raw(np.minimum(self.lo, other.lo), np.maximum(self.hi, other.hi))


def _as_interval(x) -> Interval:
    if isinstance(x, Interval):
        return x
    p = np.asarray(x, dtype=float)
    return Interval._raw(p, p)


def stack(items, axis=0) -> Interval:
    items = [_as_interval(i) for i in items]
    return Interval._raw(np.stack([i.lo for i in items], axis=axis),
                         np.stack([i.hi for i in items], axis=axis))


def hull_of_points(points, axis=0) -> Interval:
    points = np.asarray(points, dtype=float)
    return Interval._raw(points.min(axis=axis), points.max(axis=axis))


def matvec(A, x) -> Interval:
    """Exact-hull enclosure of ``A @ x`` for a point matrix ``A`` and an interval vector (or
    stack of vectors along the last axis) ``x``: centre ``A·mid`` ± radius ``|A|·rad``, plus the
    a-priori rounding error of the two products."""
    A = np.asarray(A, dtype=float)
    x = _as_interval(x)
    mid, rad = x.mid, x.rad
    absA = np.abs(A)
    c = mid @ A.T if mid.ndim > 1 else A @ mid
    r = rad @ absA.T if rad.ndim > 1 else absA @ rad
    mag = (np.abs(mid) @ absA.T if mid.ndim > 1 else absA @ np.abs(mid)) + r
    err = _gamma(A.shape[-1] + 2) * mag + _TINY
    r = _up(r + _up(err))
    return Interval._raw(_down(c - r), _up(c + r))


def cross(a, b) -> Interval:
    """Cross product of 3-vectors (last axis), either of them intervals."""
    a = _as_interval(a)
    b = _as_interval(b)
    return stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                  a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                  a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def exp(x) -> Interval:
    """Enclosure of ``exp``; libm's exp is faithful within 1 ulp, widen by 2 ulps each side."""
    x = _as_interval(x)
    lo, hi = np.exp(x.lo), np.exp(x.hi)
    return Interval._raw(np.maximum(_down(_down(lo)), 0.0), _up(_up(hi)))
