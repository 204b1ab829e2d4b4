"""Submanifold convolution as an implicit GEMM in Warp tiles: the neighbour table read directly by one kernel per
pass, no gathered pair rows, no per-output sums.

Forward (``implicit_forward``): a block per (tile of ``TILE_M`` output rows, tile of output channels) keeps a float32
accumulator tile; per offset it loads the tile's row of ``neighbors``, then per slice of input channels gathers the
neighbours' feature rows (``tile_load_indexed``: a -1 index reads as zeros) and multiplies them into the accumulator
by the offset's weight slice (``tile_matmul``: cuBLASDx on CUDA, a scalar GEMM on the CPU). Offsets with no
neighbour in the row tile are skipped through ``active_tiles``' mask (the branch is uniform per block, so the
cooperative tile calls stay legal). The feature gradient is the same kernel on the transposed problem: for a
submanifold map, neighbors[o, i] = j exactly when neighbors[K - 1 - o, j] = i (offset K - 1 - o is the opposite
displacement), so grad_x[j] = sum_o g[neighbors[o, j]] @ weight[K - 1 - o]^T (``reference.transposed_weight``).

Weight gradient (``implicit_weight_grad``): grad_w[o] = sum_i x[neighbors[o, i]]^T g[i], a block per (offset, chunk
of row tiles, input-channel tile, output-channel tile) summing its chunk's row tiles into a float32 partial; the
partials of the chunks are added by torch (deterministic: no atomics).

Row order (``schedule(neighbors, ordered=True)``): the kernels walk the table's columns in an order that sorts the
output rows by their neighbour pattern (stably: among equal patterns in the table's order), and write (forward) or
read (weight gradient) output rows through that order. Rows with the same neighbours then share row tiles, so more
(row tile, offset) pairs are skipped: on the benchmark's LiDAR scene (1e5 voxels, 4.1 pairs a voxel, rows sorted by
key) the GEMM rows a voxel drop from 20.2 to 8.9 for 64-row tiles (10.4 pairs a voxel: 20.5 -> 13.1). Built once per
kernel map (a sort); the stores become scattered rows.

Shapes need not be multiples of the tiles: tile loads past an array's end read zeros and stores past it are
dropped (Warp's bounds-checked tile_load / tile_load_indexed / tile_store), so a partial last row tile or channel
tile only wastes work. Rows past N of the last row tile read index 0 from ``neighbors`` (a real row): harmless in
the forward, whose rows are independent and past-N rows are never stored; the weight gradient, which sums over rows,
and the row order's output rows map them to -1 (zeros read, stores skipped).
"""

# No ``from __future__ import annotations``: Warp evaluates kernel annotations, some of them closure types.
import functools
import os
from typing import Any, NamedTuple

import torch

from unilion.kernels import warp_common as wc
from unilion.kernels import warp_runtime
from unilion.kernels.subm_conv.reference import transposed_weight

wp = wc.wp

TILE_M = 64  # output rows a block (the forward) and rows a step (the weight gradient); also the mask's row tile
BLOCK_THREADS = 128  # CUDA threads a block (the CPU runs a block on one thread)
WEIGHT_GRAD_BLOCKS = int(os.environ.get("UNILION_SUBM_IMPLICIT_WGRAD_BLOCKS", "1024"))  # CUDA: blocks to aim for
# CUDA weight gradient: Warp hands cuBLASDx the transposed view of the gathered tile as a 2-byte-aligned (float16)
# operand (a view's base alignment is not tracked); a copy of it is 16-byte aligned but costs two shared-memory passes
# (one with bank conflicts). Which is faster is untimed: "1" copies (for A/B timings).
WEIGHT_GRAD_COPY_TRANSPOSE = os.environ.get("UNILION_SUBM_IMPLICIT_WGRAD_COPY", "0") == "1"
_DTYPES = {torch.float16: "float16", torch.bfloat16: "bfloat16", torch.float32: "float32"}
# bfloat16 tile_matmul needs the module without adjoints; none of these kernels is differentiated by Warp anyway
_OPTIONS = {"enable_backward": False}
wp.set_module_options(_OPTIONS)


