"""Linear voxel keys in plain PyTorch (used by the reference backends).

key = ((b*Z + z)*Y + y)*X + x for coords (b, z, y, x) on a grid of spatial_shape (Z, Y, X). Sorting by
key is the deterministic output order of every op that creates voxels.
"""

from __future__ import annotations

import torch


def linear_keys(coords: torch.Tensor, spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """coords int [N, 4] (b, z, y, x) -> int64 keys [N]."""
    z_size, y_size, x_size = spatial_shape
    c = coords.long()
    return ((c[:, 0] * z_size + c[:, 1]) * y_size + c[:, 2]) * x_size + c[:, 3]


def decode_keys(keys: torch.Tensor, spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """int64 keys [M] -> int32 coords [M, 4] (b, z, y, x)."""
    z_size, y_size, x_size = spatial_shape
    x = keys % x_size
    rest = keys // x_size
    y = rest % y_size
    rest = rest // y_size
    z = rest % z_size
    b = rest // z_size
    return torch.stack((b, z, y, x), dim=1).to(torch.int32)


def key_bits(max_key: int) -> int:
    """Number of low bits a radix sort must look at to order keys in [0, max_key]."""
    return max(1, int(max_key).bit_length())


def merged_shape(spatial_shape: tuple[int, int, int], downscale: tuple[int, int, int]) -> tuple[int, int, int]:
    """Grid (Z, Y, X) after floor-dividing coords by downscale (sx, sy, sz): ceil(size / scale) per axis."""
    z_size, y_size, x_size = spatial_shape
    sx, sy, sz = downscale
    return (-(-z_size // sz), -(-y_size // sy), -(-x_size // sx))
