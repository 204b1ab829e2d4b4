"""Stable LSD radix sort and exclusive scan in Taichi, parallel over tiles of the input.

Both split the array into T contiguous tiles. A radix pass (8 bits) counts digits per tile in parallel,
scans the (digit, tile) table serially in digit-major order, then scatters each tile serially into its
slots: ties keep their input order, so the sort is stable. Taichi has no compare-and-swap, so every op
that needs unique keys sorts them with this instead of hashing.
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti
import torch

from unilion.kernels import taichi_runtime

RADIX_BITS = 8
RADIX = 1 << RADIX_BITS
# Each tile is one serial task (a CPU thread's work item, or one GPU thread): enough tiles to balance the
# threads, few enough that the serial scan over RADIX * tiles entries stays cheap. On CUDA these serial parts
# bound the speed.
_MIN_TILE = 4096
_MAX_TILES = 256


def tiling(n: int) -> tuple[int, int]:
    """(num_tiles, tile_size) of contiguous tiles covering ``n >= 1`` elements."""
    tile = max(_MIN_TILE, -(-n // _MAX_TILES))
    return -(-n // tile), tile


@ti.kernel
def _radix_pass(keys_in: ti.types.ndarray(dtype=ti.i64, ndim=1), values_in: ti.types.ndarray(dtype=ti.i64, ndim=1),
                keys_out: ti.types.ndarray(dtype=ti.i64, ndim=1), values_out: ti.types.ndarray(dtype=ti.i64, ndim=1),
                counts: ti.types.ndarray(dtype=ti.i32, ndim=2), offsets: ti.types.ndarray(dtype=ti.i32, ndim=2),
                num_kept: ti.types.ndarray(dtype=ti.i64, ndim=1), shift: ti.i64, tile: ti.i32,
                with_values: ti.template()):
    # counts / offsets are [tiles, RADIX]: one row per tile, so threads never share a cache line. Negative keys
    # are left out (only the first pass can see any); without values the payload is the key's position.
    # num_kept: in, the number of input keys (what the previous pass kept); out, the number this pass keeps.
    limit = ti.cast(num_kept[0], ti.i32)
    ti.loop_config(block_dim=1)
    for t in range(counts.shape[0]):
        for d in range(RADIX):
            counts[t, d] = 0
        for i in range(t * tile, ti.min(t * tile + tile, limit)):
            key = keys_in[i]
            if key >= 0:
                d = ti.cast((key >> shift) & (RADIX - 1), ti.i32)
                counts[t, d] = counts[t, d] + 1  # plain load/store: the row is this tile's own
    running = 0
    ti.loop_config(serialize=True)
    for j in range(RADIX * counts.shape[0]):
        d, t = j // counts.shape[0], j % counts.shape[0]
        offsets[t, d] = running
        running += counts[t, d]
    num_kept[0] = running
    ti.loop_config(block_dim=1)
    for t in range(counts.shape[0]):
        for i in range(t * tile, ti.min(t * tile + tile, limit)):
            key = keys_in[i]
            if key >= 0:
                d = ti.cast((key >> shift) & (RADIX - 1), ti.i32)
                slot = offsets[t, d]
                offsets[t, d] = slot + 1
                keys_out[slot] = key
                if ti.static(with_values):
                    values_out[slot] = values_in[i]
                else:
                    values_out[slot] = i


def radix_sort(keys: torch.Tensor, bits: int, values: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Stable sort of the non-negative int64 ``keys`` [N], all below 2**bits, carrying int64 ``values`` [N]
    (default: each key's position, i.e. the argsort).

    Only the low ``bits`` bits are looked at (see ``kernels.keys.key_bits``). Negative keys are left out, so
    the results, (sorted keys int64 [K], their values int64 [K]), hold the K non-negative ones. The inputs are
    left unchanged.
    """
    n = keys.shape[0]
    device = keys.device
    if n == 0:
        return torch.empty(0, dtype=torch.int64, device=device), torch.empty(0, dtype=torch.int64, device=device)
    num_tiles, tile = tiling(n)
    counts = torch.empty((num_tiles, RADIX), dtype=torch.int32, device=device)
    offsets = torch.empty_like(counts)
    num_kept = torch.full((1,), n, dtype=torch.int64, device=device)
    passes = max(1, -(-bits // RADIX_BITS))
    buffers = [(torch.empty(n, dtype=torch.int64, device=device), torch.empty(n, dtype=torch.int64, device=device))
               for _ in range(min(passes, 2))]
    keys = keys.contiguous()
    carried = keys if values is None else values.contiguous()  # not read by the first pass without values
    with taichi_runtime.on_device(keys):
        for p in range(passes):
            keys_out, values_out = buffers[p % 2]
            _radix_pass(keys, carried, keys_out, values_out, counts, offsets, num_kept, p * RADIX_BITS, tile,
                        values is not None or p > 0)
            keys, carried = keys_out, values_out
    kept = int(num_kept)  # host sync: the output size
    return keys[:kept], carried[:kept]


@ti.kernel
def _exclusive_scan(src: ti.types.ndarray(ndim=1), dst: ti.types.ndarray(dtype=ti.i64, ndim=1),
                    tile_offsets: ti.types.ndarray(dtype=ti.i64, ndim=1), tile: ti.i32):
    # tile_offsets [tiles + 1]: tile sums, then their exclusive scan; the last entry is the total.
    ti.loop_config(block_dim=1)
    for t in range(tile_offsets.shape[0] - 1):
        total = ti.cast(0, ti.i64)
        for i in range(t * tile, ti.min(t * tile + tile, src.shape[0])):
            total += src[i]
        tile_offsets[t + 1] = total
    tile_offsets[0] = 0
    ti.loop_config(serialize=True)
    for t in range(tile_offsets.shape[0] - 1):
        tile_offsets[t + 1] = tile_offsets[t + 1] + tile_offsets[t]
    ti.loop_config(block_dim=1)
    for t in range(tile_offsets.shape[0] - 1):
        running = tile_offsets[t]
        for i in range(t * tile, ti.min(t * tile + tile, src.shape[0])):
            dst[i] = running
            running += src[i]


def exclusive_scan(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exclusive prefix sum of an integer [N] tensor -> (int64 [N], total int64 [1] on the same device)."""
    n = values.shape[0]
    out = torch.empty(n, dtype=torch.int64, device=values.device)
    if n == 0:
        return out, torch.zeros(1, dtype=torch.int64, device=values.device)
    num_tiles, tile = tiling(n)
    tile_offsets = torch.empty(num_tiles + 1, dtype=torch.int64, device=values.device)
    with taichi_runtime.on_device(values):
        _exclusive_scan(values.contiguous(), out, tile_offsets, tile)
    return out, tile_offsets[num_tiles:]
