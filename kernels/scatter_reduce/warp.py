"""Warp segment reductions and row gathers (float32 and float64).

Row kernels launch as (rows, lanes): lane t handles channels t, t + lanes, ... (see
``warp_common.channel_lanes``). Sums on CUDA gather each segment's rows in row order
(``warp_common.SORTED_GROUPING``: deterministic); on the CPU (one thread) atomic adds run in that order anyway.
Max on CUDA: atomic max, then atomic min of the rows attaining it. Sums and max on the CPU: the rows grouped by
segment (a counting sort in row order), then one thread per segment walks its rows in ascending order over rows of
64-byte vectors (the compiler vectorises the adds and the compare-and-keep), the segments split over concurrent
launches: max about 10x the atomic kernels' speed there (whose scalar loops do not vectorise), sums 1.5x, and the
sums are the one-thread atomic adds' bit for bit (same order).
Conventions as in the reference: negative index rows are skipped, empty segments give 0, max's argmax is the
lowest row attaining the maximum.
"""

from __future__ import annotations

import functools
from typing import Any

import torch

from unilion.kernels import warp_common as wc

wp = wc.wp


@wp.kernel
def add_rows(src: wp.array2d(dtype=Any), index: wp.array(dtype=wp.int64), lanes: int,
             out: wp.array2d(dtype=Any)):
    row, lane = wp.tid()
    seg = index[row]
    if seg >= wp.int64(0):
        s = wp.int32(seg)
        for c in range(lane, src.shape[1], lanes):
            wp.atomic_add(out, s, c, src[row, c])


@wp.kernel
def max_rows(src: wp.array2d(dtype=Any), index: wp.array(dtype=wp.int64), lanes: int,
             out: wp.array2d(dtype=Any)):
    row, lane = wp.tid()
    seg = index[row]
    if seg >= wp.int64(0):
        s = wp.int32(seg)
        for c in range(lane, src.shape[1], lanes):
            wp.atomic_max(out, s, c, src[row, c])


@wp.kernel
def argmax_rows(src: wp.array2d(dtype=Any), index: wp.array(dtype=wp.int64), out: wp.array2d(dtype=Any),
                lanes: int, argmax: wp.array2d(dtype=wp.int64)):
    row, lane = wp.tid()
    seg = index[row]
    if seg >= wp.int64(0):
        s = wp.int32(seg)
        for c in range(lane, src.shape[1], lanes):
            if src[row, c] == out[s, c]:
                wp.atomic_min(argmax, s, c, wp.int64(row))


@wp.kernel
def finish_max(argmax: wp.array2d(dtype=wp.int64), no_row: wp.int64, lanes: int, out: wp.array2d(dtype=Any)):
    """Empty (segment, channel) pairs: value 0, argmax -1."""
    seg, lane = wp.tid()
    for c in range(lane, out.shape[1], lanes):
        if argmax[seg, c] == no_row:
            argmax[seg, c] = wp.int64(-1)
            out[seg, c] = type(out[seg, c])(0.0)


@wp.kernel
def count_rows(index: wp.array(dtype=wp.int64), counts: wp.array(dtype=Any)):
    row = wp.tid()
    seg = index[row]
    if seg >= wp.int64(0):
        wp.atomic_add(counts, wp.int32(seg), type(counts[0])(1.0))


@wp.kernel
def divide_rows(counts: wp.array(dtype=Any), lanes: int, out: wp.array2d(dtype=Any)):
    seg, lane = wp.tid()
    n = counts[seg]
    if n > type(n)(1.0):
        for c in range(lane, out.shape[1], lanes):
            out[seg, c] = out[seg, c] / n


@wp.kernel
def gather_rows_kernel(first: int, src: wp.array2d(dtype=Any), index: wp.array(dtype=wp.int64), lanes: int,
                       out: wp.array2d(dtype=Any)):
    # every output row is written (zeros where index < 0): the output needs no zero fill first
    row, lane = wp.tid()
    row += first
    j = index[row]
    if j >= wp.int64(0):
        s = wp.int32(j)
        for c in range(lane, out.shape[1], lanes):
            out[row, c] = src[s, c]
    else:
        for c in range(lane, out.shape[1], lanes):
            out[row, c] = type(out[row, c])(0.0)


@wp.kernel
def scatter_to_argmax_kernel(first: int, grad_out: wp.array2d(dtype=Any), argmax: wp.array2d(dtype=wp.int64),
                             lanes: int, grad_src: wp.array2d(dtype=Any)):
    """Each source row is the argmax of at most its own segment, so plain stores never collide (nor do shards of
    segments)."""
    seg, lane = wp.tid()
    seg += first
    for c in range(lane, grad_out.shape[1], lanes):
        row = argmax[seg, c]
        if row >= wp.int64(0):
            grad_src[wp.int32(row), c] = grad_out[seg, c]


