"""Taichi dynamic voxelization: per-point keys in the points' own float dtype, then a sort-based unique."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti
import torch

from unilion.kernels import taichi_runtime
from unilion.kernels.hash_unique.taichi import decode_keys, unique_keys


@ti.kernel
def _point_keys(points: ti.types.ndarray(ndim=2), batch_idx: ti.types.ndarray(ndim=1),
                grid: ti.types.ndarray(ndim=2), keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
                z_size: ti.i64, y_size: ti.i64, x_size: ti.i64):
    # grid [3, 3] in the points' dtype: rows low, size, upper; columns x, y, z. Keeping every operand in that
    # dtype makes floor((p - low) / size) round exactly as the reference does.
    for i in range(points.shape[0]):
        valid = True
        cell = ti.Vector([0, 0, 0], dt=ti.i64)
        for a in ti.static(range(3)):
            c = ti.floor((points[i, a] - grid[0, a]) / grid[1, a])
            inside = c >= 0 and c < grid[2, a]  # False for NaN / Inf
            valid = valid and inside
            if inside:
                cell[a] = ti.cast(c, ti.i64)  # cast only in range: NaN / Inf to int is undefined
        key = ti.cast(-1, ti.i64)
        if valid:
            key = ((ti.cast(batch_idx[i], ti.i64) * z_size + cell[2]) * y_size + cell[1]) * x_size + cell[0]
        keys[i] = key


def point_keys(points: torch.Tensor, batch_idx: torch.Tensor, range_min: tuple[float, float, float],
               voxel_size: tuple[float, float, float], spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """Voxel key of each point, int64 [P]; -1 where the point is out of range or not finite.

    points float32/float64 [P, F] (x, y, z first); batch_idx int [P] (>= 0); range_min, voxel_size in
    (x, y, z); spatial_shape (Z, Y, X). Voxel index per axis = floor((p - min) / size), kept if in [0, size).
    """
    keys = torch.empty(points.shape[0], dtype=torch.int64, device=points.device)
    if points.shape[0] == 0:
        return keys
    z_size, y_size, x_size = spatial_shape
    grid = torch.tensor((range_min, voxel_size, (x_size, y_size, z_size)), dtype=points.dtype, device=points.device)
    with taichi_runtime.on_device(points):
        _point_keys(points.detach().contiguous(), batch_idx.contiguous(), grid, keys, z_size, y_size, x_size)
    return keys


def voxelize(points: torch.Tensor, batch_idx: torch.Tensor, range_min: tuple[float, float, float],
             voxel_size: tuple[float, float, float], spatial_shape: tuple[int, int, int]
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (coords int32 [M, 4] (b, z, y, x) sorted by key, point2voxel int64 [P] (-1 dropped), counts int32 [M])."""
    keys = point_keys(points, batch_idx, range_min, voxel_size, spatial_shape)
    unique, point2voxel, counts = unique_keys(keys)
    return decode_keys(unique, spatial_shape), point2voxel, counts
