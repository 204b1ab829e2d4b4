"""Dynamic voxelization (voxel hashing): points -> sparse voxel coords, point->voxel map and counts."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from unilion.autograd import checks
from unilion.kernels import current_backend, kernel


class Voxelization(NamedTuple):
    coords: torch.Tensor  # int32 [M, 4] (b, z, y, x), sorted by linear key
    point2voxel: torch.Tensor  # int64 [P], -1 for dropped points (out of range, NaN, Inf)
    counts: torch.Tensor  # int32 [M] points per voxel
    spatial_shape: tuple[int, int, int]  # (Z, Y, X)

    @property
    def num_dropped(self) -> int:
        return int((self.point2voxel < 0).sum())


def grid_shape(point_range: tuple[float, ...], voxel_size: tuple[float, ...]) -> tuple[int, int, int]:
    """(Z, Y, X) of a range (x0, y0, z0, x1, y1, z1) cut into voxels (vx, vy, vz), as OpenPCDet rounds it."""
    x0, y0, z0, x1, y1, z1 = point_range
    vx, vy, vz = voxel_size
    return (round((z1 - z0) / vz), round((y1 - y0) / vy), round((x1 - x0) / vx))


def check_grid(point_range: object, voxel_size: object
               ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, int, int]]:
    """Validated (point_range, voxel_size) and the grid (Z, Y, X) they make."""
    point_range = checks.float_tuple("point_range", point_range, 6)
    voxel_size = checks.float_tuple("voxel_size", voxel_size, 3, positive=True)
    if any(hi <= lo for lo, hi in zip(point_range[:3], point_range[3:])):
        raise ValueError(f"point_range: expected (x0, y0, z0, x1, y1, z1) with x1 > x0 etc., got {point_range}")
    shape = grid_shape(point_range, voxel_size)
    if min(shape) < 1:
        raise ValueError(f"voxel_size: larger than the range, grid would be {shape}")
    return point_range, voxel_size, shape


def voxelize(points: torch.Tensor, batch_idx: torch.Tensor, point_range: Sequence[float],
             voxel_size: Sequence[float], *, backend: str | None = None) -> Voxelization:
    """Voxelize a batch of points.

    points float32/float64 [P, F] (x, y, z, ... in metres); batch_idx int [P] (>= 0, any order, gaps
    allowed); point_range (x0, y0, z0, x1, y1, z1), half-open; voxel_size (vx, vy, vz) > 0.
    Not differentiable: pool point features with ``scatter_reduce(features, point2voxel, M, ...)``.
    """
    checks.tensor("points", points, ndim=2, dtypes=(torch.float32, torch.float64))
    if points.shape[1] < 3:
        raise ValueError(f"points: expected at least 3 columns (x, y, z), got shape {tuple(points.shape)}")
    checks.tensor("batch_idx", batch_idx, ndim=1, dtypes=checks.INDEX_DTYPES, shape=(points.shape[0],))
    checks.same_device([("points", points), ("batch_idx", batch_idx)])
    point_range, voxel_size, shape = check_grid(point_range, voxel_size)
    if points.shape[0] and int(batch_idx.min()) < 0:
        raise ValueError("batch_idx: entries must be >= 0")
    coords, point2voxel, counts = kernel("voxelize", "voxelize", current_backend(backend))(
        points.contiguous(), batch_idx.contiguous(), point_range[:3], voxel_size, shape)
    return Voxelization(coords, point2voxel, counts, shape)