def _tile_override() -> tuple[int, int, int] | None:
    """(TN, TK, threads) from ``UNILION_SUBM_IMPLICIT_TILES`` ("128,64,128"), for tuning on a GPU; None if unset."""
    spec = os.environ.get("UNILION_SUBM_IMPLICIT_TILES")
    if not spec:
        return None
    n, k, threads = (int(v) for v in spec.split(","))
    return n, k, threads


TILE_OVERRIDE = _tile_override()


def _channel_tile(channels: int, largest: int) -> int:
    """The smallest of 32, 64, ... ``largest`` that covers ``channels`` (``largest`` where none does)."""
    tile = 32
    while tile < largest and tile < channels:
        tile *= 2
    return tile


def forward_tiles(c_in: int, c_out: int) -> tuple[int, int, int]:
    """(TN, TK, CUDA threads) of the forward for C_in -> C_out: output channels a block (up to 128, so that a block
    gathers each neighbour row once for 128 channels), input channels a GEMM step (up to 64)."""
    if TILE_OVERRIDE is not None:
        return TILE_OVERRIDE
    return _channel_tile(c_out, 128), _channel_tile(c_in, 64), BLOCK_THREADS


def weight_grad_tiles(c_in: int, c_out: int) -> tuple[int, int, int]:
    """(input-channel tile, output-channel tile, CUDA threads) of the weight gradient: up to 64 x 64, so that 128
    channels give 4 channel tiles an offset."""
    return _channel_tile(c_in, 64), _channel_tile(c_out, 64), BLOCK_THREADS


