"""Learned absolute position embedding of sparse voxels (UniLION / LION block, SPEC 4.5).

Each voxel's (x, y, z) is normalised over the current grid (Z, Y, X) to [-pi, pi) — (c - S/2) / S * 2 pi,
as the authors' code does at every resolution (normalised by the grid, not the window) — and fed through
an MLP: Linear(3, dim) -> BatchNorm1d -> ReLU -> Linear(dim, dim). The block adds it to the features.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from unilion.autograd.sparse_voxels import SparseVoxels


def normalized_positions(voxels: SparseVoxels, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(x, y, z) of every voxel scaled to [-pi, pi) over ``voxels.spatial_shape``: float [N, 3]."""
    z_size, y_size, x_size = voxels.spatial_shape
    c = voxels.coords.to(dtype)
    sizes = torch.tensor((x_size, y_size, z_size), dtype=dtype, device=c.device)
    xyz = c[:, [3, 2, 1]]
    return (xyz - sizes / 2) / sizes * (2 * math.pi)


class PositionEmbedding(nn.Module):
    """MLP of the normalised voxel position: SparseVoxels (N voxels) -> float [N, dim] (the features' dtype).

    ``norm="batch"`` (the authors' choice) or ``"layer"`` (per-voxel, so training batches stay independent).
    With batch norm in training mode and fewer than 2 voxels (no batch statistics) the running statistics
    are used instead of raising.
    """

    def __init__(self, dim: int, in_channels: int = 3, norm: str = "batch") -> None:
        super().__init__()
        if norm not in ("batch", "layer"):
            raise ValueError(f"norm: expected 'batch' or 'layer', got {norm!r}")
        self.dim, self.in_channels = dim, in_channels
        self.fc1 = nn.Linear(in_channels, dim)
        self.norm = nn.BatchNorm1d(dim) if norm == "batch" else nn.LayerNorm(dim)
        self.fc2 = nn.Linear(dim, dim)

    def embed(self, positions: torch.Tensor) -> torch.Tensor:
        """positions float [N, in_channels] -> [N, dim]."""
        h = self.fc1(positions)
        if isinstance(self.norm, nn.BatchNorm1d) and self.training and h.shape[0] < 2:
            n = self.norm
            h = F.batch_norm(h, n.running_mean, n.running_var, n.weight, n.bias, False, 0.0, n.eps)
        else:
            h = self.norm(h)
        return self.fc2(F.relu(h))

    def forward(self, voxels: SparseVoxels) -> torch.Tensor:
        pos = normalized_positions(voxels, dtype=self.fc1.weight.dtype)
        return self.embed(pos).to(voxels.features.dtype)
