"""Warp submanifold convolution: the neighbour table from a CAS hash set over the voxel keys, and the row
gathers and per-output sums around the GEMMs on CUDA (GEMMs are torch's: cuBLAS / MKL).

Neighbour table: insert every voxel's linear key (``warp_common.insert_key``), record each slot's voxel,
then one lookup per (voxel, offset) for the K // 2 offsets before the centre only: a hit of voxel i from
output n through offset o is also the pair (input n, output i) of the mirror offset K - 1 - o, written
by the same thread (no two threads write one entry when coords are unique). On the CPU the lookups are
split over concurrent launches, one per torch thread (Warp's CPU launches are single-threaded).

Convolution: float16 / bfloat16 on CUDA, with ``UNILION_SUBM_IMPLICIT=1`` (``all``: float32 too; off by default
until timed on a GPU), by the implicit GEMM of ``warp_implicit`` (one Warp tile kernel a pass, reading the neighbour
table directly; ``uses_implicit``; ``UNILION_SUBM_IMPLICIT_ORDER=1`` sorts its rows by neighbour pattern); everything
else by
``reference.driver_functions``. On CUDA these Warp kernels gather every pair's input row and sum each output's
pair rows of the per-offset GEMMs (deterministic, no atomics). On the CPU, where Warp runs kernels on one thread,
unvectorised across rows (3-4x slower than torch's row copies measured on 1e5 x 128 rows), the tiled CPU driver
runs on torch's gathers, GEMMs and sparse sums.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import torch

from unilion.kernels import warp_common as wc
from unilion.kernels import warp_runtime
from unilion.kernels.hash_unique.warp import table_capacity
from unilion.kernels.subm_conv import reference, warp_implicit
from unilion.kernels.subm_conv.reference import Int3

wp = wc.wp

def cpu_parallel(run: Callable[[int, int], None], n: int, min_rows: int = 4096) -> None:
    """``run(first, count)`` over contiguous row ranges covering [0, n), one per torch CPU thread, concurrently.

    Warp runs a CPU launch on one thread and releases the GIL meanwhile, so launches from several Python
    threads run in parallel; ``run`` must write disjoint entries for disjoint ranges and launch kernels of this
    module only (loaded here first, so that no two threads load it).
    """
    parts = max(1, min(torch.get_num_threads(), n // min_rows))
    if parts == 1:
        run(0, n)
        return
    wp.load_module(sys.modules[__name__], device="cpu")
    bounds = [n * p // parts for p in range(parts + 1)]
    futures = [wc.cpu_pool().submit(run, bounds[p], bounds[p + 1] - bounds[p]) for p in range(1, parts)]
    run(bounds[0], bounds[1])
    for future in futures:
        future.result()


@wp.kernel
def insert_voxels(coords: wp.array2d(dtype=wp.int32), shape_xyz: wp.vec3l, table: wp.array(dtype=wp.int64),
                  mask: wp.int64, centre: int, slot_of: wp.array(dtype=wp.int64), owner: wp.array(dtype=wp.int32),
                  neighbors: wp.array2d(dtype=wp.int32), duplicates: wp.array(dtype=wp.int64)):
    """Insert voxel i's linear key (coords inside the grid): slot_of[i] = its slot, owner[slot] = a voxel inserted
    there (the last writer among duplicates), and the centre offset's row of the table (every voxel its own
    neighbour); thread 0 zeroes the duplicate count (added to by later launches only)."""
    i = wp.tid()
    slot = wc.insert_key(table, mask, wc.coords_key(coords, i, wp.vec3l(1, 1, 1), shape_xyz))
    slot_of[i] = slot
    owner[slot] = i
    neighbors[centre, i] = i
    if i == 0:
        duplicates[0] = wp.int64(0)


@wp.kernel
def count_duplicates(slot_of: wp.array(dtype=wp.int64), owner: wp.array(dtype=wp.int32),
                     duplicates: wp.array(dtype=wp.int64)):
    """A voxel whose slot another voxel claimed shares its key (of each group of equal keys, all but one); for a
    kernel of one offset, or on the CPU (``lookup_neighbors`` counts them otherwise)."""
    i = wp.tid()
    if owner[slot_of[i]] != i:
        wp.atomic_add(duplicates, 0, wp.int64(1))


@wp.kernel
def lookup_neighbors(coords: wp.array2d(dtype=wp.int32), table: wp.array(dtype=wp.int64),
                     owner: wp.array(dtype=wp.int32), mask: wp.int64, shape_zyx: wp.vec3i, kernel_zyx: wp.vec3i,
                     dilation_zyx: wp.vec3i, first: int, per_thread: int, count: int,
                     slot_of: wp.array(dtype=wp.int64), duplicates: wp.array(dtype=wp.int64),
                     neighbors: wp.array2d(dtype=wp.int32)):
    """Thread (t, g), voxel n = first + t: offsets o in [g * per_thread, (g + 1) * per_thread) before the centre;
    the voxel at coords[n] + displacement(o), if any, is written to [o, n] and, mirrored, to [K - 1 - o, it].
    With ``count`` 1, thread (t, 0) also counts voxel n as a duplicate if another voxel claimed its slot
    (``count_duplicates``'s test folded in: one launch fewer; CUDA only, as Warp's CPU atomics are plain adds and
    the CPU lookups run as concurrent launches)."""
    t, g = wp.tid()
    n = first + t
    if count == 1 and g == 0 and owner[slot_of[n]] != n:
        wp.atomic_add(duplicates, 0, wp.int64(1))
    num_offsets = neighbors.shape[0]
    b = wp.int64(coords[n, 0])
    for o in range(g * per_thread, wp.min((g + 1) * per_thread, num_offsets / 2)):
        ix = o % kernel_zyx[2]
        iy = (o / kernel_zyx[2]) % kernel_zyx[1]
        iz = o / (kernel_zyx[2] * kernel_zyx[1])
        z = coords[n, 1] + (iz - kernel_zyx[0] / 2) * dilation_zyx[0]
        y = coords[n, 2] + (iy - kernel_zyx[1] / 2) * dilation_zyx[1]
        x = coords[n, 3] + (ix - kernel_zyx[2] / 2) * dilation_zyx[2]
        if z >= 0 and z < shape_zyx[0] and y >= 0 and y < shape_zyx[1] and x >= 0 and x < shape_zyx[2]:
            key = ((b * wp.int64(shape_zyx[0]) + wp.int64(z)) * wp.int64(shape_zyx[1]) + wp.int64(y)) \
                * wp.int64(shape_zyx[2]) + wp.int64(x)
            probe = wc.hash_slot(key, mask)
            searching = int(1)
            while searching == 1:
                found = table[probe]
                if found == key:
                    i = owner[probe]
                    neighbors[o, n] = i
                    neighbors[num_offsets - 1 - o, i] = n
                    searching = 0
                elif found == wc.EMPTY:
                    searching = 0
                else:
                    probe = (probe + wp.int64(1)) & mask


def neighbors(coords: torch.Tensor, spatial_shape: Int3, kernel_size: Int3, dilation: Int3,
              fold_duplicates: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """coords int32 [N, 4] (b, z, y, x) -> (neighbors int32 [K, N], number of duplicated coords: an int64 [1]
    tensor on coords' device, read by the caller with its other counts). ``fold_duplicates``: count duplicates in
    the lookup launch (default: on CUDA; on the CPU it makes the lookups one launch)."""
    n = coords.shape[0]
    num_offsets = kernel_size[0] * kernel_size[1] * kernel_size[2]
    device = coords.device
    table_out = torch.full((num_offsets, n), -1, dtype=torch.int32, device=device)
    if n == 0:
        return table_out, torch.zeros(1, dtype=torch.int64, device=device)
    coords = coords.contiguous()
    z_size, y_size, x_size = spatial_shape
    capacity = table_capacity(n)
    # One fill for the hash table (int64 [capacity], empty = -1), the slot owners (int32 [capacity], viewed from
    # capacity / 2 int64 words of -1), the duplicate count (zeroed by the insert) and slot_of (written whole).
    owners_end = capacity + capacity // 2
    scratch = torch.full((owners_end + 1 + n,), -1, dtype=torch.int64, device=device)
    table, owner = scratch[:capacity], scratch[capacity:owners_end].view(torch.int32)
    duplicates, slot_of = scratch[owners_end:owners_end + 1], scratch[owners_end + 1:]
    wc.launch(insert_voxels, n, [wc.karg(coords), wc.vector(wp.vec3l, x_size, y_size, z_size), wc.karg(table),
                                 capacity - 1, num_offsets // 2, wc.karg(slot_of), wc.karg(owner), wc.karg(table_out),
                                 wc.karg(duplicates)], coords)
    folded = (device.type == "cuda" if fold_duplicates is None else fold_duplicates) and num_offsets > 1
    if not folded:
        wc.launch(count_duplicates, n, [wc.karg(slot_of), wc.karg(owner), wc.karg(duplicates)], coords)
    if num_offsets > 1:
        # CUDA: a thread per (voxel, offset). CPU: all offsets of a voxel per thread (~25% faster), and the
        # voxels split over a few concurrent launches (no two threads write one entry).
        half = num_offsets // 2
        per_thread = 1 if device.type == "cuda" else half
        args = [wc.karg(coords), wc.karg(table), wc.karg(owner), capacity - 1, wc.vector(wp.vec3i, *spatial_shape),
                wc.vector(wp.vec3i, *kernel_size), wc.vector(wp.vec3i, *dilation)]

        def lookup(first: int, count: int) -> None:
            wc.launch(lookup_neighbors, (count, -(-half // per_thread)),
                      args + [first, per_thread, int(folded), wc.karg(slot_of), wc.karg(duplicates),
                              wc.karg(table_out)], coords)

        if device.type == "cuda" or folded:
            lookup(0, n)
        else:
            cpu_parallel(lookup, n)
    return table_out, duplicates


# Rows -------------------------------------------------------------------------------------------------------


@wp.kernel
def gather_rows(src: wp.array2d(dtype=Any), index: wp.array(dtype=wp.int64), lanes: int, out: wp.array2d(dtype=Any)):
    row, lane = wp.tid()
    s = wp.int32(index[row])
    for c in range(lane, out.shape[1], lanes):
        out[row, c] = src[s, c]


_WORD = wp.types.vector(4, wp.int32)


def _words(tensor: torch.Tensor) -> tuple[Any, int]:
    """A contiguous [R, C] tensor of any dtype as a Warp [R, w] array of 16-byte words (int32 4-vectors), and w;
    or as itself (one element a word) where its rows are not whole words."""
    rows, channels = tensor.shape
    row_bytes = channels * tensor.element_size()
    if row_bytes % 16 or row_bytes == 0:
        return wc.karg(tensor), channels
    words = row_bytes // 16
    return warp_runtime.reinterpreted_array(tensor, (rows, words), _WORD), words


def warp_gather(src: torch.Tensor, index: torch.Tensor, out: torch.Tensor) -> None:
    """out[i] = src[index[i]]: src [M, C], index int64 [m], out [m, C] (contiguous); rows copied as 16-byte words."""
    src_words, words = _words(src)
    lanes = wc.channel_lanes(src, words)
    wc.launch(gather_rows, (index.shape[0], lanes), [src_words, wc.karg(index), lanes, _words(out)[0]], src)


@wp.kernel
def gather_two_rows(g: wp.array2d(dtype=Any), g_index: wp.array(dtype=wp.int64), x: wp.array2d(dtype=Any),
                    x_index: wp.array(dtype=wp.int64), lanes: int, g_out: wp.array2d(dtype=Any),
                    x_out: wp.array2d(dtype=Any)):
    """Thread (row, lane): g_out[row] = g[g_index[row]]; x_out[row] = x[x_index[row]], or zeros where x_index[row]
    is negative. x rows are integer words (``_integer_words``), so v - v is an exact zero whatever v holds."""
    row, lane = wp.tid()
    s = wp.int32(g_index[row])
    for c in range(lane, g_out.shape[1], lanes):
        g_out[row, c] = g[s, c]
    q = x_index[row]
    if q >= wp.int64(0):
        t = wp.int32(q)
        for c in range(lane, x_out.shape[1], lanes):
            x_out[row, c] = x[t, c]
    else:
        for c in range(lane, x_out.shape[1], lanes):
            v = x[0, c]
            x_out[row, c] = v - v


def _integer_words(tensor: torch.Tensor) -> tuple[Any, int]:
    """A contiguous [R, C] tensor's rows as integers: int32 4-vectors (16-byte words), int32 or int16 scalars, the
    widest that divides a row; and the words a row."""
    rows, row_bytes = tensor.shape[0], tensor.shape[1] * tensor.element_size()
    for size, dtype in ((16, _WORD), (4, wp.int32), (2, wp.int16)):
        if row_bytes % size == 0:
            return warp_runtime.reinterpreted_array(tensor, (rows, row_bytes // size), dtype), row_bytes // size
    raise ValueError(f"tensor: rows of {row_bytes} bytes are not whole int16 words")


def warp_gather_pairs(g: torch.Tensor, g_index: torch.Tensor, g_out: torch.Tensor, x: torch.Tensor,
                      x_index: torch.Tensor, x_out: torch.Tensor) -> None:
    """``reference.GatherPairs`` in one launch (the backward's two gathers, x's padding rows zeroed): g [N, C_out],
    x [N, C_in] (N >= 1), indices int64 [R], outputs [R, C] (contiguous)."""
    if g_index.shape[0] == 0:
        return
    g_words, g_width = _words(g)
    x_words, x_width = _integer_words(x)
    lanes = wc.channel_lanes(g, max(g_width, x_width))
    wc.launch(gather_two_rows, (g_index.shape[0], lanes),
              [g_words, wc.karg(g_index), x_words, wc.karg(x_index), lanes, _words(g_out)[0],
               _integer_words(x_out)[0]], g)


def _pair_sum_rows(out: torch.Tensor, product: torch.Tensor) -> tuple[Any, Any, int]:
    """(out rows, product rows, elements a vector) for the pair sums: 16-byte vectors where both are float32 /
    float64 rows of whole vectors, float16 product rows as 8-vectors (16 bytes) into float32 8-vectors, else
    scalars."""
    rows, channels = out.shape
    if out.dtype == product.dtype and out.dtype in (torch.float32, torch.float64):
        (out_rows, width), product_rows = wc.row_vectors(out), wc.row_vectors(product)[0]
        return out_rows, product_rows, width
    if out.dtype == torch.float32 and product.dtype == torch.float16 and channels % 8 == 0 and channels:
        return (warp_runtime.reinterpreted_array(out, (rows, channels // 8), wp.types.vector(8, wp.float32)),
                warp_runtime.reinterpreted_array(product, (product.shape[0], channels // 8),
                                                  wp.types.vector(8, wp.float16)), 8)
    return wc.karg(out), wc.karg(product), 1


def warp_sum_pairs(out: torch.Tensor, product: torch.Tensor, rulebook: reference.Rulebook) -> None:
    """``reference.PairSum``: out [N, C] += each output's pair rows of product [P, C], a vector of 16 bytes (or 8
    float16 into float32) at a time where the rows allow (``_pair_sum_rows``)."""
    row_start, rows = reference.output_pairs(rulebook, warp_output_pairs)
    out_rows, product_rows, width = _pair_sum_rows(out, product)
    lanes = wc.channel_lanes(out, out.shape[1] // width)
    wc.launch(wc.sum_segment_rows, (out.shape[0], lanes),
              [product_rows, wc.karg(row_start), wc.karg(rows), lanes, out_rows], out)


# The gathered driver's layout -------------------------------------------------------------------------------


@wp.func
def block_of_row(meta: wp.array2d(dtype=wp.int64), row: wp.int64) -> int:
    """The block holding padded row ``row``: the last whose first padded row (meta[0]) is at most it."""
    lo = int(0)
    hi = meta.shape[1] - 1
    while lo < hi:
        mid = (lo + hi + 1) / 2
        if meta[0, mid] <= row:
            lo = mid
        else:
            hi = mid - 1
    return lo


@wp.kernel
def pad_pair_rows(meta: wp.array2d(dtype=wp.int64), in_index: wp.array(dtype=wp.int64),
                  out_index: wp.array(dtype=wp.int64), padded_in: wp.array(dtype=wp.int64),
                  padded_out: wp.array(dtype=wp.int64), out_rows: wp.array(dtype=wp.int64),
                  real: wp.array(dtype=wp.bool)):
    """Padded row r: its block's pair (real first row + r's place in the block) or padding (in 0, out -1)."""
    r = wp.tid()
    row = wp.int64(r)
    b = block_of_row(meta, row)
    local = row - meta[0, b]
    if local < meta[2, b]:
        at = meta[1, b] + local
        q = out_index[at]
        padded_in[r] = in_index[at]
        padded_out[r] = q
        out_rows[r] = q
        real[r] = True
    else:
        padded_in[r] = wp.int64(0)
        padded_out[r] = wp.int64(-1)
        out_rows[r] = wp.int64(0)
        real[r] = False


def warp_pad_rows(rulebook: reference.Rulebook, meta: torch.Tensor, padded_rows: int
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``reference.PadRows`` in one launch (the torch one takes about a dozen ops)."""
    device = meta.device
    padded_in, padded_out, out_rows = (torch.empty(padded_rows, dtype=torch.int64, device=device) for _ in range(3))
    real = torch.empty(padded_rows, dtype=torch.bool, device=device)
    wc.launch(pad_pair_rows, padded_rows, [wc.karg(meta), wc.karg(rulebook.in_index), wc.karg(rulebook.out_index),
                                           wc.karg(padded_in), wc.karg(padded_out), wc.karg(out_rows), wc.karg(real)],
              meta)
    return padded_in, padded_out, out_rows, real