def implicit_supported(features: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether the implicit kernels take these operands: features [N, C_in] and weight [K, C_in, C_out], both
    contiguous, of one dtype among float16, bfloat16 and float32. Any channel counts (bounds-checked tiles)."""
    return (features.dtype in _DTYPES and weight.dtype == features.dtype and features.dim() == 2
            and weight.dim() == 3 and features.is_contiguous() and weight.is_contiguous()
            and features.shape[1] == weight.shape[1] and weight.shape[1] > 0 and weight.shape[2] > 0)


@wp.kernel
def active_offsets(neighbors: wp.array2d(dtype=wp.int32), tile_rows: int, mask: wp.array2d(dtype=wp.int32)):
    """Thread (t, o): mask[t, o] = 1 if some output row of row tile t has a neighbour through offset o, else 0."""
    t, o = wp.tid()
    first = t * tile_rows
    last = wp.min(first + tile_rows, neighbors.shape[1])
    found = int(0)
    n = first
    while n < last and found == 0:
        if neighbors[o, n] >= 0:
            found = 1
        n += 1
    mask[t, o] = found


def active_tiles(neighbors: torch.Tensor, tile_rows: int = TILE_M) -> torch.Tensor:
    """int32 [ceil(N / tile_rows), K]: 1 where the row tile has a neighbour through the offset (the centre's column
    is 1 for every tile), from neighbors int32 [K, N]. One launch."""
    num_offsets, n = neighbors.shape
    mask = torch.empty((-(-n // tile_rows), num_offsets), dtype=torch.int32, device=neighbors.device)
    if n:
        warp_runtime.launch(active_offsets, tuple(mask.shape), [wc.karg(neighbors), tile_rows, wc.karg(mask)], neighbors)
    return mask


@wp.kernel
def neighbour_bits(neighbors: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64)):
    """keys[n]: bit o set where output n has a neighbour through offset o (offsets past 62 fold onto the low bits:
    the key only groups rows)."""
    n = wp.tid()
    bits = wp.int64(0)
    for o in range(neighbors.shape[0]):
        if neighbors[o, n] >= 0:
            bits = bits | (wp.int64(1) << wp.int64(o % 63))
    keys[n] = bits


class Schedule(NamedTuple):
    """How the kernels walk a neighbour table int32 [K, N]: ``table`` (the table, or its columns in ``order``),
    ``mask`` (``active_tiles`` of ``table``, ``TILE_M`` rows) and ``order`` (int32 [N]: column r of ``table`` is output
    row order[r]; None: the table itself, output row r)."""

    table: torch.Tensor
    mask: torch.Tensor
    order: torch.Tensor | None


def schedule(neighbors: torch.Tensor, ordered: bool = False) -> Schedule:
    """The ``Schedule`` of neighbors int32 [K, N]; ``ordered``: its rows sorted by neighbour pattern (see the module
    docstring). Callers cache it per kernel map."""
    if not ordered:
        return Schedule(neighbors, active_tiles(neighbors, TILE_M), None)
    keys = torch.empty(neighbors.shape[1], dtype=torch.int64, device=neighbors.device)
    if keys.numel():
        warp_runtime.launch(neighbour_bits, keys.shape[0], [wc.karg(neighbors), wc.karg(keys)], neighbors)
    order = torch.argsort(keys, stable=True)
    table = neighbors.index_select(1, order)
    return Schedule(table, active_tiles(table, TILE_M), order.to(torch.int32))


@wp.func
def row_or_none(index: wp.int32, past: wp.int32) -> wp.int32:
    """``index`` for a row of the array (``past`` < 0: its lane minus the rows left), else -1 (reads as zeros)."""
    if past < 0:
        return index
    return -1


@functools.cache
def _forward_kernel(scalar_name: str, tm: int, tn: int, tk: int, ordered: bool) -> Any:
    """The forward for features of Warp type ``scalar_name``: a block per (row tile, output-channel tile);
    ``ordered``: output rows through the schedule's order."""
    scalar = getattr(wp, scalar_name)

    @wp.kernel(module="unique", module_options=_OPTIONS)
    def implicit_conv(features: wp.array2d(dtype=scalar), weight: wp.array3d(dtype=scalar),
                      bias: wp.array(dtype=scalar), neighbors: wp.array2d(dtype=wp.int32),
                      mask: wp.array2d(dtype=wp.int32), order: wp.array(dtype=wp.int32),
                      out: wp.array2d(dtype=scalar)):
        t, j = wp.tid()
        row = t * tm
        col = j * tn
        acc = wp.tile_zeros(shape=(tm, tn), dtype=wp.float32)
        for o in range(neighbors.shape[0]):
            if mask[t, o] != 0:  # uniform per block
                idx = wp.tile_load(neighbors[o], shape=tm, offset=row)
                for k0 in range(0, features.shape[1], tk):
                    a = wp.tile_load_indexed(features, indices=idx, shape=(tm, tk), offset=(0, k0), axis=0)
                    b = wp.tile_load(weight[o], shape=(tk, tn), offset=(k0, col))
                    wp.tile_matmul(a, b, acc)
        if bias.shape[0] > 0:
            acc += wp.tile_broadcast(wp.tile_astype(wp.tile_load(bias, shape=tn, offset=col), dtype=wp.float32),
                                     shape=(tm, tn))
        if wp.static(ordered):
            # rows past N would read order's index 0 (a real row): -1, their stores skipped
            dest = wp.tile_map(row_or_none, wp.tile_load(order, shape=tm, offset=row),
                               wp.tile_map(wp.sub, wp.tile_arange(tm, dtype=wp.int32), neighbors.shape[1] - row))
            wp.tile_store_indexed(out, indices=dest, t=wp.tile_astype(acc, dtype=scalar), offset=(0, col), axis=0)
        else:
            wp.tile_store(out, wp.tile_astype(acc, dtype=scalar), offset=(row, col))

    return implicit_conv


@functools.cache
def _empty(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """An empty tensor: what the kernels get for no bias or no row order."""
    return torch.empty(0, dtype=dtype, device=device)


def _threads(like: torch.Tensor, threads: int) -> int:
    """Threads a block on ``like``'s device: Warp runs a CPU block on one thread (unless its CPU blocks are on)."""
    return threads if like.device.type == "cuda" or wp.config.enable_cpu_blocks else 1


def _order_arg(plan: Schedule, like: torch.Tensor) -> Any:
    return wc.karg(_empty(torch.int32, like.device) if plan.order is None else plan.order)


def implicit_forward(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                     neighbors: torch.Tensor, plan: Schedule | None = None) -> torch.Tensor:
    """features [N, C_in], weight [K, C_in, C_out], bias [C_out] | None (one dtype: ``implicit_supported``),
    neighbors int32 [K, N] -> out [N, C_out] in features' dtype, accumulated in float32. ``plan``: a ``schedule`` of
    neighbors (``schedule(neighbors)`` when None)."""
    n, c_in = features.shape
    c_out = weight.shape[2]
    out = torch.empty((n, c_out), dtype=features.dtype, device=features.device)
    if n == 0:
        return out
    if plan is None:
        plan = schedule(neighbors)
    tn, tk, threads = forward_tiles(c_in, c_out)
    threads = _threads(features, threads)
    kernel = _forward_kernel(_DTYPES[features.dtype], TILE_M, tn, tk, plan.order is not None)
    bias = _empty(features.dtype, features.device) if bias is None else bias
    warp_runtime.launch(kernel, (plan.mask.shape[0], -(-c_out // tn), threads),
                        [wc.karg(features), wc.karg(weight), wc.karg(bias), wc.karg(plan.table), wc.karg(plan.mask),
                         _order_arg(plan, features), wc.karg(out)], features, block_dim=threads)
    return out


def implicit_backward(grad_out: torch.Tensor, features: torch.Tensor, weight: torch.Tensor, neighbors: torch.Tensor,
                      need_features: bool, need_weight: bool, plan: Schedule | None = None
                      ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients of ``implicit_forward`` (grad_out [N, C_out] in features' dtype) for features [N, C_in] and weight
    [K, C_in, C_out], None where not needed; ``plan`` as ``implicit_forward``'s."""
    if plan is None and features.shape[0] and (need_features or need_weight):
        plan = schedule(neighbors)
    grad_x = grad_w = None
    if need_features:
        # offset o of the transposed problem: the mirror offset's weight, transposed (see the module docstring)
        grad_x = implicit_forward(grad_out, transposed_weight(weight), None, neighbors, plan)
    if need_weight:
        grad_w = implicit_weight_grad(grad_out, features, neighbors, plan)
    return grad_x, grad_w


@functools.cache
def _weight_grad_kernel(scalar_name: str, tm: int, tci: int, tco: int, ordered: bool, copy_transpose: bool) -> Any:
    """The weight gradient for operands of Warp type ``scalar_name``: a block per (offset o, chunk c of row tiles,
    input-channel tile i, output-channel tile j) writes partials[c, o] over (i, j). ``ordered``: grad_out rows through
    the schedule's order; ``copy_transpose``: multiply a copy of the gathered tile's transpose
    (``WEIGHT_GRAD_COPY_TRANSPOSE``)."""
    scalar = getattr(wp, scalar_name)

    @wp.kernel(module="unique", module_options=_OPTIONS)
    def implicit_weight_grad(features: wp.array2d(dtype=scalar), grad_out: wp.array2d(dtype=scalar),
                             neighbors: wp.array2d(dtype=wp.int32), mask: wp.array2d(dtype=wp.int32),
                             order: wp.array(dtype=wp.int32), chunk_tiles: int,
                             partials: wp.array4d(dtype=wp.float32)):
        oc, ij = wp.tid()
        chunks = partials.shape[0]
        o = oc / chunks
        c = oc - o * chunks
        tiles_co = (partials.shape[3] + tco - 1) / tco
        i = ij / tiles_co
        j = ij - i * tiles_co
        n = neighbors.shape[1]
        lanes = wp.tile_arange(tm, dtype=wp.int32)
        acc = wp.tile_zeros(shape=(tci, tco), dtype=wp.float32)
        first = c * chunk_tiles
        for t in range(first, wp.min(first + chunk_tiles, mask.shape[0])):
            if mask[t, o] != 0:  # uniform per block
                row = t * tm
                # rows past N read index 0 from the table (and the order): made -1, so that they add nothing
                past = wp.tile_map(wp.sub, lanes, n - row)
                idx = wp.tile_map(row_or_none, wp.tile_load(neighbors[o], shape=tm, offset=row), past)
                a = wp.tile_load_indexed(features, indices=idx, shape=(tm, tci), offset=(0, i * tci), axis=0)
                if wp.static(ordered):
                    src = wp.tile_map(row_or_none, wp.tile_load(order, shape=tm, offset=row), past)
                    g = wp.tile_load_indexed(grad_out, indices=src, shape=(tm, tco), offset=(0, j * tco), axis=0)
                else:
                    g = wp.tile_load(grad_out, shape=(tm, tco), offset=(row, j * tco))
                if wp.static(copy_transpose):
                    wp.tile_matmul(wp.tile_astype(wp.tile_transpose(a), dtype=scalar), g, acc)
                else:
                    wp.tile_matmul(wp.tile_transpose(a), g, acc)
        wp.tile_store(partials[c, o], acc, offset=(i * tci, j * tco))

    return implicit_weight_grad


def weight_grad_chunks(like: torch.Tensor, row_tiles: int, blocks_per_chunk: int) -> int:
    """Chunks of row tiles the weight gradient splits N into: on CUDA enough for about ``WEIGHT_GRAD_BLOCKS`` blocks
    (an offset's 4 channel tiles alone give 108 blocks for 128 channels, too few for a GPU), one on the CPU (which
    runs the blocks one after another anyway)."""
    if like.device.type != "cuda":
        return 1
    return max(1, min(row_tiles, -(-WEIGHT_GRAD_BLOCKS // blocks_per_chunk)))


def implicit_weight_grad(grad_out: torch.Tensor, features: torch.Tensor, neighbors: torch.Tensor,
                         plan: Schedule | None = None, chunks: int | None = None) -> torch.Tensor:
    """grad weight [K, C_in, C_out] in features' dtype: grad_w[o] = sum_i x[neighbors[o, i]]^T grad_out[i] over the
    i with a neighbour (grad_out [N, C_out], features [N, C_in], one dtype), accumulated in float32; ``plan`` as
    ``implicit_forward``'s. ``chunks`` (default ``weight_grad_chunks``): the row tiles are cut into this many
    contiguous chunks, whose float32 partials torch adds (a fixed order: the same sums on every run)."""
    (n, c_in), c_out, num_offsets = features.shape, grad_out.shape[1], neighbors.shape[0]
    if n == 0:
        return torch.zeros((num_offsets, c_in, c_out), dtype=features.dtype, device=features.device)
    if plan is None:
        plan = schedule(neighbors)
    tci, tco, threads = weight_grad_tiles(c_in, c_out)
    channel_tiles = -(-c_in // tci) * -(-c_out // tco)
    row_tiles = plan.mask.shape[0]
    if chunks is None:
        chunks = weight_grad_chunks(features, row_tiles, num_offsets * channel_tiles)
    chunk_tiles = -(-row_tiles // max(1, min(chunks, row_tiles)))
    chunks = -(-row_tiles // chunk_tiles)  # none empty
    partials = torch.empty((chunks, num_offsets, c_in, c_out), dtype=torch.float32, device=features.device)
    threads = _threads(features, threads)
    kernel = _weight_grad_kernel(_DTYPES[features.dtype], TILE_M, tci, tco, plan.order is not None,
                                 WEIGHT_GRAD_COPY_TRANSPOSE)
    warp_runtime.launch(kernel, (num_offsets * chunks, channel_tiles, threads),
                        [wc.karg(features), wc.karg(grad_out), wc.karg(plan.table), wc.karg(plan.mask),
                         _order_arg(plan, features), chunk_tiles, wc.karg(partials)], features, block_dim=threads)
    grad = partials[0] if chunks == 1 else partials.sum(0)
    return grad.to(features.dtype)
