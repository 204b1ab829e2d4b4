"""Differentiable functional API over the kernel backends (one ``torch.autograd.Function`` per op)."""

from unilion.autograd.merge import Merged, expand, merge
from unilion.autograd.scatter_reduce import gather_rows, scatter_reduce
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.voxelize import Voxelization, grid_shape, voxelize
from unilion.autograd.window_partition import WindowPartition, window_partition
from unilion.kernels import use_backend

__all__ = [
    "Merged", "SparseVoxels", "Voxelization", "WindowPartition", "expand", "gather_rows", "grid_shape",
    "merge", "scatter_reduce", "use_backend", "voxelize", "window_partition",
]
