"""The fixed target grids: the BEV map grid (LiDAR frame) and the occupancy grid (ego frame, Occ3D)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """An axis-aligned regular grid: cell i along an axis spans ``[low + i*step, low + (i+1)*step)`` m."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    step: tuple[float, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        """Cells per axis, in the order of ``low``."""
        return tuple(int(round((h - lo) / s)) for lo, h, s in zip(self.low, self.high, self.step))

    def centers(self, axis: int) -> np.ndarray:
        """Cell-centre coordinates along ``axis``: float64 [shape[axis]], metres."""
        n = self.shape[axis]
        return self.low[axis] + (np.arange(n) + 0.5) * self.step[axis]

    def index(self, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell index of points ``coords`` [..., ndim] (metres): (int64 [..., ndim], bool [...] inside)."""
        low = np.asarray(self.low)
        step = np.asarray(self.step)
        idx = np.floor((coords - low) / step).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)
        return idx, inside


MAP_GRID = Grid(low=(-50.0, -50.0), high=(50.0, 50.0), step=(0.5, 0.5))
"""BEV map grid, axes (x, y) in the key frame's LiDAR frame: 200 × 200 cells of 0.5 m over [-50, 50] m.

``Sample.map_masks[c, iy, ix]`` (row = y, column = x, as the nuScenes map API rasterises and as our dense
BEV tensors [C, Y, X] are laid out) covers the cell centred at x = -49.75 + 0.5·ix, y = -49.75 + 0.5·iy.
Row 0 is y = -49.75 m (in the nuScenes LiDAR frame y points forward, so row 0 is behind the ego); shown as
an image without flipping, forward points down. BEVFusion's ``gt_masks_bev`` is ``map_masks.transpose(0, 2, 1)``.
"""

OCC_GRID = Grid(low=(-40.0, -40.0, -1.0), high=(40.0, 40.0, 5.4), step=(0.4, 0.4, 0.4))
"""Occupancy grid, axes (x, y, z) in the key frame's EGO frame (x forward, y left, z up, origin on the
ground under the rear axle), as Occ3D-nuScenes defines it: 200 × 200 × 16 voxels of 0.4 m over
[-40, 40] × [-40, 40] × [-1, 5.4] m. ``Sample.occupancy[ix, iy, iz]`` (Occ3D's array order) covers the
voxel centred at x = -39.8 + 0.4·ix, y = -39.8 + 0.4·iy, z = -0.8 + 0.4·iz (ego frame). A LiDAR-frame
point p (homogeneous) lies at ``Sample.lidar2ego @ p`` in this frame.
"""
