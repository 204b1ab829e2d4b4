"""Differentiable segment reductions (``scatter_reduce``) and row gathers (``gather_rows``).

torch_scatter-style functional API on the backend registry. float16/bfloat16 inputs are reduced in
float32 and cast back.
"""

from __future__ import annotations

import torch

from unilion.autograd import checks
from unilion.kernels import current_backend, kernel, kernel_inputs

REDUCTIONS = ("sum", "mean", "max")
_COMPUTE_DTYPES = (torch.float32, torch.float64)


def _compute_dtype(x: torch.Tensor) -> torch.Tensor:
    return x if x.dtype in _COMPUTE_DTYPES else x.float()


def check_index(name: str, index: torch.Tensor, length: int, upper: int, device: torch.device) -> torch.Tensor:
    """An int64 contiguous index of ``length`` entries in [-1, upper) on ``device``."""
    checks.tensor(name, index, ndim=1, dtypes=checks.INDEX_DTYPES)
    if index.shape[0] != length:
        raise ValueError(f"{name}: expected {length} entries, got {index.shape[0]}")
    if index.device != device:
        raise ValueError(f"{name}: expected device {device}, got {index.device}")
    if length:
        low, high = torch.stack(torch.aminmax(index)).tolist()  # one device sync for both bounds
    if length and (low < -1 or high >= upper):
        raise ValueError(f"{name}: entries must lie in [-1, {upper}) (-1 = none)")
    return index.long().contiguous()


class SegmentReduce(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src: torch.Tensor, index: torch.Tensor, num_segments: int, reduce: str, backend: str):
        out, aux = kernel("scatter_reduce", "segment_reduce", backend)(*kernel_inputs(backend, src), index,
                                                                        num_segments, reduce)
        ctx.reduce, ctx.backend, ctx.num_rows = reduce, backend, src.shape[0]
        ctx.save_for_backward(index, aux if aux is not None else index.new_empty(0))
        if aux is not None:
            ctx.mark_non_differentiable(aux)
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        index, aux = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        if ctx.reduce == "sum":
            grad = kernel("scatter_reduce", "gather_rows", ctx.backend)(grad_out, index)
        elif ctx.reduce == "mean":
            scaled = (grad_out / aux.clamp(min=1)[:, None]).contiguous()
            grad = kernel("scatter_reduce", "gather_rows", ctx.backend)(scaled, index)
        else:
            grad = kernel("scatter_reduce", "scatter_to_argmax", ctx.backend)(grad_out, aux, ctx.num_rows)
        return grad, None, None, None, None


class GatherRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src: torch.Tensor, index: torch.Tensor, backend: str):
        ctx.backend, ctx.num_rows = backend, src.shape[0]
        ctx.save_for_backward(index)
        return kernel("scatter_reduce", "gather_rows", backend)(*kernel_inputs(backend, src), index)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (index,) = ctx.saved_tensors
        grad, _ = kernel("scatter_reduce", "segment_reduce", ctx.backend)(
            grad_out.contiguous(), index, ctx.num_rows, "sum")
        return grad, None, None


def scatter_reduce(src: torch.Tensor, index: torch.Tensor, num_segments: int, reduce: str = "sum", *,
                   backend: str | None = None) -> torch.Tensor:
    """Reduce rows of ``src`` [P, C] into ``num_segments`` rows by ``index`` [P] (-1 = skip the row).

    reduce: ``sum`` | ``mean`` | ``max`` (empty segments give 0; max's gradient goes to the lowest
    row attaining the maximum). Returns [num_segments, C] in src's dtype. Differentiable in ``src``.
    """
    checks.tensor("src", src, ndim=2, dtypes=checks.FLOAT_DTYPES)
    if isinstance(num_segments, bool) or not isinstance(num_segments, int) or num_segments < 0:
        raise ValueError(f"num_segments: expected an int >= 0, got {num_segments!r}")
    checks.choice("reduce", reduce, REDUCTIONS)
    index = check_index("index", index, src.shape[0], num_segments, src.device)
    name = current_backend(backend)
    out = SegmentReduce.apply(_compute_dtype(src).contiguous(), index, num_segments, reduce, name)
    return out.to(src.dtype)


def gather_rows(src: torch.Tensor, index: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """``out[n] = src[index[n]]`` (zero row where index is -1): src [M, C], index [N] -> [N, C].

    Differentiable in ``src`` (the gradient sums over rows that gathered the same source)."""
    checks.tensor("src", src, ndim=2, dtypes=checks.FLOAT_DTYPES)
    checks.tensor("index", index, ndim=1, dtypes=checks.INDEX_DTYPES)
    index = check_index("index", index, index.shape[0], src.shape[0], src.device)
    name = current_backend(backend)
    return GatherRows.apply(_compute_dtype(src).contiguous(), index, name).to(src.dtype)
