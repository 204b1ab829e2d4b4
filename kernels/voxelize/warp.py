"""Warp dynamic voxelization: per-point keys in one kernel, then the Warp hash unique."""

from __future__ import annotations

from typing import Any

import torch

from unilion.kernels import warp_common as wc
from unilion.kernels.hash_unique.warp import unique_coords

wp = wc.wp


@wp.kernel
def point_keys_kernel(points: wp.array2d(dtype=Any), batch_idx: wp.array(dtype=Any), low: Any, size: Any,
                      upper: Any, shape_xyz: wp.vec3l, keys: wp.array(dtype=wp.int64)):
    i = wp.tid()
    zero = type(low[0])(0.0)
    valid = int(1)
    cell = wp.vec3l()
    for axis in range(3):
        f = wp.floor((points[i, axis] - low[axis]) / size[axis])
        if f >= zero and f < upper[axis]:  # False for NaN and Inf
            cell[axis] = wp.int64(f)
        else:
            valid = 0
    key = wp.int64(-1)
    if valid == 1:
        b = wp.int64(batch_idx[i])
        key = ((b * shape_xyz[2] + cell[2]) * shape_xyz[1] + cell[1]) * shape_xyz[0] + cell[0]
    keys[i] = key


def _vec3(dtype: torch.dtype) -> Any:
    return wp.vec3d if dtype == torch.float64 else wp.vec3


def point_keys(points: torch.Tensor, batch_idx: torch.Tensor, range_min: tuple[float, float, float],
               voxel_size: tuple[float, float, float], spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """Voxel key per point, int64 [P] (-1 dropped); see the reference for the exact rule."""
    z_size, y_size, x_size = spatial_shape
    vec = _vec3(points.dtype)
    keys = torch.empty(points.shape[0], dtype=torch.int64, device=points.device)
    wc.launch(point_keys_kernel, points.shape[0],
              [wc.karg(points), wc.karg(batch_idx), wc.vector(vec, *range_min), wc.vector(vec, *voxel_size),
               wc.vector(vec, x_size, y_size, z_size), wc.vector(wp.vec3l, x_size, y_size, z_size), wc.karg(keys)],
              points)
    return keys


def voxelize(points: torch.Tensor, batch_idx: torch.Tensor, range_min: tuple[float, float, float],
             voxel_size: tuple[float, float, float], spatial_shape: tuple[int, int, int]
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (coords int32 [M, 4] sorted by key, point2voxel int64 [P] (-1 dropped), counts int32 [M])."""
    z_size, y_size, x_size = spatial_shape
    keys = point_keys(points, batch_idx, range_min, voxel_size, spatial_shape)
    batch_bound = int(batch_idx.max()) + 1 if batch_idx.shape[0] else 1
    return unique_coords(keys, batch_bound * z_size * y_size * x_size - 1, wc.vector(wp.vec3l, x_size, y_size, z_size))
