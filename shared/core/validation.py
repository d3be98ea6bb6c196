"""Generic input validation: each helper checks one value of a parsed JSON document and raises
InputError naming where it is (``where``) and why, or returns the value as the core uses it."""
from __future__ import annotations

import math
import warnings

import numpy as np

from shared.core.errors import InputError


def check_keys(data, allowed, where):
    if not isinstance(data, dict):
        raise InputError(where, "must be an object")
    extra = set(data) - set(allowed)
    if extra:
        raise InputError(where, f"unknown field(s) {sorted(extra)}; allowed: {sorted(allowed)}")


def nonneg(v, where):
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
        raise InputError(where, f"must be a finite non-negative number, got {v!r}")
    return float(v)


def number(v, where, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(where, f"must be a finite number, got {v!r}")
    if nonneg and v < 0:
        raise InputError(where, f"must not be negative, got {v!r}")
    return float(v)


def check_pose(pose, where: str) -> np.ndarray:
    """A 4x4 homogeneous transform with a proper rotation."""
    try:
        T = np.asarray(pose, dtype=float)
    except (TypeError, ValueError):
        raise InputError(where, "pose must be a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(where, f"pose must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(where, "pose last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(where, "pose is not a rotation (rotation block not orthonormal with det +1)")
    return T


def check_inertia(inertia: np.ndarray, where: str, triangle: str = "error") -> None:
    """Physical consistency at the nominal value: symmetric, PSD, triangle inequalities.

    ``triangle="warn"`` only warns on a triangle-inequality violation: the shipped IMPROV data has
    one such body (module '7'), and what must be physical is the merged link, checked strictly."""
    I = np.asarray(inertia, dtype=float)
    scale = max(float(np.abs(I).max()), 1e-12)
    if not np.allclose(I, I.T, atol=1e-9 * scale + 1e-15):
        raise InputError(where, "inertia tensor is not symmetric")
    ev = np.linalg.eigvalsh(I)
    tol = 1e-9 * scale
    if ev[0] < -tol:
        raise InputError(where, f"inertia not physically consistent: negative principal moment {ev[0]:.6g}")
    a, b, c = ev
    if a + b < c - tol:
        msg = (f"inertia not physically consistent: principal moments {a:.6g}, {b:.6g}, {c:.6g} "
               "violate the triangle inequality")
        if triangle != "warn":
            raise InputError(where, msg)
        warnings.warn(f"{where}: {msg}; accepted if the merged link is consistent", stacklevel=2)
