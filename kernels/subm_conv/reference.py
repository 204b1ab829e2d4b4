"""Submanifold sparse 3D convolution in plain PyTorch, and the blocked gather-GEMM-scatter driver the Warp
and Taichi backends run with their own row kernels.

Kernel offsets. A kernel of size (kz, ky, kx) (each odd) and dilation (sz, sy, sx) has K = kz * ky * kx
offsets, o = (iz * ky + iy) * kx + ix; offset o reads the input voxel at (b, z + (iz - kz // 2) * sz,
y + (iy - ky // 2) * sy, x + (ix - kx // 2) * sx) for the output voxel (b, z, y, x) (a cross-correlation,
as ``torch.nn.functional.conv3d``). Offset K - 1 - o is the mirror of o (the opposite displacement) and
K // 2 is the centre (the identity). Neighbours outside the grid are absent; samples never connect.

The rulebook of one coordinate set:

- ``neighbors`` int32 [K, N]: the input row that output n reads through offset o, -1 if absent;
- ``in_index`` / ``out_index`` int64 [P]: the (input, output) pairs of every offset but the centre,
  offset-major, each offset's pairs sorted by output; ``starts`` [K + 1] (host ints): offset o's pairs are
  ``[starts[o], starts[o + 1])`` (the centre's range is empty: it is the identity, done as one GEMM).

Within one offset every output (and every input) occurs at most once, so a scatter-add of one offset's
rows never collides; offsets are accumulated in a fixed order, so results are reproducible.

Weights are [K, C_in, C_out] here (``weight[kz, ky, kx, C_in, C_out]`` flattened over the kernel axes).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from unilion.kernels.keys import linear_keys

Int3 = tuple[int, int, int]
# gather(src [M, C], index int64 [m], out [m, C]): out[i] = src[index[i]]
RowGather = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], None]
# scatter_add(dst [M, C], index int64 [m], src [m, C]): dst[index[i]] += src[i] (index entries distinct)
RowScatterAdd = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], None]
RowKernels = Callable[[torch.Tensor], tuple[RowGather, RowScatterAdd]]
_HALF = (torch.float16, torch.bfloat16)
CPU_BLOCK_ELEMENTS = 1 << 21


class Rulebook(NamedTuple):
    """The pairs of one coordinate set (see the module docstring)."""

    neighbors: torch.Tensor
    in_index: torch.Tensor
    out_index: torch.Tensor
    starts: tuple[int, ...]


def kernel_offsets(kernel_size: Int3, dilation: Int3) -> list[Int3]:
    """The displacement (dz, dy, dx) of every offset o, in offset order."""
    (kz, ky, kx), (sz, sy, sx) = kernel_size, dilation
    return [((iz - kz // 2) * sz, (iy - ky // 2) * sy, (ix - kx // 2) * sx)
            for iz in range(kz) for iy in range(ky) for ix in range(kx)]


def neighbors(coords: torch.Tensor, spatial_shape: Int3, kernel_size: Int3, dilation: Int3
              ) -> tuple[torch.Tensor, int]:
    """coords int32 [N, 4] (b, z, y, x) -> (neighbors int32 [K, N], number of duplicated coords).

    Sorted keys and a binary search per (offset, voxel)."""
    n = coords.shape[0]
    offsets = kernel_offsets(kernel_size, dilation)
    table = torch.full((len(offsets), n), -1, dtype=torch.int32, device=coords.device)
    if n == 0:
        return table, 0
    sorted_keys, order = linear_keys(coords, spatial_shape).sort()
    duplicates = int((sorted_keys[1:] == sorted_keys[:-1]).sum())
    c = coords.long()
    upper = torch.tensor(spatial_shape, device=coords.device)
    for o, displacement in enumerate(offsets):
        q = c.clone()
        q[:, 1:] += torch.tensor(displacement, device=coords.device)
        inside = ((q[:, 1:] >= 0) & (q[:, 1:] < upper)).all(1)
        keys = linear_keys(q, spatial_shape)
        pos = torch.searchsorted(sorted_keys, keys).clamp_(max=n - 1)
        found = inside & (sorted_keys[pos] == keys)
        table[o] = torch.where(found, order[pos], -1).to(torch.int32)
    return table, duplicates


def _pairs(rulebook: Rulebook, o: int) -> tuple[torch.Tensor, torch.Tensor]:
    a, b = rulebook.starts[o], rulebook.starts[o + 1]
    return rulebook.in_index[a:b], rulebook.out_index[a:b]


# The plain reference ------------------------------------------------------------------------------------------


def forward(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, rulebook: Rulebook
            ) -> torch.Tensor:
    """features [N, C_in], weight [K, C_in, C_out], bias [C_out] | None -> out [N, C_out] (features' dtype).

    Per offset: gather, matmul, index_add (float16/bfloat16 computed in float32)."""
    x, w = _upcast(features), _upcast(weight)
    centre = w.shape[0] // 2
    out = x @ w[centre]
    for o in range(w.shape[0]):
        in_o, out_o = _pairs(rulebook, o)
        if in_o.numel():
            out.index_add_(0, out_o, x[in_o] @ w[o])
    if bias is not None:
        out += _upcast(bias)
    return out.to(features.dtype)


def backward(grad_out: torch.Tensor, features: torch.Tensor, weight: torch.Tensor, rulebook: Rulebook,
             need_features: bool, need_weight: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients of ``forward`` for features [N, C_in] and weight [K, C_in, C_out] (None where not needed).

    The gradient of the features runs the rulebook transposed (pairs swapped, weights transposed)."""
    g, x, w = _upcast(grad_out), _upcast(features), _upcast(weight)
    centre = w.shape[0] // 2
    grad_x = g @ w[centre].T if need_features else None
    grad_w = torch.zeros_like(w) if need_weight else None
    if need_weight:
        grad_w[centre] = x.T @ g
    for o in range(w.shape[0]):
        in_o, out_o = _pairs(rulebook, o)
        if not in_o.numel():
            continue
        g_o = g[out_o]
        if need_features:
            grad_x.index_add_(0, in_o, g_o @ w[o].T)
        if need_weight:
            grad_w[o] = x[in_o].T @ g_o
    return (None if grad_x is None else grad_x.to(features.dtype),
            None if grad_w is None else grad_w.to(weight.dtype))


def _upcast(t: torch.Tensor) -> torch.Tensor:
    return t.float() if t.dtype in _HALF else t


# The blocked driver -------------------------------------------------------------------------------------------


def torch_gather(src: torch.Tensor, index: torch.Tensor, out: torch.Tensor) -> None:
    torch.index_select(src, 0, index, out=out)


def torch_scatter_add(dst: torch.Tensor, index: torch.Tensor, src: torch.Tensor) -> None:
    dst.index_add_(0, index, src.to(dst.dtype))


def block_rows(t: torch.Tensor, channels: int) -> int:
    """Pairs per block: on the CPU 2M elements (8 MB of float32) per block buffer, which then stay cache
    resident; on CUDA one block per offset (the GEMMs are large enough and launches are fewer)."""
    return 1 << 62 if t.device.type == "cuda" else max(1, CPU_BLOCK_ELEMENTS // max(channels, 1))


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """Outputs accumulate over offsets in float32 for float16/bfloat16 (each offset's GEMM runs in the input dtype)."""
    return torch.float32 if dtype in _HALF else dtype


def blocked_forward(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, rulebook: Rulebook,
                    gather: RowGather, scatter_add: RowScatterAdd, block_rows: int) -> torch.Tensor:
    """``forward`` as gather -> GEMM -> scatter-add over blocks of at most ``block_rows`` pairs.

    The two block buffers are reused for every block (on the CPU they then stay in cache and are never
    page-faulted again); the GEMMs are torch's (MKL / cuBLAS) in the features' dtype, the sum over offsets is
    in ``accumulation_dtype``. features [N, C_in], weight [K, C_in, C_out] (same dtype), bias [C_out] | None.
    """
    acc = accumulation_dtype(features.dtype)
    centre = weight.shape[0] // 2
    if bias is not None and acc == features.dtype:
        out = torch.addmm(bias, features, weight[centre])
    else:
        out = (features @ weight[centre]).to(acc)
        if bias is not None:
            out += bias.to(acc)
    rows = min(block_rows, max(rulebook.starts[o + 1] - rulebook.starts[o] for o in range(weight.shape[0])))
    if rows == 0:
        return out.to(features.dtype)
    gathered = features.new_empty((rows, features.shape[1]))
    product = features.new_empty((rows, weight.shape[2]))
    for o in range(weight.shape[0]):
        in_o, out_o = _pairs(rulebook, o)
        for a in range(0, in_o.shape[0], rows):
            m = min(rows, in_o.shape[0] - a)
            gather(features, in_o[a:a + m], gathered[:m])
            torch.mm(gathered[:m], weight[o], out=product[:m])
            scatter_add(out, out_o[a:a + m], product[:m])
    return out.to(features.dtype)


def blocked_backward(grad_out: torch.Tensor, features: torch.Tensor, weight: torch.Tensor, rulebook: Rulebook,
                     need_features: bool, need_weight: bool, gather: RowGather, scatter_add: RowScatterAdd,
                     block_rows: int) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``backward`` over blocks of pairs; each block's gather of ``grad_out`` serves both gradients."""
    acc = accumulation_dtype(features.dtype)
    centre = weight.shape[0] // 2
    grad_x = (grad_out @ weight[centre].T).to(acc) if need_features else None
    grad_w = torch.zeros(weight.shape, dtype=acc, device=weight.device) if need_weight else None
    if need_weight:
        grad_w[centre] = (features.T @ grad_out).to(acc)
    rows = min(block_rows, max(rulebook.starts[o + 1] - rulebook.starts[o] for o in range(weight.shape[0])))
    if rows and (need_features or need_weight):
        g_rows = grad_out.new_empty((rows, grad_out.shape[1]))
        x_rows = features.new_empty((rows, features.shape[1])) if need_weight else None
        product = features.new_empty((rows, features.shape[1])) if need_features else None
        for o in range(weight.shape[0]):
            in_o, out_o = _pairs(rulebook, o)
            w_t = weight[o].T
            for a in range(0, in_o.shape[0], rows):
                m = min(rows, in_o.shape[0] - a)
                gather(grad_out, out_o[a:a + m], g_rows[:m])
                if need_weight:
                    gather(features, in_o[a:a + m], x_rows[:m])
                    if acc == features.dtype:
                        grad_w[o].addmm_(x_rows[:m].T, g_rows[:m])
                    else:
                        grad_w[o] += (x_rows[:m].T @ g_rows[:m]).to(acc)
                if need_features:
                    torch.mm(g_rows[:m], w_t, out=product[:m])
                    scatter_add(grad_x, in_o[a:a + m], product[:m])
    return (None if grad_x is None else grad_x.to(features.dtype),
            None if grad_w is None else grad_w.to(weight.dtype))


def blocked_functions(row_kernels: RowKernels) -> tuple[Callable[..., torch.Tensor], Callable[..., tuple]]:
    """``(forward, backward)`` with ``forward``'s / ``backward``'s signatures, running the blocked driver with the
    row kernels ``row_kernels(features)`` picks for the features' device and dtype."""

    def blocked(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, rulebook: Rulebook
                ) -> torch.Tensor:
        gather, scatter_add = row_kernels(features)
        rows = block_rows(features, max(weight.shape[1], weight.shape[2]))
        return blocked_forward(features, weight, bias, rulebook, gather, scatter_add, rows)

    def blocked_grad(grad_out: torch.Tensor, features: torch.Tensor, weight: torch.Tensor, rulebook: Rulebook,
                     need_features: bool, need_weight: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        gather, scatter_add = row_kernels(features)
        rows = block_rows(features, max(weight.shape[1], weight.shape[2]))
        return blocked_backward(grad_out, features, weight, rulebook, need_features, need_weight, gather,
                                scatter_add, rows)

    return blocked, blocked_grad
