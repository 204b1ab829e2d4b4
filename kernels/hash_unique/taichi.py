"""Taichi unique of int64 keys, sort-based (Taichi has no compare-and-swap for a hash table).

The valid (non-negative) keys are radix-sorted with their positions, and each run of equal keys becomes
one unique key: head flags, a prefix sum over them (the run's id), then compaction.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti
import torch

from unilion.kernels import taichi_runtime
from unilion.kernels.keys import key_bits
from unilion.kernels.taichi_sort import exclusive_scan, radix_sort, tiling


@ti.kernel
def _scan_keys(keys: ti.types.ndarray(dtype=ti.i64, ndim=1), inverse: ti.types.ndarray(dtype=ti.i64, ndim=1),
               max_key: ti.types.ndarray(dtype=ti.i64, ndim=1), tile: ti.i32):
    # Largest key, with one atomic per tile (a single contended max would serialise the threads), and the
    # inverse of invalid keys, which the sort leaves out.
    ti.loop_config(block_dim=1)
    for t in range((keys.shape[0] + tile - 1) // tile):
        tile_max = ti.cast(-1, ti.i64)
        for i in range(t * tile, ti.min(t * tile + tile, keys.shape[0])):
            key = keys[i]
            tile_max = ti.max(tile_max, key)
            if key < 0:
                inverse[i] = -1
        ti.atomic_max(max_key[0], tile_max)


@ti.kernel
def _mark_heads(sorted_keys: ti.types.ndarray(dtype=ti.i64, ndim=1), heads: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    for i in range(sorted_keys.shape[0]):
        # Taichi's ``or`` does not short-circuit: clamp the index so i = 0 reads in bounds.
        heads[i] = ti.cast(i == 0 or sorted_keys[i] != sorted_keys[ti.max(i - 1, 0)], ti.i32)


@ti.kernel
def _emit_unique(sorted_keys: ti.types.ndarray(dtype=ti.i64, ndim=1), positions: ti.types.ndarray(dtype=ti.i64, ndim=1),
                 heads: ti.types.ndarray(dtype=ti.i32, ndim=1), run_id: ti.types.ndarray(dtype=ti.i64, ndim=1),
                 unique: ti.types.ndarray(dtype=ti.i64, ndim=1), run_start: ti.types.ndarray(dtype=ti.i64, ndim=1),
                 inverse: ti.types.ndarray(dtype=ti.i64, ndim=1), counts: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    # run_id is the exclusive scan of heads, so a key's run is run_id + heads - 1.
    for i in range(sorted_keys.shape[0]):
        run = run_id[i] + heads[i] - 1
        inverse[positions[i]] = run
        if heads[i]:
            unique[run] = sorted_keys[i]
            run_start[run] = i
    for m in range(unique.shape[0]):
        end = ti.cast(sorted_keys.shape[0], ti.i64)
        if m + 1 < unique.shape[0]:
            end = run_start[m + 1]
        counts[m] = ti.cast(end - run_start[m], ti.i32)


def unique_keys(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """keys int64 [N] (negative = invalid) -> (unique int64 [M] ascending, inverse int64 [N] with -1 for
    invalid keys, counts int32 [M])."""
    device = keys.device
    n = keys.shape[0]
    inverse = torch.empty(n, dtype=torch.int64, device=device)
    unique = torch.empty(0, dtype=torch.int64, device=device)
    counts = torch.empty(0, dtype=torch.int32, device=device)
    if n == 0:
        return unique, inverse, counts
    keys = keys.contiguous()
    max_key = torch.full((1,), -1, dtype=torch.int64, device=device)
    with taichi_runtime.on_device(keys):
        _scan_keys(keys, inverse, max_key, tiling(n)[1])
    max_key = int(max_key)  # host sync: the sort's bit count
    if max_key < 0:
        return unique, inverse, counts

    sorted_keys, positions = radix_sort(keys, key_bits(max_key))
    heads = torch.empty(sorted_keys.shape[0], dtype=torch.int32, device=device)
    with taichi_runtime.on_device(keys):
        _mark_heads(sorted_keys, heads)
    run_id, num_unique = exclusive_scan(heads)
    num_unique = int(num_unique)
    unique = torch.empty(num_unique, dtype=torch.int64, device=device)
    run_start = torch.empty_like(unique)
    counts = torch.empty(num_unique, dtype=torch.int32, device=device)
    with taichi_runtime.on_device(keys):
        _emit_unique(sorted_keys, positions, heads, run_id, unique, run_start, inverse, counts)
    return unique, inverse, counts


@ti.kernel
def _decode_keys(keys: ti.types.ndarray(dtype=ti.i64, ndim=1), coords: ti.types.ndarray(dtype=ti.i32, ndim=2),
                 z_size: ti.i64, y_size: ti.i64, x_size: ti.i64):
    for m in range(keys.shape[0]):
        rest = keys[m]
        coords[m, 3] = ti.cast(rest % x_size, ti.i32)
        rest //= x_size
        coords[m, 2] = ti.cast(rest % y_size, ti.i32)
        rest //= y_size
        coords[m, 1] = ti.cast(rest % z_size, ti.i32)
        coords[m, 0] = ti.cast(rest // z_size, ti.i32)


def decode_keys(keys: torch.Tensor, spatial_shape: tuple[int, int, int]) -> torch.Tensor:
    """int64 keys [M] -> int32 coords [M, 4] (b, z, y, x) on the grid spatial_shape (Z, Y, X)."""
    coords = torch.empty((keys.shape[0], 4), dtype=torch.int32, device=keys.device)
    if keys.shape[0]:
        with taichi_runtime.on_device(keys):
            _decode_keys(keys.contiguous(), coords, *spatial_shape)
    return coords
