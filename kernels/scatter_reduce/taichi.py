"""Taichi segment reductions (sum, mean, max) with atomics, and the row gathers their gradients use.

Conventions as the reference: rows whose index is negative are skipped; an empty segment reduces to 0 (for
max too); max's ``argmax`` is the lowest source row attaining the maximum (-1 if empty), and a NaN in a
segment's channel makes that max NaN with argmax -1. Indices past the end are skipped too (never written).
float16 / bfloat16 are computed in float32 and cast back (Taichi has no bfloat16 nor half atomics on CPU).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti
import torch

from unilion.kernels import taichi_runtime

_COMPUTE_DTYPES = (torch.float32, torch.float64)


@ti.kernel
def _segment_sum(src: ti.types.ndarray(ndim=2), index: ti.types.ndarray(ndim=1), out: ti.types.ndarray(ndim=2),
                 counts: ti.types.ndarray(ndim=1), with_counts: ti.template()):
    for p in range(src.shape[0]):
        s = index[p]
        if 0 <= s < out.shape[0]:
            for c in range(src.shape[1]):
                ti.atomic_add(out[s, c], src[p, c])
            if ti.static(with_counts):
                ti.atomic_add(counts[s], 1)


@ti.kernel
def _divide_by_counts(out: ti.types.ndarray(ndim=2), counts: ti.types.ndarray(ndim=1)):
    for m, c in out:
        out[m, c] = out[m, c] / ti.max(counts[m], 1)


@ti.kernel
def _segment_max(src: ti.types.ndarray(ndim=2), index: ti.types.ndarray(ndim=1), out: ti.types.ndarray(ndim=2),
                 argmax: ti.types.ndarray(dtype=ti.i64, ndim=2), has_row: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 has_nan: ti.types.ndarray(dtype=ti.i32, ndim=2)):
    # out starts at -inf, argmax at P (no row), the flags at 0. atomic_max ignores NaN, but the reference
    # propagates it: has_nan marks the (segment, channel)s that saw one. The flags are plain stores, as every
    # writer stores the same 1.
    for p in range(src.shape[0]):
        s = index[p]
        if 0 <= s < out.shape[0]:
            has_row[s] = 1
            for c in range(src.shape[1]):
                v = src[p, c]
                if ti.math.isnan(v):
                    has_nan[s, c] = 1
                elif v > out[s, c]:  # out only grows, so a value not above it now never will be: skip the atomic
                    ti.atomic_max(out[s, c], v)
    for m, c in out:
        if has_row[m] == 0:
            out[m, c] = 0
        elif has_nan[m, c]:
            out[m, c] = ti.math.nan
    for p in range(src.shape[0]):  # lowest row attaining the max; NaN never equals, so it keeps P
        s = index[p]
        if 0 <= s < out.shape[0]:
            for c in range(src.shape[1]):
                if src[p, c] == out[s, c] and p < argmax[s, c]:
                    ti.atomic_min(argmax[s, c], p)
    for m, c in argmax:
        if argmax[m, c] == src.shape[0]:
            argmax[m, c] = -1


def _compute(t: torch.Tensor) -> torch.Tensor:
    """``t`` as a contiguous float32/float64 tensor Taichi can take, detached (Taichi would probe ``.grad``)."""
    t = t.detach()
    return (t if t.dtype in _COMPUTE_DTYPES else t.float()).contiguous()


def segment_reduce(src: torch.Tensor, index: torch.Tensor, num_segments: int, reduce: str
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """src float [P, C], index int64 [P] in [-1, num_segments) -> (out [M, C], aux).

    aux: None for sum; counts (src dtype) [M] for mean; argmax int64 [M, C] for max.
    """
    if reduce not in ("sum", "mean", "max"):
        raise ValueError(f"reduce: expected one of sum, mean, max, got {reduce!r}")
    values = _compute(src)
    rows, channels = values.shape
    out = values.new_zeros((num_segments, channels))
    empty = rows == 0 or num_segments == 0 or channels == 0
    index = index.contiguous()
    if reduce == "max":
        argmax = torch.full((num_segments, channels), rows, dtype=torch.int64, device=src.device)
        if empty:
            return out.to(src.dtype), argmax.fill_(-1)
        out.fill_(-torch.inf)
        has_row = torch.zeros(num_segments, dtype=torch.int32, device=src.device)
        has_nan = torch.zeros((num_segments, channels), dtype=torch.int32, device=src.device)
        with taichi_runtime.on_device(src):
            _segment_max(values, index, out, argmax, has_row, has_nan)
        return out.to(src.dtype), argmax
    counts = values.new_zeros(num_segments)
    if not (rows == 0 or num_segments == 0):  # channels == 0 still counts rows for mean
        with taichi_runtime.on_device(src):
            _segment_sum(values, index, out, counts, reduce == "mean")
            if reduce == "mean" and channels:
                _divide_by_counts(out, counts)
    if reduce == "sum":
        return out.to(src.dtype), None
    return out.to(src.dtype), counts.to(src.dtype)


@ti.kernel
def _gather_rows(src: ti.types.ndarray(ndim=2), index: ti.types.ndarray(ndim=1), out: ti.types.ndarray(ndim=2)):
    for n, c in out:
        i = index[n]
        if 0 <= i < src.shape[0]:
            out[n, c] = src[i, c]
        else:
            out[n, c] = 0


def gather_rows(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """out[n] = src[index[n]] (a zero row where index[n] < 0). src [M, C], index int64 [N] -> [N, C]."""
    values = _compute(src)
    out = values.new_empty((index.shape[0], values.shape[1]))
    if out.numel():
        with taichi_runtime.on_device(src):
            _gather_rows(values, index.contiguous(), out)
    return out.to(src.dtype)


@ti.kernel
def _scatter_to_argmax(grad_out: ti.types.ndarray(ndim=2), argmax: ti.types.ndarray(ndim=2),
                       grad_src: ti.types.ndarray(ndim=2)):
    for m, c in grad_out:
        r = argmax[m, c]
        if 0 <= r < grad_src.shape[0]:
            ti.atomic_add(grad_src[r, c], grad_out[m, c])


def scatter_to_argmax(grad_out: torch.Tensor, argmax: torch.Tensor, num_rows: int) -> torch.Tensor:
    """Gradient of max: grad_src[argmax[m, c], c] = grad_out[m, c]. -> [num_rows, C]."""
    values = _compute(grad_out)
    grad_src = values.new_zeros((num_rows, values.shape[1]))
    if values.numel() and num_rows:
        with taichi_runtime.on_device(grad_out):
            _scatter_to_argmax(values, argmax.contiguous(), grad_src)
    return grad_src.to(grad_out.dtype)