@functools.cache
def _cpu_max_kernel(width: int, scalar_name: str) -> Any:
    """Per-segment max and argmax over rows of ``width``-vectors of ``scalar_name`` (CPU)."""
    scalar = getattr(wp, scalar_name)
    row_t = wp.types.vector(length=width, dtype=scalar)
    arg_t = wp.types.vector(length=width, dtype=wp.int64)
    options = {"enable_backward": False, "max_unroll": max(16, width),
               "cpu_compiler_flags": "-march=native -mprefer-vector-width=512"}

    @wp.kernel(module="unique", module_options=options)
    def max_segments(first: int, src: wp.array2d(dtype=row_t), starts: wp.array(dtype=wp.int32),
                     order: wp.array(dtype=wp.int32), out: wp.array2d(dtype=row_t), argmax: wp.array2d(dtype=arg_t)):
        # segment s's rows order[starts[s]:starts[s + 1]] ascend, so a strict > keeps the lowest row of a tie
        s = wp.tid() + first
        a = starts[s]
        b = starts[s + 1]
        for c in range(out.shape[1]):
            if a == b:
                out[s, c] = row_t()
                argmax[s, c] = arg_t(wp.int64(-1))
            else:
                row = order[a]
                best = src[row, c]
                arg = arg_t(wp.int64(row))
                i = a + 1
                while i < b:
                    row = order[i]
                    v = src[row, c]
                    for j in range(width):
                        if v[j] > best[j]:
                            best[j] = v[j]
                            arg[j] = wp.int64(row)
                    i += 1
                out[s, c] = best
                argmax[s, c] = arg

    return max_segments


@functools.cache
def _cpu_sum_kernel(width: int, scalar_name: str) -> Any:
    """Per-segment sums over rows of ``width``-vectors of ``scalar_name`` (CPU), each in ascending row order: the
    order (and so the sums, bit for bit) of the one-thread atomic adds."""
    row_t = wp.types.vector(length=width, dtype=getattr(wp, scalar_name))
    options = {"enable_backward": False, "cpu_compiler_flags": "-march=native -mprefer-vector-width=512"}

    @wp.kernel(module="unique", module_options=options)
    def sum_segments(first: int, src: wp.array2d(dtype=row_t), starts: wp.array(dtype=wp.int32),
                     order: wp.array(dtype=wp.int32), out: wp.array2d(dtype=row_t)):
        s = wp.tid() + first
        a = starts[s]
        b = starts[s + 1]
        for c in range(out.shape[1]):
            total = row_t()
            i = a
            while i < b:
                total = total + src[order[i], c]
                i += 1
            out[s, c] = total

    return sum_segments


