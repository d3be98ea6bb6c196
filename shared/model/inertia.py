"""The 10 standard inertial parameters of a rigid body in a frame (m, m·c, the inertia about the
frame origin), in Pinocchio's order; used to merge bodies into links (shared.model.robot) and fixed URDF
links into one body (shared.model.urdf_library)."""
from __future__ import annotations

import numpy as np

# Pinocchio's toDynamicParameters order: m, m·c (3), I about the frame origin (xx, xy, yy, xz, yz, zz)
INERTIA_ORDER = ((0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2))


def standard_parameters(T: np.ndarray, mass: float, com: np.ndarray, inertia_com: np.ndarray) -> np.ndarray:
    """The 10 standard parameters of a body placed at ``T`` in the link frame (point version)."""
    R, p = T[:3, :3], T[:3, 3]
    c = R @ com + p
    I = R @ inertia_com @ R.T + mass * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
    return np.concatenate([[mass], mass * c, [I[i, j] for i, j in INERTIA_ORDER]])
