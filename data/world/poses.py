"""Level rigid poses as 4 × 4 matrices."""

from __future__ import annotations

import numpy as np


def pose_matrix(xy: np.ndarray, yaw: float, z: float = 0.0) -> np.ndarray:
    """float64 [4, 4] of a level pose: rotation ``yaw`` about z, translation (x, y, z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = (xy[0], xy[1], z)
    return t


def rigid_inverse(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``t`` [..., 4, 4]: (R, p) → (Rᵀ, -Rᵀp)."""
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
