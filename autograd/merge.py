"""Scatter-merge of sparse voxels (modality/temporal merging, down-sampling) and its inverse, ``expand``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from unilion.autograd import checks
from unilion.autograd.scatter_reduce import REDUCTIONS, gather_rows, scatter_reduce
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.kernels import current_backend, kernel
from unilion.kernels.keys import merged_shape


class Merged(NamedTuple):
    voxels: SparseVoxels  # unique coords (sorted by key) on the merged grid, merged features
    inverse: torch.Tensor  # int64 [N]: row of ``voxels`` each input voxel went to
    counts: torch.Tensor  # int32 [M]: input voxels per merged voxel


def merge(voxels: SparseVoxels, downscale: Sequence[int] = (1, 1, 1), reduce: str = "sum", *,
          backend: str | None = None) -> Merged:
    """Merge voxels that share a coordinate after floor-dividing (x, y, z) by ``downscale`` (sx, sy, sz).

    The merged grid is ceil(shape / scale). Features merge by ``sum`` | ``mean`` | ``max``,
    differentiably. With downscale (1, 1, 1) this sums duplicates (e.g. concatenated modalities).
    """
    if not isinstance(voxels, SparseVoxels):
        raise TypeError(f"voxels: expected SparseVoxels, got {type(voxels).__name__}")
    downscale = checks.int_tuple("downscale", downscale, 3)
    checks.choice("reduce", reduce, REDUCTIONS)
    name = current_backend(backend)
    coords, inverse, counts = kernel("merge", "merge_coords", name)(
        voxels.coords.contiguous(), voxels.spatial_shape, downscale)
    features = scatter_reduce(voxels.features, inverse, coords.shape[0], reduce, backend=name)
    out = SparseVoxels(features, coords, merged_shape(voxels.spatial_shape, downscale), voxels.batch_size,
                       validate=False)
    return Merged(out, inverse, counts)


def expand(features: torch.Tensor, inverse: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """Voxel expanding: ``features[inverse]`` — low-resolution features [M, C] back to the N fine voxels
    that ``merge`` mapped through ``inverse`` [N]. Differentiable (the gradient sums per merged voxel)."""
    return gather_rows(features, inverse, backend=backend)
