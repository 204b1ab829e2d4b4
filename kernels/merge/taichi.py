"""Taichi coordinate merge: floor-divide coords by the down-scale, then a sort-based unique of their keys."""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti
import torch

from unilion.kernels import taichi_runtime
from unilion.kernels.hash_unique.taichi import decode_keys, unique_keys
from unilion.kernels.keys import merged_shape


@ti.kernel
def _merged_keys(coords: ti.types.ndarray(ndim=2), keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
                 sx: ti.i64, sy: ti.i64, sz: ti.i64, z_size: ti.i64, y_size: ti.i64, x_size: ti.i64):
    # Taichi's integer // floors like torch's rounding_mode="floor", so negative coords match the reference.
    for i in range(coords.shape[0]):
        b = ti.cast(coords[i, 0], ti.i64)
        z = ti.cast(coords[i, 1], ti.i64) // sz
        y = ti.cast(coords[i, 2], ti.i64) // sy
        x = ti.cast(coords[i, 3], ti.i64) // sx
        keys[i] = ((b * z_size + z) * y_size + y) * x_size + x


def merge_coords(coords: torch.Tensor, spatial_shape: tuple[int, int, int], downscale: tuple[int, int, int]
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """coords int32 [N, 4] (b, z, y, x), downscale (sx, sy, sz) ->
    (unique coords int32 [M, 4] on the merged grid sorted by key, inverse int64 [N], counts int32 [M])."""
    shape = merged_shape(spatial_shape, downscale)
    keys = torch.empty(coords.shape[0], dtype=torch.int64, device=coords.device)
    if coords.shape[0]:
        with taichi_runtime.on_device(coords):
            _merged_keys(coords.contiguous(), keys, *downscale, *shape)
    unique, inverse, counts = unique_keys(keys)
    return decode_keys(unique, shape), inverse, counts
