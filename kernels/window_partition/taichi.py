"""Taichi window partition: X- and Y-order keys, stable radix sorts, then per-sample padding into groups.

Padding (as the reference): within one sample of n sorted voxels padded to P = ceil(n / G) * G, padded slot
j (j >= n) copies sorted voxel j - G when j >= G, else j mod n. Samples never mix.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import warnings

import taichi as ti
import torch

from unilion.kernels import taichi_runtime
from unilion.kernels.keys import key_bits
from unilion.kernels.taichi_sort import radix_sort
from unilion.kernels.window_partition.layout import padded_count, window_layout



@ti.kernel
def _order_keys(coords: ti.types.ndarray(ndim=2), keys_x: ti.types.ndarray(dtype=ti.i64, ndim=1),
                keys_y: ti.types.ndarray(dtype=ti.i64, ndim=1), window: ti.types.ndarray(dtype=ti.i64, ndim=2)):
    # window [3, 3]: rows window size, shift, windows per axis; columns x, y, z (layout.WindowLayout).
    for i in range(coords.shape[0]):
        x = ti.cast(coords[i, 3], ti.i64) + window[1, 0]
        y = ti.cast(coords[i, 2], ti.i64) + window[1, 1]
        z = ti.cast(coords[i, 1], ti.i64) + window[1, 2]
        sx, sy, sz = window[0, 0], window[0, 1], window[0, 2]
        nx, ny, nz = window[2, 0], window[2, 1], window[2, 2]
        wx, wy, wz = x // sx, y // sy, z // sz
        ix, iy, iz = x % sx, y % sy, z % sz
        sample = ti.cast(coords[i, 0], ti.i64) * (nx * ny * nz)
        keys_x[i] = (sample + (wx * ny + wy) * nz + wz) * (sx * sy * sz) + (ix * sy + iy) * sz + iz
        keys_y[i] = (sample + (wy * nx + wx) * nz + wz) * (sx * sy * sz) + (iy * sx + ix) * sz + iz


@ti.kernel
def _sample_bounds(sorted_keys: ti.types.ndarray(dtype=ti.i64, ndim=1), first: ti.types.ndarray(dtype=ti.i64, ndim=1),
                   last: ti.types.ndarray(dtype=ti.i64, ndim=1), key_bound: ti.i64):
    # Keys are batch-major, so each sample is one run of sorted positions; first / last start at 0 (empty).
    n = sorted_keys.shape[0]
    for i in range(n):
        b = sorted_keys[i] // key_bound
        if 0 <= b < first.shape[0]:
            # Taichi's ``or`` does not short-circuit: clamp the neighbour index into bounds.
            if i == 0 or sorted_keys[ti.max(i - 1, 0)] // key_bound != b:
                first[b] = i
            if i == n - 1 or sorted_keys[ti.min(i + 1, n - 1)] // key_bound != b:
                last[b] = i + 1


@ti.kernel
def _sample_offsets(first: ti.types.ndarray(dtype=ti.i64, ndim=1), last: ti.types.ndarray(dtype=ti.i64, ndim=1),
                    padded_start: ti.types.ndarray(dtype=ti.i64, ndim=1),
                    num_real: ti.types.ndarray(dtype=ti.i64, ndim=1), group_size: ti.i64):
    # padded_start [B + 1]: first slot of each sample's groups; the last entry is the number of slots.
    padded_start[0] = 0
    num_real[0] = 0
    ti.loop_config(serialize=True)
    for b in range(first.shape[0]):
        count = last[b] - first[b]
        padded_start[b + 1] = padded_start[b] + padded_count(count, group_size)
        num_real[0] += count


@ti.kernel
def _group(sorted_keys: ti.types.ndarray(dtype=ti.i64, ndim=1), order: ti.types.ndarray(dtype=ti.i64, ndim=1),
           first: ti.types.ndarray(dtype=ti.i64, ndim=1), last: ti.types.ndarray(dtype=ti.i64, ndim=1),
           padded_start: ti.types.ndarray(dtype=ti.i64, ndim=1), gather: ti.types.ndarray(dtype=ti.i64, ndim=1),
           scatter: ti.types.ndarray(dtype=ti.i64, ndim=1), key_bound: ti.i64, group_size: ti.i32):
    # The range checks only matter for coords off the grid or batch ids >= B (keys past the sorted bits):
    # results are then meaningless, but every write stays in bounds.
    for i in range(sorted_keys.shape[0]):  # real slots: a voxel's slot is its rank within its sample
        b = sorted_keys[i] // key_bound
        if 0 <= b < first.shape[0]:
            rank = i - first[b]
            slot = padded_start[b] + rank
            if 0 <= rank < last[b] - first[b] and 0 <= slot < gather.shape[0]:
                gather[slot] = order[i]
                scatter[order[i]] = slot
    for b, k in ti.ndrange(first.shape[0], group_size):  # padded slots: fewer than G per sample
        count = last[b] - first[b]
        j = count + k
        slot = padded_start[b] + j
        if count > 0 and j < padded_start[b + 1] - padded_start[b] and 0 <= slot < gather.shape[0]:
            source = j % count
            if j >= group_size:
                source = j - group_size
            gather[slot] = order[first[b] + source]


def window_partition(coords: torch.Tensor, spatial_shape: tuple[int, int, int], batch_size: int,
                     window: tuple[int, int, int], group_size: int, shifted: bool
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """coords int32 [N, 4] (b, z, y, x) with b in [0, batch_size) -> (gather_x, scatter_x, gather_y, scatter_y),
    all int64.

    gather_* [groups * G] index voxels so that ``features[gather].view(-1, G, C)`` is the grouped
    sequence; scatter_* [N] give each voxel's slot, so ``grouped.view(-1, C)[scatter]`` scatters back.
    """
    device = coords.device
    n = coords.shape[0]
    if n == 0:
        return tuple(torch.empty(0, dtype=torch.int64, device=device) for _ in range(4))  # type: ignore[return-value]
    layout = window_layout(spatial_shape, window, shifted)
    geometry = torch.tensor((layout.window, layout.shift, layout.num_windows), dtype=torch.int64, device=device)
    keys_x = torch.empty(n, dtype=torch.int64, device=device)
    keys_y = torch.empty_like(keys_x)
    with taichi_runtime.on_device(coords):
        _order_keys(coords.contiguous(), keys_x, keys_y, geometry)
    # The stable sort's default payload, each key's position, is torch.sort(stable=True).indices.
    bits = key_bits(batch_size * layout.key_bound - 1)
    sorted_x, order_x = radix_sort(keys_x, bits)
    sorted_y, order_y = radix_sort(keys_y, bits)

    first = torch.zeros(batch_size, dtype=torch.int64, device=device)
    last = torch.zeros_like(first)
    padded_start = torch.empty(batch_size + 1, dtype=torch.int64, device=device)
    num_real = torch.empty(1, dtype=torch.int64, device=device)
    with taichi_runtime.on_device(coords):
        _sample_bounds(sorted_x, first, last, layout.key_bound)
        with warnings.catch_warnings():
            # padded_count is plain integer arithmetic, which Taichi traces on its own expressions when it
            # compiles the kernel; its warning about calling a non-Taichi function is expected.
            warnings.filterwarnings("ignore", message=r'.*Calling non-taichi function "padded_count"',
                                    category=SyntaxWarning)
            _sample_offsets(first, last, padded_start, num_real, group_size)
    if int(num_real) != n:
        raise ValueError(f"coords: batch ids must lie in [0, {batch_size})")
    total = int(padded_start[batch_size])
    out = []
    for sorted_keys, order in ((sorted_x, order_x), (sorted_y, order_y)):
        gather = torch.empty(total, dtype=torch.int64, device=device)
        scatter = torch.empty(n, dtype=torch.int64, device=device)
        with taichi_runtime.on_device(coords):
            _group(sorted_keys, order, first, last, padded_start, gather, scatter, layout.key_bound, group_size)
        out.extend((gather, scatter))
    return tuple(out)  # type: ignore[return-value]
