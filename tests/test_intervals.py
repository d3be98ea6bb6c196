"""Interval arithmetic (paper Sec. II.A, defs. 1-3): every operation encloses the exact real result.

Exact results come from rational arithmetic (``fractions.Fraction``: every double is a rational)
and, for exp, from 60-digit decimal arithmetic. Points are drawn inside the operand intervals,
vertices included; the deterministic cases are ones where round-to-nearest lands outside the
exact result, so only outward rounding passes them.
"""
import decimal
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.core import intervals as ia
from shared.core.intervals import Interval

PROPERTY = settings(max_examples=300, deadline=None)

BIG = 1e150  # operands up to this size keep products and sums finite


def F(x) -> Fraction:
    return Fraction(float(x))


def encloses(result: Interval, exact) -> bool:
    lo, hi = np.broadcast_arrays(result.lo, result.hi)
    exact = np.broadcast_to(np.asarray(exact, dtype=object), lo.shape)
    return all(F(l) <= e <= F(h) for l, e, h in zip(lo.ravel(), exact.ravel(), hi.ravel()))


def finite(bound=BIG):
    return st.floats(-bound, bound, allow_nan=False, allow_infinity=False, allow_subnormal=True)


@st.composite
def interval_point(draw, bound=BIG):
    """(lo, hi, x) with lo <= x <= hi; x is a vertex a third of the time."""
    a, b = draw(finite(bound)), draw(finite(bound))
    lo, hi = min(a, b), max(a, b)
    x = draw(st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi)))
    return lo, hi, x


@st.composite
def nonzero_interval_point(draw):
    """An interval not containing zero (a divisor), with a point in it."""
    a, b = draw(st.floats(1e-100, BIG)), draw(st.floats(1e-100, BIG))
    lo, hi = min(a, b), max(a, b)
    x = draw(st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi)))
    return (-hi, -lo, -x) if draw(st.booleans()) else (lo, hi, x)


def iv(t) -> Interval:
    return Interval(t[0], t[1])


# --- property tests (hypothesis) ------------------------------------------------------------
@PROPERTY
@given(interval_point(), interval_point())
def test_add_sub_mul_enclose(a, b):
    x, y = F(a[2]), F(b[2])
    assert encloses(iv(a) + iv(b), x + y)
    assert encloses(iv(a) - iv(b), x - y)
    assert encloses(iv(a) * iv(b), x * y)


@PROPERTY
@given(interval_point(), finite())
def test_operations_with_a_point_enclose(a, p):
    x, y = F(a[2]), F(p)
    assert encloses(iv(a) + p, x + y)
    assert encloses(p - iv(a), y - x)
    assert encloses(iv(a) * p, x * y)
    assert encloses(np.float64(p) * iv(a), x * y)


@PROPERTY
@given(interval_point(), nonzero_interval_point())
def test_div_encloses(a, b):
    assert encloses(iv(a) / iv(b), F(a[2]) / F(b[2]))
    assert encloses(1.0 / iv(b), 1 / F(b[2]))


@PROPERTY
@given(interval_point())
def test_sqr_encloses_and_is_nonnegative(a):
    r = iv(a).sqr()
    assert encloses(r, F(a[2]) ** 2)
    assert r.lo >= 0


@PROPERTY
@given(st.lists(interval_point(), min_size=1, max_size=40))
def test_sum_encloses(items):
    box = Interval([t[0] for t in items], [t[1] for t in items])
    assert encloses(box.sum(), sum(F(t[2]) for t in items))


@PROPERTY
@given(st.integers(1, 5), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_matvec_encloses_for_vectors_and_stacks(rows, cols, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(rows, cols)) * 10.0 ** rng.integers(-5, 5, size=(rows, cols))
    lo = rng.normal(size=(3, cols)) * 10.0 ** rng.integers(-8, 8, size=(3, cols))
    hi = lo + rng.random((3, cols)) * np.abs(lo) * rng.choice([0.0, 1e-3, 1.0], size=(3, cols))
    x = _points_inside(lo, hi, rng)
    exact = np.array([[sum(F(A[i, j]) * F(x[k, j]) for j in range(cols)) for i in range(rows)]
                      for k in range(3)], dtype=object)
    assert encloses(ia.matvec(A, Interval(lo, hi)), exact)  # a stack of vectors (last axis)
    assert encloses(ia.matvec(A, Interval(lo[0], hi[0])), exact[0])  # one vector


@PROPERTY
@given(st.lists(interval_point(1e100), min_size=6, max_size=6))
def test_cross_encloses(items):
    a, b = Interval(*np.array(items[:3]).T[:2]), Interval(*np.array(items[3:]).T[:2])
    x, y = [F(t[2]) for t in items[:3]], [F(t[2]) for t in items[3:]]
    exact = [x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]]
    assert encloses(ia.cross(a, b), exact)
    assert encloses(ia.cross(a, np.array([float(v) for v in y])), exact)


def _exp(x: float) -> decimal.Decimal:
    with decimal.localcontext() as ctx:
        ctx.prec = 60
        return decimal.Decimal(x).exp()


@PROPERTY
@given(interval_point(709.0))
def test_exp_encloses(a):
    r = ia.exp(iv(a))
    assert decimal.Decimal(float(r.lo)) <= _exp(a[2]) <= decimal.Decimal(float(r.hi))
    assert r.lo >= 0


@PROPERTY
@given(finite(1e300), st.floats(0.0, 1.0), st.floats(0.0, 1e3))
def test_relative_encloses_nominal_plus_minus_radius(nominal, fraction, floor):
    r = Interval.relative(nominal, fraction, floor)
    rad = max(F(fraction) * abs(F(nominal)), F(floor))
    assert encloses(r, F(nominal) - rad) and encloses(r, F(nominal) + rad)
    if rad == 0:
        assert r.lo == r.hi == nominal


