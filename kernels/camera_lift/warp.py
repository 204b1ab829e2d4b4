"""Warp camera lift and depth projection.

Lift: one fused kernel per (batch, camera, group of ``pixel_lanes`` neighbouring pixels: 64 on the CPU, 1 on
CUDA) keeps each pixel's K most probable bins in one pass over the D bins, read in place in their
(D, H*W) layout, unprojects them and writes each candidate's voxel key (-1 outside), kept bin and weight.
The top-k of float32 probabilities runs on packed keys (probability bits and bin in one exact float64)
through a max / min insertion over lane vectors, which the CPU vectorises; float64 keeps an insertion
list. The foundation's unique merges the keys; the candidates are grouped by voxel in candidate order (a
counting sort on the CPU's one thread, a stable sort on CUDA) and one thread per voxel sums weight * feature
rows (a gather: no float atomics, each output row written once, the same sums on every run). Backward: one
kernel per pixel gathers its candidates' voxel gradients into the feature row and the probability gradients.
Rows move as 16-byte (CUDA) or 32-byte (CPU) vectors.

On CUDA the lift is host-bound launched one kernel at a time (about 0.24 ms of kernels in a 2.6 ms call on the
H100 machine), so it runs as ``lift_forward_bounded``, which has no host sync (buffers sized by the candidate count,
the voxel count left on the device), replayed as one CUDA graph per input shape (``kernels/cuda_graphs.py``). The
shapes depend only on the image size and camera count: the graph captured on a model's first frame serves every
later one; the geometry (``params``) is an input. ``UNILION_CUDA_GRAPHS=0``: launch by launch, as on the CPU.

The geometry kernels are compiled without floating-point contraction (``fuse_fp`` off), so they round
exactly as the reference does, on CPU and CUDA alike. On the CPU the per-pixel and per-voxel kernels run
in concurrent shards (Warp runs one CPU launch on one thread); the sums then follow candidate order, so
CPU results do not depend on the shard count; CUDA sums in the same order.
"""

# No ``from __future__ import annotations``: Warp evaluates kernel annotations, some of them closure types.
import functools
from typing import Any, NamedTuple

import torch

from unilion.kernels import cuda_graphs
from unilion.kernels import warp_common as wc
from unilion.kernels.camera_lift.reference import MIN_DEPTH, LiftGrid
from unilion.kernels.hash_unique.warp import DENSE_MAX_CELLS, unique_coords, unique_coords_unsynced

wp = wc.wp

_GEOMETRY_OPTIONS = {"enable_backward": False, "fuse_fp": False}
wp.set_module_options({"enable_backward": False})


@wp.func
def voxel_key(p: wp.vec3d, low: wp.vec3d, size: wp.vec3d, upper: wp.vec3d, shape_xyz: wp.vec3l,
              b: wp.int64) -> wp.int64:
    """Key of the voxel holding ``p`` in sample ``b``, or -1 outside the half-open range (as voxelize)."""
    valid = int(1)
    cell = wp.vec3l()
    for axis in range(3):
        f = (p[axis] - low[axis]) / size[axis]
        # floor(f) in [0, upper) <=> 0 <= f < upper (upper is whole), and there floor is truncation: no libm
        # floor call. False for NaN and Inf.
        if f >= wp.float64(0.0) and f < upper[axis]:
            cell[axis] = wp.int64(f)
        else:
            valid = 0
    key = wp.int64(-1)
    if valid == 1:
        key = ((b * shape_xyz[2] + cell[2]) * shape_xyz[1] + cell[1]) * shape_xyz[0] + cell[0]
    return key


# Packed top-k keys: ordered(probability bits) * 2^b + (2^b - 1 - bin), exact float64 integers while
# |ordered| < 2^31 and 2^b (b = bin_bits(D)) <= 2^MAX_BIN_BITS; the largest key is the most probable bin, the lower
# bin on ties. max / min over them vectorise on the CPU, where an insertion list costs a branch miss a step.
MAX_BIN_BITS = 22
ONE_F32_BITS = wp.constant(wp.int32(0x3F800000))  # 1.0f