def _cpu_grouping(index: torch.Tensor, num_segments: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows grouped by segment in row order (a counting sort): (starts int32 [M + 1], order int32 [P])."""
    counts = torch.zeros(num_segments + 1, dtype=torch.int32)  # one more: starts[M] = the rows counted
    wc.launch(count_rows, index.shape[0], [wc.karg(index), wc.karg(counts)], like)
    starts, _ = wc.exclusive_scan(counts, total=False)
    order = torch.empty(index.shape[0], dtype=torch.int32)
    filled = torch.zeros(num_segments, dtype=torch.int32)
    wc.launch(wc.group_rows, index.shape[0], [wc.karg(index), wc.karg(starts), wc.karg(filled), wc.karg(order)], like)
    return starts, order


def _cpu_segment_sum(src: torch.Tensor, index: torch.Tensor, num_segments: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``segment_reduce(..., "sum")`` on the CPU: (out [M, C], starts int32 [M + 1] of the grouping)."""
    starts, order = _cpu_grouping(index, num_segments, src)
    out = torch.empty((num_segments, src.shape[1]), dtype=src.dtype)
    src_rows, width = wc.vector_rows(src, 64)
    wc.launch_sharded(_cpu_sum_kernel(width, wc.scalar_name(src.dtype)), num_segments, 1,
                      [src_rows, wc.karg(starts), wc.karg(order), wc.vector_rows(out, 64)[0]], src, grain=256)
    return out, starts


def _cpu_segment_max(src: torch.Tensor, index: torch.Tensor, num_segments: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``segment_reduce(..., "max")`` on the CPU: (out [M, C], argmax int64 [M, C])."""
    rows, channels = src.shape
    starts, order = _cpu_grouping(index, num_segments, src)
    src_rows, width = wc.vector_rows(src, 64)
    out = torch.empty((num_segments, channels), dtype=src.dtype)
    argmax = torch.empty((num_segments, channels), dtype=torch.int64)
    arg_rows = wc.karg(argmax.view(num_segments, channels // width, width), wp.types.vector(length=width, dtype=wp.int64))
    wc.launch_sharded(_cpu_max_kernel(width, wc.scalar_name(src.dtype)), num_segments, 1,
                      [src_rows, wc.karg(starts), wc.karg(order), wc.vector_rows(out, 64)[0], arg_rows], src, grain=256)
    return out, argmax


def segment_reduce(src: torch.Tensor, index: torch.Tensor, num_segments: int, reduce: str
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """src float [P, C], index int64 [P] in [-1, M) -> (out [M, C], aux); see the reference."""
    rows, channels = src.shape
    lanes = wc.channel_lanes(src, channels)
    go = rows > 0 and channels > 0
    if src.device.type == "cpu" and go and num_segments:
        if reduce == "max":
            return _cpu_segment_max(src, index, num_segments)
        if reduce in ("sum", "mean"):
            out, starts = _cpu_segment_sum(src, index, num_segments)
            if reduce == "sum":
                return out, None
            counts = (starts[1:] - starts[:-1]).to(src.dtype)
            wc.launch(divide_rows, (num_segments, lanes), [wc.karg(counts), lanes, wc.karg(out)], src)
            return out, counts
    a_src, a_index = wc.karg(src), wc.karg(index)
    if reduce in ("sum", "mean"):
        out = torch.zeros((num_segments, channels), dtype=src.dtype, device=src.device)
        if go:
            src_vectors, width = wc.row_vectors(src)
            vector_lanes = wc.channel_lanes(src, channels // width)
            out_vectors = wc.row_vectors(out)[0]
            if src.device.type in wc.SORTED_GROUPING:
                order, starts = wc.segment_order(index, num_segments)
                wc.launch(wc.sum_segment_rows, (num_segments, vector_lanes),
                          [src_vectors, wc.karg(starts), wc.karg(order), vector_lanes, out_vectors], src)
            else:
                wc.launch(add_rows, (rows, vector_lanes), [src_vectors, a_index, vector_lanes, out_vectors], src)
        if reduce == "sum":
            return out, None
        counts = torch.zeros(num_segments, dtype=src.dtype, device=src.device)
        wc.launch(count_rows, rows, [a_index, wc.karg(counts)], src)
        if num_segments and channels:
            wc.launch(divide_rows, (num_segments, lanes), [wc.karg(counts), lanes, wc.karg(out)], src)
        return out, counts
    if reduce == "max":
        out = torch.full((num_segments, channels), float("-inf"), dtype=src.dtype, device=src.device)
        argmax = torch.full((num_segments, channels), rows, dtype=torch.int64, device=src.device)
        if go:
            wc.launch(max_rows, (rows, lanes), [a_src, a_index, lanes, wc.karg(out)], src)
            wc.launch(argmax_rows, (rows, lanes), [a_src, a_index, wc.karg(out), lanes, wc.karg(argmax)], src)
        if num_segments and channels:
            wc.launch(finish_max, (num_segments, lanes), [wc.karg(argmax), wp.int64(rows), lanes, wc.karg(out)], src)
        return out, argmax
    raise ValueError(f"reduce: expected one of sum, mean, max, got {reduce!r}")


def gather_rows(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """out[n] = src[index[n]] (zero row where index < 0). src [M, C], index int64 [N] -> [N, C]."""
    channels = src.shape[1]
    if not (index.shape[0] and channels):
        return torch.zeros((index.shape[0], channels), dtype=src.dtype, device=src.device)
    out = torch.empty((index.shape[0], channels), dtype=src.dtype, device=src.device)
    vector_bytes = 16 if src.device.type == "cuda" else 32  # CPU: 32-byte (AVX) rows
    src_vectors, width = wc.row_vectors(src, vector_bytes)
    lanes = wc.channel_lanes(src, channels // width)
    wc.launch_sharded(gather_rows_kernel, index.shape[0], lanes,
                      [src_vectors, wc.karg(index), lanes, wc.row_vectors(out, vector_bytes)[0]], src, grain=4096)
    return out


def scatter_to_argmax(grad_out: torch.Tensor, argmax: torch.Tensor, num_rows: int) -> torch.Tensor:
    """Gradient of max: grad_src[argmax[m, c], c] = grad_out[m, c]. -> [num_rows, C]."""
    segments, channels = grad_out.shape
    grad_src = torch.zeros((num_rows, channels), dtype=grad_out.dtype, device=grad_out.device)
    if segments and channels:
        lanes = wc.channel_lanes(grad_out, channels)
        wc.launch_sharded(scatter_to_argmax_kernel, segments, lanes,
                          [wc.karg(grad_out), wc.karg(argmax), lanes, wc.karg(grad_src)], grad_out, grain=256)
    return grad_src