# --- vectorised random tests: many intervals at once, vertices included ----------------------
def _points_inside(lo, hi, rng):
    """Random points in [lo, hi]; about 40 % of them at a vertex."""
    t = rng.random(lo.shape)
    x = np.clip(lo + t * (hi - lo), lo, hi)
    vertex = rng.random(lo.shape) < 0.4
    return np.where(vertex, np.where(rng.random(lo.shape) < 0.5, lo, hi), x)


def _random_boxes(rng, n):
    mid = rng.normal(size=n) * 10.0 ** rng.integers(-20, 20, size=n)
    rad = np.abs(mid) * rng.choice([0.0, 1e-12, 0.05, 2.0], size=n)
    return np.minimum(mid - rad, mid + rad), np.maximum(mid - rad, mid + rad)


@pytest.mark.parametrize("op", ["add", "sub", "mul", "div"])
def test_elementwise_operations_on_arrays_enclose(op):
    rng = np.random.default_rng(7)
    alo, ahi = _random_boxes(rng, 2000)
    blo, bhi = _random_boxes(rng, 2000)
    if op == "div":
        keep = (blo > 0) | (bhi < 0)
        alo, ahi, blo, bhi = alo[keep], ahi[keep], blo[keep], bhi[keep]
    x, y = _points_inside(alo, ahi, rng), _points_inside(blo, bhi, rng)
    a, b = Interval(alo, ahi), Interval(blo, bhi)
    fn = {"add": lambda u, v: u + v, "sub": lambda u, v: u - v, "mul": lambda u, v: u * v,
          "div": lambda u, v: u / v}[op]  # the same code on intervals and on exact rationals
    assert encloses(fn(a, b), np.array([fn(F(u), F(v)) for u, v in zip(x, y)], dtype=object))


def test_sum_along_an_axis_encloses():
    rng = np.random.default_rng(3)
    lo, hi = _random_boxes(rng, 600)
    lo, hi = lo.reshape(20, 30), hi.reshape(20, 30)
    x = _points_inside(lo, hi, rng)
    r = Interval(lo, hi).sum(axis=1)
    assert r.shape == (20,)
    assert encloses(r, np.array([sum(F(v) for v in row) for row in x], dtype=object))


# --- outward rounding: cases where round-to-nearest falls outside the exact result -----------
CASES = {  # name: (interval result, round-to-nearest result, exact result, width bound in ulps)
    "0.1+0.2": lambda: (Interval(0.1) + 0.2, 0.1 + 0.2, F(0.1) + F(0.2), 4),
    "0.1*3": lambda: (Interval(0.1) * 3.0, 0.1 * 3.0, F(0.1) * 3, 4),
    "1/3": lambda: (Interval(1.0) / 3.0, 1.0 / 3.0, Fraction(1, 3), 4),
    "1-1e-17": lambda: (Interval(1.0) - 1e-17, 1.0 - 1e-17, 1 - F(1e-17), 4),
    "sqr(0.1)": lambda: (Interval(0.1).sqr(), 0.1 * 0.1, F(0.1) ** 2, 4),
    "2/3-0.1": lambda: (Interval(2.0) / 3.0 - 0.1, 2.0 / 3.0 - 0.1, Fraction(2, 3) - F(0.1), 8),
    # sums and products use an a-priori error bound (about n ulps for n terms)
    "sum(0.1 x 10)": lambda: (Interval(np.full(10, 0.1)).sum(), float(np.sum(np.full(10, 0.1))), 10 * F(0.1), 32),
    "matvec": lambda: (ia.matvec([[0.1, 0.2]], Interval([1.0, 1.0])), 0.1 + 0.2, F(0.1) + F(0.2), 16),
    "cross": lambda: (ia.cross(Interval([0.1, 0.0, 0.0]), [0.0, 3.0, 0.0])[2], 0.1 * 3.0, F(0.1) * 3, 8),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_outward_rounding_where_nearest_is_outside(case):
    result, naive, exact, ulps = CASES[case]()
    assert F(naive) != exact  # round-to-nearest alone is not the exact result, so [naive, naive] misses it
    assert encloses(result, exact)
    assert np.max(result.hi - result.lo) <= ulps * math.ulp(abs(naive))  # and the enclosure is tight


def test_exp_outward_where_nearest_is_below():
    r = ia.exp(Interval(1.0))
    assert decimal.Decimal(math.e) < _exp(1.0)  # the double nearest e lies below e
    assert decimal.Decimal(float(r.lo)) <= _exp(1.0) <= decimal.Decimal(float(r.hi))


def test_point_operations_stay_within_a_few_ulps():
    rng = np.random.default_rng(11)
    x, y = rng.normal(size=1000), rng.normal(size=1000) + 5.0
    for r, v in [(Interval(x) + y, x + y), (Interval(x) * y, x * y), (Interval(x) / y, x / y),
                 (Interval(x).sqr(), x * x)]:
        ulp = np.spacing(np.abs(v)) + np.finfo(float).tiny
        assert np.all(r.hi - r.lo <= 4 * ulp)


def test_division_by_an_interval_containing_zero_raises():
    with pytest.raises(ZeroDivisionError):
        Interval(1.0) / Interval(-1.0, 1.0)


def test_invalid_bounds_rejected():
    with pytest.raises(ValueError, match="lower bound above upper"):
        Interval(2.0, 1.0)
    with pytest.raises(ValueError, match="NaN"):
        Interval(float("nan"), 1.0)