def packed_top_k(dtype: torch.dtype, depth_bins: int) -> bool:
    """Whether the top-k runs on packed keys (float32 probabilities, at most 2^MAX_BIN_BITS bins)."""
    return dtype == torch.float32 and depth_bins <= 1 << MAX_BIN_BITS


def bin_bits(depth_bins: int) -> int:
    """Low bits of a packed key that hold the bin: 2^bits >= depth_bins."""
    return (depth_bins - 1).bit_length()


def pixel_lanes(device: torch.device, hw: int) -> int:
    """Pixels a lift thread handles: on the CPU up to 64 neighbours (a power of two dividing H*W), walked in
    step so that the top-k runs on lane vectors and each bin's probabilities are whole cache lines (64 lanes
    ran 2x faster than 16, and as fast as 16 on a transposed copy); on CUDA one, neighbouring threads reading
    neighbouring pixels."""
    lanes = 1 if device.type == "cuda" else 64
    while hw % lanes:
        lanes //= 2
    return lanes


@functools.cache
def _candidates_kernel(k: int, scalar_name: str, lanes: int, packed: bool) -> Any:
    """Top-k + unprojection + voxel key kernel for probabilities of type ``scalar_name``, ``lanes`` pixels a
    thread, top-k on packed keys (float32) or by an insertion list."""
    scalar = getattr(wp, scalar_name)
    values_t = wp.types.vector(length=k, dtype=scalar)
    bins_t = wp.types.vector(length=k, dtype=wp.int32)
    bits_t = wp.types.vector(length=lanes, dtype=wp.int32)
    keys_t = wp.types.vector(length=lanes, dtype=wp.float64)
    best_keys_t = wp.types.matrix(shape=(k, lanes), dtype=wp.float64)
    # -march=native (CPU builds only) lets the lane vectors use the host's widest registers
    options = {**_GEOMETRY_OPTIONS, "max_unroll": max(16, k, lanes),
               "cpu_compiler_flags": "-march=native -mprefer-vector-width=512"}

    @wp.func
    def write_candidates(t: int, bn: int, pix: int, best_bin: bins_t, params: wp.array2d(dtype=wp.float64),
                         cams: int, width: int, pixel_step: wp.vec2d, depth: wp.vec2d, low: wp.vec3d, size: wp.vec3d,
                         upper: wp.vec3d, shape_xyz: wp.vec3l, keys: wp.array(dtype=wp.int64),
                         bins: wp.array(dtype=wp.int32)):
        """Unproject pixel t's kept bins and write its candidates' voxel keys and bins."""
        row = pix // width
        u = wp.float64(pix - row * width) * pixel_step[1]
        v = wp.float64(row) * pixel_step[0]
        u2 = params[bn, 12] * u + params[bn, 13] * v + params[bn, 14]
        v2 = params[bn, 15] * u + params[bn, 16] * v + params[bn, 17]
        ray = wp.vec3d(params[bn, 0] * u2 + params[bn, 1] * v2 + params[bn, 2],
                       params[bn, 3] * u2 + params[bn, 4] * v2 + params[bn, 5],
                       params[bn, 6] * u2 + params[bn, 7] * v2 + params[bn, 8])
        b = wp.int64(bn // cams)
        for j in range(k):
            dist = depth[0] + wp.float64(best_bin[j]) * depth[1]
            point = wp.vec3d(params[bn, 9] + dist * ray[0], params[bn, 10] + dist * ray[1],
                             params[bn, 11] + dist * ray[2])
            q = t * k + j
            keys[q] = voxel_key(point, low, size, upper, shape_xyz, b)
            bins[q] = best_bin[j]

    @wp.kernel(module="unique", module_options=options)
    def lift_candidates(offset: int, bits: wp.array3d(dtype=bits_t), probs: wp.array4d(dtype=scalar),
                        bin_bits: int, params: wp.array2d(dtype=wp.float64), cams: int, width: int,
                        pixel_step: wp.vec2d, depth: wp.vec2d, low: wp.vec3d, size: wp.vec3d, upper: wp.vec3d,
                        shape_xyz: wp.vec3l, weight_by_prob: int, keys: wp.array(dtype=wp.int64),
                        bins: wp.array(dtype=wp.int32), weights: wp.array(dtype=scalar),
                        weight_bits: wp.array(dtype=wp.int32)):
        # probs [B*N, H*W / lanes, D, lanes] (any strides); when packed, bits is its int32 view and weight_bits
        # that of weights. One thread per (b*N + n, group of lanes neighbouring pixels).
        tile, _ = wp.tid()
        tile += offset
        groups = probs.shape[1]
        depth_bins = probs.shape[2]
        bn = tile // groups
        g = tile - bn * groups
        if wp.static(packed):
            best_keys = best_keys_t()
            for j in range(k):
                best_keys[j] = keys_t(-wp.inf)
            zero = keys_t()
            one = keys_t(wp.float64(1.0))
            sign = keys_t(wp.float64(-2147483648.0))
            low_bits = (wp.int64(1) << wp.int64(bin_bits)) - wp.int64(1)
            scale = wp.float64(low_bits + wp.int64(1))
            top = wp.float64(low_bits)
            d = int(0)
            while d < depth_bins:
                x = keys_t(bits[bn, g, d])
                # float bits -> ordered integers: negatives (sign bit set) reversed, -0.0 next to +0.0
                neg = wp.min(zero, x)
                ordered = wp.max(x, zero) + wp.cw_mul(wp.min(one, -neg), sign) - neg
                v = ordered * scale + keys_t(top - wp.float64(d))
                for j in range(k):  # insert v: every slot keeps the larger, passes the smaller on
                    held = best_keys[j]
                    best_keys[j] = wp.max(held, v)
                    v = wp.min(held, v)
                d += 1
            for lane in range(lanes):
                pix = g * lanes + lane
                t = bn * groups * lanes + pix
                best_bin = bins_t()
                for j in range(k):
                    key = wp.int64(best_keys[j, lane])  # exact: a whole number below 2^53
                    best_bin[j] = wp.int32(low_bits - (key & low_bits))
                    rank = wp.int32(key >> wp.int64(bin_bits))  # arithmetic shift: floor division
                    # the kept probability's bits, through the int32 view of weights (Warp has no bit cast)
                    value = wp.where(rank >= 0, rank, wp.int32(-2147483648) - rank)
                    weight_bits[t * k + j] = wp.where(weight_by_prob == 1, value, ONE_F32_BITS)
                write_candidates(t, bn, pix, best_bin, params, cams, width, pixel_step, depth, low, size, upper,
                                 shape_xyz, keys, bins)
        else:
            for lane in range(lanes):
                best = values_t(-scalar(wp.inf))
                best_bin = bins_t()
                for j in range(k):
                    best_bin[j] = j  # only -inf / NaN probabilities leave a slot unfilled: keep its bin valid
                threshold = best[k - 1]
                # a while loop: Warp's range() loops cost about twice as much on the CPU here
                d = int(0)
                while d < depth_bins:
                    p = probs[bn, g, d, lane]
                    if p > threshold:  # strict: a later (higher) bin never displaces an equal one
                        carry = p
                        carry_bin = d
                        moving = int(0)
                        for j in range(k):
                            if moving == 1 or carry > best[j]:
                                held = best[j]
                                held_bin = best_bin[j]
                                best[j] = carry
                                best_bin[j] = carry_bin
                                carry = held
                                carry_bin = held_bin
                                moving = 1
                        threshold = best[k - 1]
                    d += 1
                pix = g * lanes + lane
                t = bn * groups * lanes + pix
                for j in range(k):
                    weights[t * k + j] = wp.where(weight_by_prob == 1, best[j], scalar(1.0))
                write_candidates(t, bn, pix, best_bin, params, cams, width, pixel_step, depth, low, size, upper,
                                 shape_xyz, keys, bins)

    return lift_candidates


@functools.cache
def _row_kernels(scalar_name: str, width: int, k: int) -> Any:
    """(sum, backward) row kernels for rows of ``width``-vectors of ``scalar_name`` and k candidates a pixel."""
    scalar = getattr(wp, scalar_name)
    row_t = wp.types.vector(length=width, dtype=scalar)
    voxels_t = wp.types.vector(length=k, dtype=wp.int32)
    weights_t = wp.types.vector(length=k, dtype=scalar)
    options = {"enable_backward": False, "max_unroll": max(16, k)}

    @wp.kernel(module="unique", module_options=options)
    def sum_candidates(offset: int, order: wp.array(dtype=wp.int32), starts: wp.array(dtype=wp.int32),
                       counts: wp.array(dtype=wp.int32), rows: wp.array2d(dtype=row_t),
                       weights: wp.array(dtype=scalar), lanes: int, out: wp.array2d(dtype=row_t)):
        # one thread per (voxel, lane): the voxel's row is the weighted sum of its candidates' feature rows
        # (every voxel has one at least), written by its own lanes (no atomics, no zero-initialised output)
        m, lane = wp.tid()
        m += offset
        if counts[m] == 0:  # past the voxels (the bounded lift runs over its capacity)
            return
        first = starts[m]
        last = first + counts[m]
        q = order[first]
        r = q // k
        w = weights[q]
        c = lane
        while c < rows.shape[1]:  # while, not range(): cheaper loops on the CPU
            out[m, c] = rows[r, c] * w
            c += lanes
        i = first + 1
        while i < last:
            q = order[i]
            r = q // k
            w = weights[q]
            c = lane
            while c < rows.shape[1]:
                out[m, c] = out[m, c] + rows[r, c] * w
                c += lanes
            i += 1

    @wp.kernel(module="unique", module_options=options)
    def backward(offset: int, grad_out: wp.array2d(dtype=row_t), rows: wp.array2d(dtype=row_t),
                 inverse: wp.array(dtype=wp.int64), bins: wp.array(dtype=wp.int32), weights: wp.array(dtype=scalar),
                 lanes: int, depth_bins: int, hw: int, need_rows: int, need_probs: int,
                 grad_rows: wp.array2d(dtype=row_t), grad_probs: wp.array(dtype=scalar)):
        # one thread per (pixel, lane): the pixel's grad_rows row is written once, by its own lanes; grad_probs
        # takes atomics only because lanes > 1 (CUDA) split each dot product
        t, lane = wp.tid()
        t += offset
        voxel = voxels_t()
        w = weights_t()
        for j in range(k):
            v = inverse[t * k + j]
            voxel[j] = wp.where(v >= wp.int64(0), wp.int32(v), -1)
            w[j] = weights[t * k + j]
        dots = weights_t()
        c = lane
        while c < rows.shape[1]:
            acc = row_t()
            feature = rows[t, c]
            for j in range(k):
                if voxel[j] >= 0:
                    g = grad_out[voxel[j], c]
                    acc += g * w[j]
                    dots[j] = dots[j] + wp.dot(feature, g)
            if need_rows == 1:
                grad_rows[t, c] = acc
            c += lanes
        if need_probs == 1:
            bn = t // hw
            pix = t - bn * hw
            for j in range(k):
                if voxel[j] >= 0:
                    wp.atomic_add(grad_probs, (bn * depth_bins + bins[t * k + j]) * hw + pix, dots[j])

    return sum_candidates, backward


def _rows(tensor: torch.Tensor) -> tuple[Any, int]:
    """A contiguous [R, C] float tensor as [R, C / w] w-vectors (``warp_common.vector_rows``), and w: 16 bytes on
    CUDA (one 128-bit load a lane), 32 on the CPU (AVX registers: the row loops run about twice as fast as with 16),
    or narrower where C is not a multiple."""
    return wc.vector_rows(tensor, 16 if tensor.device.type == "cuda" else 32)


def _launch_candidates(depth_probs: torch.Tensor, rows: torch.Tensor, params: torch.Tensor, grid: LiftGrid
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The fused top-k / unprojection kernel: (keys int64 [Q], bins int32 [Q], weights [Q]) of the candidates."""
    batch, cams, depth_bins, height, width = depth_probs.shape
    pixels = rows.shape[0]
    device = rows.device
    keys, bins, weights = grid.candidate_buffers(pixels, rows.dtype, device)
    z_size, y_size, x_size = grid.spatial_shape
    hw = height * width
    lanes = pixel_lanes(device, hw)
    packed = packed_top_k(depth_probs.dtype, depth_bins)
    tiles = depth_probs.view(batch * cams, depth_bins, hw // lanes, lanes).permute(0, 2, 1, 3)  # a view
    bits = tiles.view(torch.int32) if packed else torch.empty((0, 0, 0, lanes), dtype=torch.int32, device=device)
    kernel = _candidates_kernel(grid.k, wc.scalar_name(rows.dtype), lanes, packed)
    wc.launch_sharded(kernel, batch * cams * hw // lanes, 1,
                   [wc.karg(bits, wp.types.vector(length=lanes, dtype=wp.int32)), wc.karg(tiles),
                    bin_bits(depth_bins), wc.karg(params), cams, width, wc.vector(wp.vec2d, *grid.pixel_step),
                    wc.vector(wp.vec2d, grid.depth_start, grid.depth_step), wc.vector(wp.vec3d, *grid.range_min),
                    wc.vector(wp.vec3d, *grid.voxel_size), wc.vector(wp.vec3d, x_size, y_size, z_size),
                    _shape_xyz(grid),
                    int(grid.weight_by_prob), wc.karg(keys), wc.karg(bins), wc.karg(weights),
                    wc.karg(weights.view(torch.int32) if packed else bits.view(-1))], rows, grain=1024 // lanes)
    return keys, bins, weights


def _shape_xyz(grid: LiftGrid) -> Any:
    z_size, y_size, x_size = grid.spatial_shape
    return wc.vector(wp.vec3l, x_size, y_size, z_size)


def _max_key(batch: int, grid: LiftGrid) -> int:
    z_size, y_size, x_size = grid.spatial_shape
    return batch * z_size * y_size * x_size - 1


def _sum_candidates(order: torch.Tensor, starts: torch.Tensor, counts: torch.Tensor, rows: torch.Tensor,
                    weights: torch.Tensor, grid: LiftGrid, out: torch.Tensor) -> None:
    """out[m] = sum of weight * feature row over voxel m's candidates, in ``order`` (int32: candidates grouped by
    voxel) from starts[m] (int32) for counts[m] (int32) candidates; rows with no candidate are left alone."""
    row_vectors, width_v = _rows(rows)
    lanes = wc.channel_lanes(rows, rows.shape[1] // width_v)
    summed, _ = _row_kernels(wc.scalar_name(rows.dtype), width_v, grid.k)
    wc.launch_sharded(summed, out.shape[0], lanes, [wc.karg(order), wc.karg(starts), wc.karg(counts), row_vectors,
                                                   wc.karg(weights), lanes, _rows(out)[0]], rows)


def lift_forward(depth_probs: torch.Tensor, rows: torch.Tensor, params: torch.Tensor, grid: LiftGrid,
                 for_backward: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """Lift and merge; arguments and results as the reference's ``lift_forward``. On CUDA (and where
    ``BOUNDED_ON_CPU`` asks, eagerly), through ``lift_forward_bounded`` replayed as a CUDA graph per input shape
    (``cuda_graphs``) where ``uses_bounded`` allows (``for_backward`` False: the backward's three arrays are not
    copied out of the graph, None instead); else launch by launch, with a host sync for the voxel count."""
    if uses_bounded(depth_probs, rows, grid):
        return cuda_graphs.run(("camera_lift.warp.lift_forward_bounded", grid),
                               functools.partial(lift_forward_bounded, grid=grid), (depth_probs, rows, params),
                               take_bounded if for_backward else take_forward)
    batch = depth_probs.shape[0]
    channels = rows.shape[1]
    device = rows.device
    keys, bins, weights = _launch_candidates(depth_probs, rows, params, grid)
    coords, inverse, counts = unique_coords(keys, _max_key(batch, grid), _shape_xyz(grid))
    m = coords.shape[0]
    out = torch.empty((m, channels), dtype=rows.dtype, device=device)
    if channels and m:
        # gather, not scatter: each voxel row is written once, by one thread, so the CPU shards over voxels
        if device.type in wc.SORTED_GROUPING:  # valid candidates first, by voxel, in candidate order
            order, starts = (t.to(torch.int32) for t in wc.segment_order(inverse, m))
        else:  # group_rows' atomics: in candidate order on the CPU's one thread
            starts, _ = wc.exclusive_scan(counts, total=False)  # no sync: the valid candidates fit in keys' length
            order = torch.empty(keys.shape[0], dtype=torch.int32, device=device)
            filled = torch.zeros(m, dtype=torch.int32, device=device)
            wc.launch(wc.group_rows, keys.shape[0],
                      [wc.karg(inverse), wc.karg(starts), wc.karg(filled), wc.karg(order)], rows)
        _sum_candidates(order, starts, counts, rows, weights, grid, out)
    return coords, out, inverse, bins, weights


# The bounded lift on the CPU too (eagerly: no graphs there), for the tests: off, the CPU keeps the path above.
BOUNDED_ON_CPU = False


# 2^25 cells: 4 MB of bit-table words a graph (the paper grid, batch 2 at 32 x 360 x 360, is 2^23)
GRAPH_MAX_CELLS = min(1 << 25, DENSE_MAX_CELLS)


def uses_bounded(depth_probs: torch.Tensor, rows: torch.Tensor, grid: LiftGrid) -> bool:
    """Whether ``lift_forward`` takes ``lift_forward_bounded``: on CUDA with graphs on (or the CPU with
    ``BOUNDED_ON_CPU``), some candidates and channels, and a key range of at most ``GRAPH_MAX_CELLS`` (the dense
    table runs even where it is sparse: in a graph its bit table costs GPU time only, and each graph keeps its own
    copy; a larger range takes the hashed, synced path)."""
    device = rows.device.type
    if not ((device == "cuda" and cuda_graphs.enabled()) or (device == "cpu" and BOUNDED_ON_CPU)):
        return False
    candidates = rows.shape[0] * grid.k
    return (0 < candidates < 1 << 31 and rows.shape[1] > 0
            and _max_key(depth_probs.shape[0], grid) < GRAPH_MAX_CELLS)


class BoundedLift(NamedTuple):
    """``lift_forward_bounded``'s outputs: sized by the candidate count Q = P * k, the voxel count on the device."""

    coords: torch.Tensor  # int32 [Q, 4], rows >= M unset
    features: torch.Tensor  # [Q, C], rows >= M unset
    inverse: torch.Tensor  # int64 [Q]
    bins: torch.Tensor  # int32 [Q]
    weights: torch.Tensor  # [Q]
    voxels: torch.Tensor  # int32 [1]: M


