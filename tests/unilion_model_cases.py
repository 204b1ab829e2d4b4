"""Seeded sparse-voxel inputs and helpers for the UniLION layer / block / backbone tests."""

from __future__ import annotations

from collections.abc import Sequence

import torch

import unilion.autograd as ua


def random_voxels(counts: Sequence[int], shape: tuple[int, int, int], channels: int, seed: int,
                  sort: bool = True) -> ua.SparseVoxels:
    """Unique voxels, ``counts[b]`` of them in sample b (batch_size = len(counts)), uniform in ``shape`` (Z, Y, X),
    features N(0, 1); sorted by key if ``sort``."""
    g = torch.Generator().manual_seed(seed)
    cells = shape[0] * shape[1] * shape[2]
    parts = []
    for b, n in enumerate(counts):
        flat = torch.randperm(cells, generator=g)[:n]
        z, rest = flat // (shape[1] * shape[2]), flat % (shape[1] * shape[2])
        parts.append(torch.stack((torch.full_like(flat, b), z, rest // shape[2], rest % shape[2]), 1))
    coords = torch.cat(parts).to(torch.int32) if parts else torch.zeros(0, 4, dtype=torch.int32)
    if sort:
        keys = ((coords[:, 0].long() * shape[0] + coords[:, 1]) * shape[1] + coords[:, 2]) * shape[2] + coords[:, 3]
        coords = coords[torch.argsort(keys)]
    features = torch.randn(coords.shape[0], channels, generator=g)
    return ua.SparseVoxels(features, coords, shape, len(counts))


def sample(voxels: ua.SparseVoxels, b: int, batch_size: int = 1, new_index: int = 0) -> ua.SparseVoxels:
    """Sample ``b`` of ``voxels`` alone, as sample ``new_index`` of a batch of ``batch_size``."""
    mask = voxels.coords[:, 0] == b
    coords = voxels.coords[mask].clone()
    coords[:, 0] = new_index
    return ua.SparseVoxels(voxels.features[mask], coords, voxels.spatial_shape, batch_size)


def concat(*parts: ua.SparseVoxels) -> ua.SparseVoxels:
    """Concatenate voxels of the same grid (batch ids kept; batch_size = the largest)."""
    return ua.SparseVoxels(torch.cat([p.features for p in parts]), torch.cat([p.coords for p in parts]),
                           parts[0].spatial_shape, max(p.batch_size for p in parts))


def is_sorted_unique(voxels: ua.SparseVoxels) -> bool:
    keys = voxels.keys()
    return bool((keys[1:] > keys[:-1]).all())