@wp.kernel
def count_output_pairs(neighbors: wp.array2d(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """counts[n]: output n's pairs (its neighbours through every offset but the centre)."""
    n = wp.tid()
    num_offsets = neighbors.shape[0]
    c = int(0)
    for o in range(num_offsets):
        if o != num_offsets / 2 and neighbors[o, n] >= 0:
            c += 1
    counts[n] = c


@wp.kernel
def fill_output_pairs(neighbors: wp.array2d(dtype=wp.int32), meta: wp.array2d(dtype=wp.int64),
                      out_index: wp.array(dtype=wp.int64), row_start: wp.array(dtype=wp.int32),
                      rows: wp.array(dtype=wp.int32)):
    """Output n's padded rows in block order, from row_start[n]: in block b (offset meta[4, b]) n's pair sits at
    its place among the offset's pairs, which are sorted by output (a binary search over them)."""
    n = wp.tid()
    j = row_start[n]
    key = wp.int64(n)
    for b in range(meta.shape[1]):
        if neighbors[int(meta[4, b]), n] >= 0:
            lo = meta[1, b]
            hi = lo + meta[2, b] - wp.int64(1)
            while lo < hi:
                mid = (lo + hi) / wp.int64(2)
                if out_index[mid] < key:
                    lo = mid + wp.int64(1)
                else:
                    hi = mid
            rows[j] = wp.int32(meta[0, b] + lo - meta[1, b])
            j += 1


def warp_output_pairs(rulebook: reference.Rulebook) -> tuple[torch.Tensor, torch.Tensor]:
    """``reference.CsrBuild``: for a bucketed layout (``reference.bucketed_pairs``), two launches and a prefix sum
    over its source rulebook; any other rulebook through ``reference.torch_output_pairs``."""
    source = rulebook.cache.get("pair_source")
    if source is None:
        return reference.torch_output_pairs(rulebook)
    original, meta = source
    table = original.neighbors
    n = table.shape[1]
    counts = torch.empty(n, dtype=torch.int32, device=table.device)
    wc.launch(count_output_pairs, n, [wc.karg(table), wc.karg(counts)], table)
    row_start = reference.csr_row_start(counts)
    rows = torch.empty(rulebook.cache["valid_pairs"], dtype=torch.int32, device=table.device)
    wc.launch(fill_output_pairs, n, [wc.karg(table), wc.karg(meta), wc.karg(original.out_index), wc.karg(row_start),
                                     wc.karg(rows)], table)
    return row_start, rows


# The CPU driver's schedule ----------------------------------------------------------------------------------


@wp.kernel
def count_tile_pairs(neighbors: wp.array2d(dtype=wp.int32), tile_rows: int, first_tile: int,
                     per_piece: wp.array2d(dtype=wp.int64), row_count: wp.array(dtype=wp.int64)):
    """Thread = tile t: its pairs per offset (the centre left out) and each of its outputs' pairs (row_count zeroed
    before). Offsets outside, outputs inside: each offset's row of the table is read in order."""
    t = first_tile + wp.tid()
    num_offsets = neighbors.shape[0]
    first = t * tile_rows
    last = wp.min(first + tile_rows, neighbors.shape[1])
    for o in range(num_offsets):
        if o != num_offsets / 2:
            count = wp.int64(0)
            n = first
            while n < last:  # while, not range(): cheaper loops on the CPU
                if neighbors[o, n] >= 0:
                    count += wp.int64(1)
                    row_count[n] = row_count[n] + wp.int64(1)
                n += 1
            per_piece[t, o] = count


@wp.kernel
def fill_tile_pairs(neighbors: wp.array2d(dtype=wp.int32), tile_rows: int, first_tile: int,
                    piece_row: wp.array2d(dtype=wp.int64), tile_start: wp.array(dtype=wp.int64),
                    row_start: wp.array(dtype=wp.int64), filled: wp.array(dtype=wp.int64),
                    in_tiled: wp.array(dtype=wp.int64), col: wp.array(dtype=wp.int64)):
    """Thread = tile t, offsets in order, outputs in order within each: a pair goes to the next row of its (tile,
    offset) piece (piece_row starts at the piece's first row in the tile's block) and to its output's next CSR slot
    (row_start + filled, filled zeroed before), so the CSR lists each output's pairs by offset."""
    t = first_tile + wp.tid()
    num_offsets = neighbors.shape[0]
    first = t * tile_rows
    last = wp.min(first + tile_rows, neighbors.shape[1])
    for o in range(num_offsets):
        if o != num_offsets / 2:
            row = piece_row[t, o]
            base = tile_start[t]
            n = first
            while n < last:
                i = neighbors[o, n]
                if i >= 0:
                    in_tiled[base + row] = wp.int64(i)
                    col[row_start[n] + filled[n]] = row
                    filled[n] = filled[n] + wp.int64(1)
                    row += wp.int64(1)
                n += 1


def warp_plan_arrays(rulebook: reference.Rulebook, tile_rows: int
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``reference.PlanArrays`` in two passes of a thread per tile, the tiles split over concurrent launches
    (each tile writes only its own entries). Same arrays as ``reference.torch_plan_arrays``, up to 2x faster."""
    table = rulebook.neighbors
    num_offsets, n = table.shape
    num_tiles = -(-n // tile_rows)
    per_piece = torch.zeros((num_tiles, num_offsets), dtype=torch.int64)
    row_count = torch.zeros(n, dtype=torch.int64)
    common = [wc.karg(table), tile_rows]
    cpu_parallel(lambda first, count: wc.launch(count_tile_pairs, count, common + [
        first, wc.karg(per_piece), wc.karg(row_count)], table), num_tiles, min_rows=1)
    row_start = torch.zeros(n + 1, dtype=torch.int64)
    torch.cumsum(row_count, 0, out=row_start[1:])
    tile_start = torch.zeros(num_tiles + 1, dtype=torch.int64)
    torch.cumsum(per_piece.sum(1), 0, out=tile_start[1:])
    piece_row = torch.cumsum(per_piece, 1) - per_piece
    in_tiled = torch.empty(rulebook.starts[-1], dtype=torch.int64)
    col = torch.empty_like(in_tiled)
    filled = torch.zeros(n, dtype=torch.int64)
    cpu_parallel(lambda first, count: wc.launch(fill_tile_pairs, count, common + [
        first, wc.karg(piece_row), wc.karg(tile_start), wc.karg(row_start), wc.karg(filled), wc.karg(in_tiled),
        wc.karg(col)], table), num_tiles, min_rows=1)
    return in_tiled, col, per_piece, row_start


def _cuda_rows(features: torch.Tensor) -> reference.RowKernels:
    return warp_gather, warp_sum_pairs, warp_pad_rows, warp_gather_pairs


driver_forward, driver_backward = reference.driver_functions(_cuda_rows, warp_plan_arrays)

# The implicit GEMM (``warp_implicit``) for float16 / bfloat16 features on CUDA with "1" (float32 too with "all", for
# timings against cuBLAS); off by default until it has run and been timed on a GPU (its kernels are tested on the CPU,
# and on CUDA by tests/test_subm_implicit.py). Float32 stays on the gathered driver (cuBLAS float32 GEMMs), the CPU
# on the tiled one.
_IMPLICIT_MODE = os.environ.get("UNILION_SUBM_IMPLICIT", "0")
IMPLICIT_HALF = _IMPLICIT_MODE in ("1", "all")
# "1": the implicit GEMM walks the rows sorted by neighbour pattern (``warp_implicit.schedule``: fewer GEMM rows, rows
# stored scattered; untimed, hence off by default)
IMPLICIT_ORDERED = os.environ.get("UNILION_SUBM_IMPLICIT_ORDER", "0") == "1"
IMPLICIT_DEVICES = {"cuda"}  # device types that take it (tests add "cpu", where Warp runs the tile kernels too)
_IMPLICIT_DTYPES = (torch.float16, torch.bfloat16, torch.float32) if _IMPLICIT_MODE == "all" else (
    torch.float16, torch.bfloat16)


def uses_implicit(features: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether ``forward`` / ``backward`` run the implicit GEMM for these features [N, C_in] and weight [K, C_in,
    C_out]: ``IMPLICIT_HALF`` on, a device type of ``IMPLICIT_DEVICES``, a dtype of ``_IMPLICIT_DTYPES`` (the half
    types; float32 too with ``UNILION_SUBM_IMPLICIT=all``), ``implicit_supported``."""
    return (IMPLICIT_HALF and features.device.type in IMPLICIT_DEVICES and features.dtype in _IMPLICIT_DTYPES
            and warp_implicit.implicit_supported(features, weight))


def implicit_schedule(rulebook: reference.Rulebook) -> warp_implicit.Schedule:
    """``warp_implicit.schedule`` of the rulebook's table (rows ordered as ``IMPLICIT_ORDERED`` says), built once and
    cached with it: every layer over the same voxels, forward and backward, walks the same schedule."""
    key = ("implicit_schedule", warp_implicit.TILE_M, IMPLICIT_ORDERED)
    plan = rulebook.cache.get(key)
    if plan is None:
        plan = rulebook.cache[key] = warp_implicit.schedule(rulebook.neighbors, IMPLICIT_ORDERED)
    return plan


def forward(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, rulebook: reference.Rulebook
            ) -> torch.Tensor:
    """``reference.forward``: the implicit GEMM where ``uses_implicit``, else the drivers."""
    if uses_implicit(features, weight):
        return warp_implicit.implicit_forward(features, weight, bias, rulebook.neighbors, implicit_schedule(rulebook))
    return driver_forward(features, weight, bias, rulebook)


def backward(grad_out: torch.Tensor, features: torch.Tensor, weight: torch.Tensor, rulebook: reference.Rulebook,
             need_features: bool, need_weight: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``reference.backward``: the implicit GEMM where ``uses_implicit``, else the drivers."""
    if uses_implicit(features, weight):  # grad_out: contiguous, in features' dtype (the autograd Function's)
        return warp_implicit.implicit_backward(grad_out, features, weight, rulebook.neighbors, need_features,
                                               need_weight, implicit_schedule(rulebook))
    return driver_backward(grad_out, features, weight, rulebook, need_features, need_weight)
