"""3D sparse window partition (sort and group) for the linear group RNN, and its differentiable gather/scatter."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from unilion.autograd import checks
from unilion.autograd.scatter_reduce import gather_rows
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.kernels import current_backend, kernel

ORDERS = ("x", "y")


@dataclass(frozen=True)
class WindowPartition:
    """Index maps of one partition. gather_* [groups * G] int64; scatter_* [N] int64."""

    group_size: int
    gather_x: torch.Tensor
    scatter_x: torch.Tensor
    gather_y: torch.Tensor
    scatter_y: torch.Tensor
    backend: str

    def num_groups(self, order: str = "x") -> int:
        return self._maps(order)[0].shape[0] // self.group_size

    def _maps(self, order: str) -> tuple[torch.Tensor, torch.Tensor]:
        checks.choice("order", order, ORDERS)
        return (self.gather_x, self.scatter_x) if order == "x" else (self.gather_y, self.scatter_y)

    def group(self, features: torch.Tensor, order: str = "x") -> torch.Tensor:
        """features [N, C] -> [groups, G, C] in the X or Y order (padded slots repeat own-sample voxels)."""
        gather, scatter = self._maps(order)
        checks.tensor("features", features, ndim=2, dtypes=checks.FLOAT_DTYPES, shape=(scatter.shape[0], None))
        rows = gather_rows(features, gather, backend=self.backend)
        return rows.view(-1, self.group_size, features.shape[1])

    def ungroup(self, grouped: torch.Tensor, order: str = "x") -> torch.Tensor:
        """[groups, G, C] -> [N, C]: each real voxel takes its own slot; padded copies are dropped."""
        gather, scatter = self._maps(order)
        checks.tensor("grouped", grouped, ndim=3, dtypes=checks.FLOAT_DTYPES,
                      shape=(gather.shape[0] // self.group_size, self.group_size, None))
        return gather_rows(grouped.reshape(-1, grouped.shape[2]), scatter, backend=self.backend)


def window_partition(voxels: SparseVoxels, window_shape: Sequence[int], group_size: int, shifted: bool = False,
                     *, backend: str | None = None) -> WindowPartition:
    """Partition ``voxels`` into windows ``window_shape`` (sx, sy, sz), optionally shifted by half a window,
    sort them in X and Y order and cut each sample's sequence into groups of ``group_size``."""
    if not isinstance(voxels, SparseVoxels):
        raise TypeError(f"voxels: expected SparseVoxels, got {type(voxels).__name__}")
    window_shape = checks.int_tuple("window_shape", window_shape, 3)
    checks.positive_int("group_size", group_size)
    name = current_backend(backend)
    maps = kernel("window_partition", "window_partition", name)(
        voxels.coords.contiguous(), voxels.spatial_shape, voxels.batch_size, window_shape, group_size,
        bool(shifted))
    return WindowPartition(group_size, *maps, backend=name)
