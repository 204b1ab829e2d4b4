"""Warp coordinate merge: down-scaled keys in one kernel, then the Warp hash unique."""

from __future__ import annotations

import torch

from unilion.kernels import warp_common as wc
from unilion.kernels.hash_unique.warp import unique_coords
from unilion.kernels.keys import merged_shape

wp = wc.wp


def merge_coords(coords: torch.Tensor, spatial_shape: tuple[int, int, int], downscale: tuple[int, int, int]
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """coords int32 [N, 4] (b, z, y, x), downscale (sx, sy, sz) ->
    (unique coords int32 [M, 4] on the merged grid sorted by key, inverse int64 [N], counts int32 [M])."""
    n = coords.shape[0]
    z_size, y_size, x_size = merged_shape(spatial_shape, downscale)
    shape = wc.vector(wp.vec3l, x_size, y_size, z_size)
    keys = torch.empty(n, dtype=torch.int64, device=coords.device)
    wc.launch(wc.linear_keys, n, [wc.karg(coords), wc.vector(wp.vec3l, *downscale), shape, wc.karg(keys)], coords)
    batch_bound = int(coords[:, 0].max()) + 1 if n else 1
    return unique_coords(keys, batch_bound * z_size * y_size * x_size - 1, shape)
