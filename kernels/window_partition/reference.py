"""Reference window partition (sort and group) in plain PyTorch.

Padding: within one sample of n sorted voxels padded to P = ceil(n / G) * G, padded slot j (j >= n) copies
sorted voxel j - G when j >= G (the same position one group earlier), else j mod n (n < G: cycle).
Samples never mix; a sample with no voxels has no groups.
"""

from __future__ import annotations

import torch

from unilion.kernels.window_partition.layout import WindowLayout, window_layout


def order_keys(coords: torch.Tensor, layout: WindowLayout, y_major: bool) -> torch.Tensor:
    """Sort key (int64 [N]) of the X order (``y_major=False``) or the Y order."""
    sx, sy, sz = layout.window
    dx, dy, dz = layout.shift
    nx, ny, nz = layout.num_windows
    c = coords.long()
    b = c[:, 0]
    x, y, z = c[:, 3] + dx, c[:, 2] + dy, c[:, 1] + dz
    wx, wy, wz = x // sx, y // sy, z // sz
    ix, iy, iz = x % sx, y % sy, z % sz
    if y_major:
        window_id = (wy * nx + wx) * nz + wz
        inner = (iy * sx + ix) * sz + iz
    else:
        window_id = (wx * ny + wy) * nz + wz
        inner = (ix * sy + iy) * sz + iz
    return (b * (nx * ny * nz) + window_id) * (sx * sy * sz) + inner


def group_indices(order: torch.Tensor, batch: torch.Tensor, batch_size: int, group_size: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """From the sorted order (int64 [N], batch-major) -> (gather [sum_b P_b], scatter [N])."""
    device = order.device
    counts = torch.bincount(batch.long(), minlength=batch_size)
    padded = (counts + group_size - 1) // group_size * group_size
    start = torch.cumsum(counts, 0) - counts  # first sorted position of each sample
    padded_start = torch.cumsum(padded, 0) - padded
    total = int(padded.sum())

    slot = torch.arange(total, device=device)
    slot_batch = torch.repeat_interleave(torch.arange(batch_size, device=device), padded)
    j = slot - padded_start[slot_batch]
    n = counts[slot_batch]
    source = torch.where(j < n, j, torch.where(j >= group_size, j - group_size, j % n.clamp(min=1)))
    gather = order[start[slot_batch] + source]

    sorted_batch = batch.long()[order]
    rank = torch.arange(order.shape[0], device=device) - start[sorted_batch]
    scatter = torch.empty_like(order)
    scatter[order] = padded_start[sorted_batch] + rank
    return gather, scatter


def window_partition(coords: torch.Tensor, spatial_shape: tuple[int, int, int], batch_size: int,
                     window: tuple[int, int, int], group_size: int, shifted: bool
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """coords int32 [N, 4] (b, z, y, x) -> (gather_x, scatter_x, gather_y, scatter_y), all int64.

    gather_* [groups * G] index voxels so that ``features[gather].view(-1, G, C)`` is the grouped
    sequence; scatter_* [N] give each voxel's slot, so ``grouped.view(-1, C)[scatter]`` scatters back.
    """
    layout = window_layout(spatial_shape, window, shifted)
    out = []
    for y_major in (False, True):
        order = torch.sort(order_keys(coords, layout, y_major), stable=True).indices
        out.extend(group_indices(order, coords[:, 0], batch_size, group_size))
    return tuple(out)  # type: ignore[return-value]