def lift_forward_bounded(depth_probs: torch.Tensor, rows: torch.Tensor, params: torch.Tensor, grid: LiftGrid
                         ) -> BoundedLift:
    """The lift with no host sync (capturable in a CUDA graph): every buffer sized by the candidate count, the
    voxel count left on the device. The same kernels and sums as ``lift_forward`` (bit-identical results): the
    dense unique (``unique_coords_unsynced``), the candidates grouped by voxel in candidate order (a stable sort
    over the capacity), and the sum kernel over the capacity skipping the rows past the voxels.
    Arguments as ``lift_forward``; needs ``uses_bounded``'s conditions (it checks none)."""
    keys, bins, weights = _launch_candidates(depth_probs, rows, params, grid)
    q = keys.shape[0]
    coords, inverse, counts, voxels = unique_coords_unsynced(keys, _max_key(depth_probs.shape[0], grid),
                                                             _shape_xyz(grid))
    # stable: each voxel's candidates in candidate order, the sums' order on every device; int32 keys sort in
    # half the radix passes of int64 ones
    group = torch.where(inverse >= 0, inverse, q).to(torch.int32)
    order = torch.sort(group, stable=True)[1].to(torch.int32)
    starts = torch.cumsum(counts, 0, dtype=torch.int32) - counts
    out = torch.empty((q, rows.shape[1]), dtype=rows.dtype, device=rows.device)
    _sum_candidates(order, starts, counts, rows, weights, grid, out)
    return BoundedLift(coords, out, inverse, bins, weights, voxels)


