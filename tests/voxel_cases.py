"""Seeded random inputs for the voxel-op tests."""

from __future__ import annotations

import torch

RANGE = (-4.0, -4.0, -2.0, 4.0, 4.0, 2.0)
VOXEL = (0.5, 0.5, 0.25)
SHAPE = (16, 16, 16)  # (Z, Y, X) of RANGE / VOXEL


def random_points(num: int, batch_ids: tuple[int, ...], seed: int, device: torch.device | str = "cpu",
                  dtype: torch.dtype = torch.float32, spill: float = 1.2) -> tuple[torch.Tensor, torch.Tensor]:
    """Points [num, 4] inside (and by ``spill`` a bit outside) RANGE, and batch ids drawn from ``batch_ids``."""
    g = torch.Generator().manual_seed(seed)
    low = torch.tensor(RANGE[:3], dtype=torch.float64)
    high = torch.tensor(RANGE[3:], dtype=torch.float64)
    centre, half = (low + high) / 2, (high - low) / 2 * spill
    xyz = centre + (torch.rand(num, 3, generator=g, dtype=torch.float64) * 2 - 1) * half
    points = torch.cat([xyz, torch.rand(num, 1, generator=g, dtype=torch.float64)], dim=1).to(dtype)
    ids = torch.tensor(batch_ids, dtype=torch.int64)
    batch = ids[torch.randint(0, len(batch_ids), (num,), generator=g)]
    return points.to(device), batch.to(device)


def random_coords(num: int, batch_size: int, shape: tuple[int, int, int], seed: int, unique: bool = True,
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """int32 coords [<=num, 4] (b, z, y, x) in a random order; distinct if ``unique``."""
    g = torch.Generator().manual_seed(seed)
    upper = torch.tensor((batch_size, *shape))
    coords = (torch.rand(num, 4, generator=g) * upper).long().clamp(max=upper - 1)
    if unique:
        coords = torch.unique(coords, dim=0)
        coords = coords[torch.randperm(coords.shape[0], generator=g)]
    return coords.to(torch.int32).to(device)
