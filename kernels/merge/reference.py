"""Reference coordinate merge in plain PyTorch."""

from __future__ import annotations

import torch

from unilion.kernels.hash_unique.reference import unique_keys
from unilion.kernels.keys import decode_keys, linear_keys, merged_shape


def merge_coords(coords: torch.Tensor, spatial_shape: tuple[int, int, int], downscale: tuple[int, int, int]
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """coords int32 [N, 4] (b, z, y, x), downscale (sx, sy, sz) ->
    (unique coords int32 [M, 4] on the merged grid sorted by key, inverse int64 [N], counts int32 [M])."""
    sx, sy, sz = downscale
    scale = torch.tensor((1, sz, sy, sx), dtype=torch.int32, device=coords.device)
    scaled = torch.div(coords, scale, rounding_mode="floor")
    shape = merged_shape(spatial_shape, downscale)
    unique, inverse, counts = unique_keys(linear_keys(scaled, shape))
    return decode_keys(unique, shape), inverse, counts
