"""LiDAR sweeps of a scene and how a key frame's point cloud is assembled from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .poses import rigid_inverse


@dataclass
class Sweep:
    """One LiDAR revolution: points float32 [P, 4] (x, y, z, intensity) in its own LiDAR frame, its pose
    ``lidar2global`` float64 [4, 4] and time (µs)."""

    points: np.ndarray
    lidar2global: np.ndarray
    timestamp: int


def assemble_points(sweeps: list[Sweep], key_lidar2global: np.ndarray, key_timestamp: int) -> np.ndarray:
    """float32 [P, 5] (x, y, z, intensity, Δt s): ``sweeps`` (key sweep first) moved into the key LiDAR frame,
    Δt = key time − sweep time. Every data path calls this, so cached and fresh samples are bit-identical."""
    global2key = rigid_inverse(key_lidar2global)
    out = np.empty((sum(sw.points.shape[0] for sw in sweeps), 5), np.float32)
    row = 0
    for sw in sweeps:
        t = global2key @ sw.lidar2global
        end = row + sw.points.shape[0]
        # float64 arithmetic, one rounding to float32 (written in place: no float64 [P, 5] intermediate)
        out[row:end, :3] = sw.points[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        out[row:end, 3] = sw.points[:, 3]
        out[row:end, 4] = (key_timestamp - sw.timestamp) / 1e6
        row = end
    return out
