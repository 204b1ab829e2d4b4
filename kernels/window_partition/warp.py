"""Warp window partition: X- and Y-order keys in one kernel; the sorted order from the bit table (keys
of distinct coords are distinct, so a key's rank among the set bits is its sorted position), with a
stable radix sort when duplicate coords make keys collide; then the group gather/scatter maps."""

from __future__ import annotations

import torch

from unilion.kernels import warp_common as wc
from unilion.kernels.hash_unique.warp import bitmap_ranks, use_dense_table
from unilion.kernels.keys import key_bits
from unilion.kernels.window_partition.layout import WindowLayout, window_layout

wp = wc.wp


@wp.kernel
def order_keys_kernel(coords: wp.array2d(dtype=wp.int32), window: wp.vec3l, shift: wp.vec3l,
                      num_windows: wp.vec3l, keys_x: wp.array(dtype=wp.int64), keys_y: wp.array(dtype=wp.int64)):
    i = wp.tid()
    b = wp.int64(coords[i, 0])
    x = wp.int64(coords[i, 3]) + shift[0]
    y = wp.int64(coords[i, 2]) + shift[1]
    z = wp.int64(coords[i, 1]) + shift[2]
    wx, wy, wz = x / window[0], y / window[1], z / window[2]
    ix, iy, iz = x % window[0], y % window[1], z % window[2]
    per_sample = num_windows[0] * num_windows[1] * num_windows[2]
    volume = window[0] * window[1] * window[2]
    window_x = (wx * num_windows[1] + wy) * num_windows[2] + wz
    inner_x = (ix * window[1] + iy) * window[2] + iz
    window_y = (wy * num_windows[0] + wx) * num_windows[2] + wz
    inner_y = (iy * window[0] + ix) * window[2] + iz
    keys_x[i] = (b * per_sample + window_x) * volume + inner_x
    keys_y[i] = (b * per_sample + window_y) * volume + inner_y


@wp.kernel
def order_from_bitmap(keys: wp.array(dtype=wp.int64), words: wp.array(dtype=wp.uint32),
                      offsets: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int64)):
    i = wp.tid()
    order[wc.bit_rank(keys[i], words, offsets)] = wp.int64(i)


@wp.kernel
def count_samples(coords: wp.array2d(dtype=wp.int32), counts: wp.array(dtype=wp.int64)):
    i = wp.tid()
    wp.atomic_add(counts, coords[i, 0], wp.int64(1))


@wp.func
def sample_of_slot(slot: wp.int64, padded_start: wp.array(dtype=wp.int64)) -> wp.int32:
    """The b with padded_start[b] <= slot < padded_start[b + 1] (binary search; the array has B + 1 entries)."""
    low = wp.int32(0)
    high = wp.int32(padded_start.shape[0] - 1)
    while high - low > 1:
        mid = (low + high) / 2
        if padded_start[mid] <= slot:
            low = mid
        else:
            high = mid
    return low


@wp.kernel
def gather_map(order: wp.array(dtype=wp.int64), counts: wp.array(dtype=wp.int64),
               start: wp.array(dtype=wp.int64), padded_start: wp.array(dtype=wp.int64), group_size: wp.int64,
               gather: wp.array(dtype=wp.int64)):
    slot = wp.int64(wp.tid())
    b = sample_of_slot(slot, padded_start)
    j = slot - padded_start[b]
    n = counts[b]
    source = j
    if j >= n:
        if j >= group_size:
            source = j - group_size
        else:
            source = j % n
    gather[slot] = order[start[b] + source]


@wp.kernel
def scatter_map(order: wp.array(dtype=wp.int64), coords: wp.array2d(dtype=wp.int32),
                start: wp.array(dtype=wp.int64), padded_start: wp.array(dtype=wp.int64),
                scatter: wp.array(dtype=wp.int64)):
    r = wp.tid()
    voxel = order[r]
    b = coords[wp.int32(voxel), 0]
    scatter[voxel] = padded_start[b] + wp.int64(r) - start[b]


def sorted_order(keys: torch.Tensor, max_key: int) -> torch.Tensor:
    """Stable argsort of int64 keys in [0, max_key] -> int64 [N]."""
    n = keys.shape[0]
    if use_dense_table(n, max_key + 1):
        words, offsets, distinct = bitmap_ranks(keys, max_key)
        if distinct == n:
            order = torch.empty_like(keys)
            wc.launch(order_from_bitmap, n,
                      [wc.karg(keys), wc.karg(words, wp.uint32), wc.karg(offsets), wc.karg(order)], keys)
            return order
    _, order = wc.sort_pairs(keys, torch.arange(n, device=keys.device), key_bits(max_key))
    return order


def group_maps(order: torch.Tensor, coords: torch.Tensor, counts: torch.Tensor, batch_size: int, group_size: int
               ) -> tuple[torch.Tensor, torch.Tensor]:
    padded = (counts + group_size - 1) // group_size * group_size
    start = torch.cumsum(counts, 0) - counts
    padded_start = torch.zeros(batch_size + 1, dtype=torch.int64, device=coords.device)
    torch.cumsum(padded, 0, out=padded_start[1:])
    total = int(padded_start[-1])
    gather = torch.empty(total, dtype=torch.int64, device=coords.device)
    wc.launch(gather_map, total, [wc.karg(order), wc.karg(counts), wc.karg(start), wc.karg(padded_start),
                                  wp.int64(group_size), wc.karg(gather)], coords)
    scatter = torch.empty(coords.shape[0], dtype=torch.int64, device=coords.device)
    wc.launch(scatter_map, coords.shape[0],
              [wc.karg(order), wc.karg(coords), wc.karg(start), wc.karg(padded_start), wc.karg(scatter)], coords)
    return gather, scatter


def window_partition(coords: torch.Tensor, spatial_shape: tuple[int, int, int], batch_size: int,
                     window: tuple[int, int, int], group_size: int, shifted: bool
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (gather_x, scatter_x, gather_y, scatter_y), int64; see the reference for the layout."""
    layout: WindowLayout = window_layout(spatial_shape, window, shifted)
    n = coords.shape[0]
    keys_x = torch.empty(n, dtype=torch.int64, device=coords.device)
    keys_y = torch.empty_like(keys_x)
    wc.launch(order_keys_kernel, n, [wc.karg(coords), wc.vector(wp.vec3l, *layout.window),
                                     wc.vector(wp.vec3l, *layout.shift), wc.vector(wp.vec3l, *layout.num_windows),
                                     wc.karg(keys_x), wc.karg(keys_y)], coords)
    counts = torch.zeros(batch_size, dtype=torch.int64, device=coords.device)
    wc.launch(count_samples, n, [wc.karg(coords), wc.karg(counts)], coords)
    max_key = batch_size * layout.key_bound - 1
    out = []
    for keys in (keys_x, keys_y):
        out.extend(group_maps(sorted_order(keys, max_key), coords, counts, batch_size, group_size))
    return tuple(out)  # type: ignore[return-value]
