"""LiDAR encoder: dynamic voxel feature encoder in 3D (SPEC 4.1), as OpenPCDet's DynamicVoxelVFE / mmdet3d's
DynamicVFE with cluster and voxel-centre offsets, on ``voxelize`` + ``scatter_reduce``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from unilion.autograd import checks
from unilion.autograd.scatter_reduce import gather_rows, scatter_reduce
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.voxelize import check_grid, voxelize
from unilion.model.config import ModelConfig

NORM_EPS = 1e-3  # OpenPCDet / mmdet3d VFE norms: eps 1e-3, momentum 0.01
NORM_MOMENTUM = 0.01


class LidarEncoding(NamedTuple):
    """Output of ``LidarEncoder``."""

    voxels: SparseVoxels  # features [M, C] float32, coords int32 [M, 4] (b, z, y, x) sorted by key
    point2voxel: torch.Tensor  # int64 [P]: voxel row of each input point, -1 for points dropped (out of range)


class VoxelBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over point rows that tolerates 0 or 1 rows in training (a batch with almost no points):
    those use the running statistics and leave them unchanged instead of failing / writing NaN."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] <= 1:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


class PFNLayer(nn.Module):
    """One PFN layer: Linear (no bias) -> norm -> ReLU -> scatter-max over the voxel.

    Not last: half the width per point, concatenated with the voxel max gathered back -> [P, out_channels].
    Last: the voxel max -> [M, out_channels].
    """

    def __init__(self, in_channels: int, out_channels: int, last: bool, norm: str = "batch") -> None:
        super().__init__()
        self.last = last
        units = out_channels if last else out_channels // 2
        self.linear = nn.Linear(in_channels, units, bias=False)
        if norm == "batch":
            self.norm: nn.Module = VoxelBatchNorm(units, eps=NORM_EPS, momentum=NORM_MOMENTUM)
        elif norm == "layer":
            self.norm = nn.LayerNorm(units, eps=NORM_EPS)
        else:
            raise ValueError(f"norm: expected 'batch' or 'layer', got {norm!r}")

    def forward(self, x: torch.Tensor, point2voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
        """x float [P, in]; point2voxel int64 [P] in [0, num_voxels) -> [M, out] (last) or [P, out]."""
        x = F.relu(self.norm(self.linear(x)))
        x_max = scatter_reduce(x, point2voxel, num_voxels, "max")
        if self.last:
            return x_max
        return torch.cat([x, gather_rows(x_max, point2voxel)], dim=1)


class LidarEncoder(nn.Module):
    """Dynamic VFE in 3D: points -> LiDAR voxels.

    Per kept point: its first ``in_channels`` features (x, y, z, intensity, dt), the offset of (x, y, z) to the
    mean of its voxel's points, and the offset to its voxel's centre (in_channels + 6 values) -> PFN layers of
    ``num_filters`` widths (all but the last concatenate the voxel max to the per-point half) -> voxel features
    [M, num_filters[-1]].
    """

    def __init__(self, point_range: Sequence[float], voxel_size: Sequence[float], in_channels: int = 5,
                 num_filters: Sequence[int] = (128, 128), norm: str = "batch") -> None:
        super().__init__()
        self.point_range, self.voxel_size, self.spatial_shape = check_grid(point_range, voxel_size)
        checks.positive_int("in_channels", in_channels)
        if in_channels < 3:
            raise ValueError(f"in_channels: expected at least x, y, z (3), got {in_channels}")
        if not num_filters:
            raise ValueError("num_filters: expected at least one PFN layer")
        self.in_channels = in_channels
        widths = [in_channels + 6, *num_filters]
        self.pfn_layers = nn.ModuleList(
            PFNLayer(widths[i], widths[i + 1], last=i == len(num_filters) - 1, norm=norm)
            for i in range(len(num_filters)))
        self.out_channels = int(num_filters[-1])
        # centre of voxel (x, y, z) = range_min + (index + 0.5) * size
        self.register_buffer("_range_min", torch.tensor(self.point_range[:3]), persistent=False)
        self.register_buffer("_size", torch.tensor(self.voxel_size), persistent=False)

    @classmethod
    def from_config(cls, config: ModelConfig) -> LidarEncoder:
        """From a ``ModelConfig`` (uses ``grid`` and ``lidar``)."""
        grid, lidar = config.grid, config.lidar
        return cls(grid.point_range, grid.voxel_size, lidar.in_channels, lidar.num_filters, lidar.norm)

    def point_features(self, points: torch.Tensor, point2voxel: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """The PFN input [P', in_channels + 6] for kept points (point2voxel >= 0, int64 [P'])."""
        xyz = points[:, :3]
        mean = scatter_reduce(xyz, point2voxel, coords.shape[0], "mean")
        centre = (coords[:, [3, 2, 1]].to(xyz.dtype) + 0.5) * self._size + self._range_min  # (x, y, z) order
        return torch.cat([points[:, : self.in_channels], xyz - gather_rows(mean, point2voxel),
                          xyz - gather_rows(centre, point2voxel)], dim=1)

    def forward(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> LidarEncoding:
        """points float [P, >= in_channels] (x, y, z, intensity, dt, ...); batch_idx int [P] in [0, batch_size).

        Points outside the range (or not finite) are dropped. Returns the voxels (``out_channels`` features in
        the parameters' dtype, coords sorted by key, spatial_shape (Z, Y, X), batch_size) and point2voxel.
        """
        checks.tensor("points", points, ndim=2, dtypes=(torch.float32, torch.float64))
        if points.shape[1] < self.in_channels:
            raise ValueError(f"points: expected at least {self.in_channels} columns, got shape {tuple(points.shape)}")
        checks.tensor("batch_idx", batch_idx, ndim=1, dtypes=checks.INDEX_DTYPES, shape=(points.shape[0],))
        checks.positive_int("batch_size", batch_size)
        if points.shape[0] and int(batch_idx.max()) >= batch_size:
            raise ValueError(f"batch_idx: entries must lie in [0, {batch_size})")
        vox = voxelize(points, batch_idx, self.point_range, self.voxel_size)
        keep = vox.point2voxel >= 0
        dtype = self.pfn_layers[0].linear.weight.dtype
        kept = points[keep].to(dtype)
        index = vox.point2voxel[keep]
        num_voxels = vox.coords.shape[0]
        x = self.point_features(kept, index, vox.coords)
        for layer in self.pfn_layers:
            x = layer(x, index, num_voxels)
        voxels = SparseVoxels(x, vox.coords, self.spatial_shape, batch_size, validate=False)
        return LidarEncoding(voxels, vox.point2voxel)
