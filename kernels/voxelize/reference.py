"""Reference dynamic voxelization in plain PyTorch."""

from __future__ import annotations

import torch

from unilion.kernels.hash_unique.reference import unique_keys
from unilion.kernels.keys import decode_keys


def point_keys(points: torch.Tensor, batch_idx: torch.Tensor, range_min: tuple[float, float, float],
               voxel_size: tuple[float, float, float], spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """Voxel key of each point, int64 [P]; -1 where the point is out of range or not finite.

    points float [P, F] (x, y, z first); batch_idx int [P] (>= 0); range_min, voxel_size in (x, y, z);
    spatial_shape (Z, Y, X). Voxel index per axis = floor((p - min) / size), kept if in [0, size).
    """
    z_size, y_size, x_size = spatial_shape
    xyz = points[:, :3]
    low = torch.tensor(range_min, dtype=points.dtype, device=points.device)
    size = torch.tensor(voxel_size, dtype=points.dtype, device=points.device)
    cell = torch.floor((xyz - low) / size)
    upper = torch.tensor((x_size, y_size, z_size), dtype=points.dtype, device=points.device)
    valid = ((cell >= 0) & (cell < upper)).all(dim=1)  # False for NaN/Inf too
    cell = torch.where(valid[:, None], cell, torch.zeros_like(cell)).long()
    x, y, z = cell.unbind(dim=1)
    keys = ((batch_idx.long() * z_size + z) * y_size + y) * x_size + x
    return torch.where(valid, keys, torch.full_like(keys, -1))


def voxelize(points: torch.Tensor, batch_idx: torch.Tensor, range_min: tuple[float, float, float],
             voxel_size: tuple[float, float, float], spatial_shape: tuple[int, int, int]
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (coords int32 [M, 4] (b, z, y, x) sorted by key, point2voxel int64 [P] (-1 dropped), counts int32 [M])."""
    keys = point_keys(points, batch_idx, range_min, voxel_size, spatial_shape)
    unique, point2voxel, counts = unique_keys(keys)
    return decode_keys(unique, spatial_shape), point2voxel, counts