def take_forward(result: BoundedLift) -> tuple[torch.Tensor, torch.Tensor, None, None, None]:
    """``take_bounded`` without the arrays only the backward reads (inverse, bins, weights: None)."""
    m = int(result.voxels.item())
    return result.coords[:m].clone(), result.features[:m].clone(), None, None, None


def take_bounded(result: BoundedLift) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``lift_forward``'s results copied out of a ``BoundedLift`` (a CUDA graph's buffers): reads the voxel count
    (the one host sync)."""
    # the copies that need no count first: their host time overlaps the graph's run, not the wait after it
    inverse, bins, weights = result.inverse.clone(), result.bins.clone(), result.weights.clone()
    coords, features, *_ = take_forward(result)
    return coords, features, inverse, bins, weights


def lift_backward(grad_out: torch.Tensor, rows: torch.Tensor, inverse: torch.Tensor, bins: torch.Tensor,
                  weights: torch.Tensor, probs_shape: tuple[int, ...], grid: LiftGrid, need_rows: bool,
                  need_probs: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients (grad_rows [P, C] or None, grad_probs [B, N, D, H, W] or None); see the reference."""
    need_probs = need_probs and grid.weight_by_prob
    pixels, channels = rows.shape
    grad_rows = torch.empty_like(rows) if need_rows else None  # every row is written
    grad_probs = rows.new_zeros(probs_shape) if need_probs else None
    if not (pixels and channels and (need_rows or need_probs)):
        return grad_rows, grad_probs
    row_vectors, width_v = _rows(rows)
    lanes = wc.channel_lanes(rows, channels // width_v)
    _, backward = _row_kernels(wc.scalar_name(rows.dtype), width_v, grid.k)
    wc.launch_sharded(backward, pixels, lanes,
                   [_rows(grad_out)[0], row_vectors, wc.karg(inverse), wc.karg(bins), wc.karg(weights), lanes,
                    probs_shape[2], probs_shape[3] * probs_shape[4], int(need_rows), int(need_probs),
                    _rows(grad_rows if need_rows else rows[:0])[0],
                    wc.karg(grad_probs.view(-1) if need_probs else rows.new_empty(0))], rows)
    return grad_rows, grad_probs


@wp.kernel(module="unique", module_options=_GEOMETRY_OPTIONS)
def project_kernel(points: wp.array2d(dtype=Any), batch_idx: wp.array(dtype=wp.int64),
                   params: wp.array2d(dtype=wp.float64), batch: int, cams: int, height: int, width: int,
                   depth: wp.array(dtype=wp.float32)):
    """One thread per (point, camera): atomic min of the point's depth into its pixel (min is order-free)."""
    tid = wp.tid()
    i = tid // cams
    n = tid - i * cams
    b = wp.int32(batch_idx[i])
    if b >= 0 and b < batch:
        r = b * cams + n
        x = wp.float64(points[i, 0])
        y = wp.float64(points[i, 1])
        z = wp.float64(points[i, 2])
        d = params[r, 8] * x + params[r, 9] * y + params[r, 10] * z + params[r, 11]
        if d > wp.float64(MIN_DEPTH):
            u0 = (params[r, 0] * x + params[r, 1] * y + params[r, 2] * z + params[r, 3]) / d
            v0 = (params[r, 4] * x + params[r, 5] * y + params[r, 6] * z + params[r, 7]) / d
            col = wp.floor(params[r, 12] * u0 + params[r, 13] * v0 + params[r, 14])
            line = wp.floor(params[r, 15] * u0 + params[r, 16] * v0 + params[r, 17])
            inside = col >= wp.float64(0.0) and col < wp.float64(width)  # False for NaN / Inf
            if inside and line >= wp.float64(0.0) and line < wp.float64(height):
                wp.atomic_min(depth, (r * height + wp.int32(line)) * width + wp.int32(col), wp.float32(d))


def project_depth(points: torch.Tensor, batch_idx: torch.Tensor, params: torch.Tensor, batch: int, cams: int,
                  image_size: tuple[int, int]) -> torch.Tensor:
    """Nearest LiDAR return per pixel: depth float32 [B, N, H, W], 0 where none; see the reference."""
    height, width = image_size
    depth = torch.full((batch * cams * height * width,), torch.inf, dtype=torch.float32, device=points.device)
    wc.launch(project_kernel, points.shape[0] * cams,
              [wc.karg(points), wc.karg(batch_idx), wc.karg(params), batch, cams, height, width, wc.karg(depth)], points)
    return depth.masked_fill_(depth == torch.inf, 0.0).view(batch, cams, height, width)

