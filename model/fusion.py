"""Multi-modal and temporal voxel fusion (SPEC 2, paper §3 "Unified Feature Representation"): the LiDAR, camera
and temporal voxels of a frame are concatenated as tokens and merged (features of voxels at the same site are
summed); no other fusion module."""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch

from unilion.autograd.merge import merge
from unilion.autograd.sparse_voxels import SparseVoxels


class FusedVoxels(NamedTuple):
    """Output of ``fuse_voxels``."""

    voxels: SparseVoxels  # unique sites, sorted by key; features = sum over the inputs at the site
    inverse: torch.Tensor  # int64 [sum N_i]: merged row of each input row (inputs in the mapping's order)
    counts: dict[str, int]  # input voxels per modality, and "merged"


def fuse_voxels(parts: Mapping[str, SparseVoxels | None]) -> FusedVoxels:
    """Concatenate the voxels of ``parts`` (name -> voxels, None = modality off) and sum duplicate sites.

    Every part must share spatial_shape, channels and dtype; the batch size is the largest. At least one part
    must be given (it may hold 0 voxels).
    """
    given = {name: v for name, v in parts.items() if v is not None}
    if not given:
        raise ValueError("parts: expected at least one set of voxels")
    first = next(iter(given.values()))
    for name, v in given.items():
        if tuple(v.spatial_shape) != tuple(first.spatial_shape):
            raise ValueError(f"{name}: spatial_shape {v.spatial_shape} differs from {first.spatial_shape}")
        if v.num_channels != first.num_channels or v.features.dtype != first.features.dtype:
            raise ValueError(f"{name}: features {v.num_channels} x {v.features.dtype} differ from "
                             f"{first.num_channels} x {first.features.dtype}")
    batch = max(v.batch_size for v in given.values())
    cat = SparseVoxels(torch.cat([v.features for v in given.values()]), torch.cat([v.coords for v in given.values()]),
                       first.spatial_shape, batch, validate=False)
    merged = merge(cat, (1, 1, 1), "sum")
    counts = {name: (v.num_voxels if v is not None else 0) for name, v in parts.items()}
    counts["merged"] = merged.voxels.num_voxels
    return FusedVoxels(merged.voxels, merged.inverse, counts)
