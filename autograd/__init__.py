"""Differentiable functional API over the kernel backends (one ``torch.autograd.Function`` per op)."""

from unilion.autograd.camera_geometry import perturb_extrinsics
from unilion.autograd.camera_lift import camera_lift, project_points_to_cameras
from unilion.autograd.mamba_inner import mamba_inner_fn
from unilion.autograd.merge import Merged, expand, merge
from unilion.autograd.scatter_reduce import gather_rows, scatter_reduce
from unilion.autograd.selective_scan import selective_scan_fn
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.subm_conv import KernelMap, kernel_map, subm_conv3d, weight_from_spconv
from unilion.autograd.voxelize import Voxelization, grid_shape, voxelize
from unilion.autograd.window_partition import WindowPartition, window_partition
from unilion.kernels import use_backend

__all__ = [
    "KernelMap", "Merged", "SparseVoxels", "Voxelization", "WindowPartition", "camera_lift", "expand",
    "gather_rows", "grid_shape", "kernel_map", "mamba_inner_fn", "merge", "perturb_extrinsics", "project_points_to_cameras",
    "scatter_reduce", "selective_scan_fn", "subm_conv3d", "use_backend", "voxelize", "weight_from_spconv",
    "window_partition",
]
