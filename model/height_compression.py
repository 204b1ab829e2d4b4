"""Height compression: sparse voxels -> dense BEV map with the Z axis folded into channels (OpenPCDet's
HeightCompression / LION's PointPillarScatter3d)."""

from __future__ import annotations

import torch
from torch import nn

from unilion.autograd.sparse_voxels import SparseVoxels


class HeightCompression(nn.Module):
    """SparseVoxels (features [N, C], spatial_shape (Z, Y, X)) -> dense float (B, C * Z, Y, X).

    Channel ``c * Z + z`` holds feature c of height z (the dense (B, C, Z, Y, X) volume viewed as
    (B, C * Z, Y, X)); cells without a voxel are zero. ``num_channels`` / ``num_z``, when given, are checked.
    Coords must be unique (every voxel op returns them so). Differentiable in the features.
    """

    def __init__(self, num_channels: int | None = None, num_z: int | None = None) -> None:
        super().__init__()
        self.num_channels, self.num_z = num_channels, num_z

    @property
    def out_channels(self) -> int | None:
        return None if self.num_channels is None or self.num_z is None else self.num_channels * self.num_z

    def forward(self, voxels: SparseVoxels) -> torch.Tensor:
        z_size, y_size, x_size = voxels.spatial_shape
        channels = voxels.num_channels
        if self.num_channels is not None and channels != self.num_channels:
            raise ValueError(f"voxels: expected {self.num_channels} channels, got {channels}")
        if self.num_z is not None and z_size != self.num_z:
            raise ValueError(f"voxels: expected Z = {self.num_z}, got spatial_shape {voxels.spatial_shape}")
        batch = voxels.batch_size
        coords = voxels.coords.long()
        cell = (coords[:, 1] * y_size + coords[:, 2]) * x_size + coords[:, 3]  # z-major position in the sample
        dense = voxels.features.new_zeros(batch, channels, z_size * y_size * x_size)
        dense[coords[:, 0], :, cell] = voxels.features  # indexed rows are [N, C]; no transposed copy
        return dense.view(batch, channels * z_size, y_size, x_size)  # (B, C, Z, Y, X) as (B, C*Z, Y, X)
