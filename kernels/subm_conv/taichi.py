"""Taichi submanifold convolution: the neighbour table by sorting and binary search (Taichi has no
compare-and-swap for a hash table), and the row gathers and per-output sums around the GEMMs on CUDA (GEMMs
are torch's).

Neighbour table: the voxel keys are radix-sorted with their positions; one binary search per (voxel, offset)
for the K // 2 offsets before the centre, each hit also written as the mirror offset's pair (as the Warp
backend does).

Convolution: ``reference.driver_functions``. On CUDA these kernels move the rows (float32 / float64; half
types go through torch's); on the CPU the tiled driver runs on torch's row copies, several times faster
than these kernels there (measured on 1e5 x 128 rows).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
import taichi as ti
import torch

from unilion.kernels import taichi_runtime
from unilion.kernels.keys import key_bits
from unilion.kernels.subm_conv import reference
from unilion.kernels.subm_conv.reference import Int3
from unilion.kernels.taichi_sort import radix_sort

_TAICHI_ROW_DTYPES = (torch.float32, torch.float64)


@ti.kernel
def _linear_keys(coords: ti.types.ndarray(dtype=ti.i32, ndim=2), keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
                 z_size: ti.i64, y_size: ti.i64, x_size: ti.i64):
    for i in range(coords.shape[0]):
        b, z = ti.cast(coords[i, 0], ti.i64), ti.cast(coords[i, 1], ti.i64)
        y, x = ti.cast(coords[i, 2], ti.i64), ti.cast(coords[i, 3], ti.i64)
        keys[i] = ((b * z_size + z) * y_size + y) * x_size + x


@ti.kernel
def _count_repeats(sorted_keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
                   repeats: ti.types.ndarray(dtype=ti.i64, ndim=1)):
    # Keys equal to their predecessor; the atomic only runs for repeats (an error case).
    for i in range(1, sorted_keys.shape[0]):
        if sorted_keys[i] == sorted_keys[i - 1]:
            ti.atomic_add(repeats[0], 1)


@ti.kernel
def _lookup(coords: ti.types.ndarray(dtype=ti.i32, ndim=2), sorted_keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
            order: ti.types.ndarray(dtype=ti.i64, ndim=1), neighbors: ti.types.ndarray(dtype=ti.i32, ndim=2),
            z_size: ti.i32, y_size: ti.i32, x_size: ti.i32, kz: ti.i32, ky: ti.i32, kx: ti.i32,
            sz: ti.i32, sy: ti.i32, sx: ti.i32):
    n = coords.shape[0]
    num_offsets = neighbors.shape[0]
    for v, o in ti.ndrange(n, num_offsets // 2):
        ix = o % kx
        iy = (o // kx) % ky
        iz = o // (kx * ky)
        z = coords[v, 1] + (iz - kz // 2) * sz
        y = coords[v, 2] + (iy - ky // 2) * sy
        x = coords[v, 3] + (ix - kx // 2) * sx
        if 0 <= z < z_size and 0 <= y < y_size and 0 <= x < x_size:
            key = ((ti.cast(coords[v, 0], ti.i64) * z_size + z) * y_size + y) * x_size + x
            lo, hi = 0, n
            while lo < hi:  # first sorted position with a key >= key
                mid = (lo + hi) // 2
                if sorted_keys[mid] < key:
                    lo = mid + 1
                else:
                    hi = mid
            if lo < n:
                if sorted_keys[lo] == key:
                    i = ti.cast(order[lo], ti.i32)
                    neighbors[o, v] = i
                    neighbors[num_offsets - 1 - o, i] = v


@ti.kernel
def _identity_row(neighbors: ti.types.ndarray(dtype=ti.i32, ndim=2), row: ti.i32):
    for v in range(neighbors.shape[1]):
        neighbors[row, v] = v


def neighbors(coords: torch.Tensor, spatial_shape: Int3, kernel_size: Int3, dilation: Int3
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """coords int32 [N, 4] (b, z, y, x) -> (neighbors int32 [K, N], number of duplicated coords: an int64 [1]
    tensor on coords' device, read by the caller with its other counts)."""
    n = coords.shape[0]
    num_offsets = kernel_size[0] * kernel_size[1] * kernel_size[2]
    table = torch.full((num_offsets, n), -1, dtype=torch.int32, device=coords.device)
    if n == 0:
        return table, torch.zeros(1, dtype=torch.int64, device=coords.device)
    coords = coords.contiguous()
    keys = torch.empty(n, dtype=torch.int64, device=coords.device)
    with taichi_runtime.on_device(coords):
        _linear_keys(coords, keys, *spatial_shape)
    max_key = spatial_shape[0] * spatial_shape[1] * spatial_shape[2] * (int(coords[:, 0].max()) + 1) - 1
    sorted_keys, order = radix_sort(keys, key_bits(max_key))
    repeats = torch.zeros(1, dtype=torch.int64, device=coords.device)
    with taichi_runtime.on_device(coords):
        _count_repeats(sorted_keys, repeats)
        _identity_row(table, num_offsets // 2)
        if num_offsets > 1:
            _lookup(coords, sorted_keys, order, table, *spatial_shape, *kernel_size, *dilation)
    return table, repeats


# Rows -------------------------------------------------------------------------------------------------------


@ti.kernel
def _gather_rows(src: ti.types.ndarray(ndim=2), index: ti.types.ndarray(dtype=ti.i64, ndim=1),
                 out: ti.types.ndarray(ndim=2)):
    for r, c in ti.ndrange(index.shape[0], src.shape[1]):
        out[r, c] = src[index[r], c]


@ti.kernel
def _sum_pair_rows(product: ti.types.ndarray(ndim=2), row_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
                   rows: ti.types.ndarray(dtype=ti.i32, ndim=1), out: ti.types.ndarray(ndim=2)):
    # Each output summed by its own thread over its pairs (reference.output_pairs), in offset order:
    # deterministic, no atomics.
    for n, c in ti.ndrange(out.shape[0], out.shape[1]):
        total = out[n, c]
        for i in range(row_start[n], row_start[n + 1]):
            total += product[rows[i], c]
        out[n, c] = total


def taichi_gather(src: torch.Tensor, index: torch.Tensor, out: torch.Tensor) -> None:
    """out[i] = src[index[i]]: src [M, C], index int64 [m], out [m, C] (contiguous)."""
    if index.shape[0]:
        with taichi_runtime.on_device(src):
            _gather_rows(src, index, out)


def taichi_sum_pairs(out: torch.Tensor, product: torch.Tensor, rulebook: reference.Rulebook) -> None:
    """``reference.PairSum``: out [N, C] += each output's pair rows of product [P, C]."""
    if out.numel():
        with taichi_runtime.on_device(out):
            _sum_pair_rows(product, *reference.output_pairs(rulebook), out)


def _cuda_rows(features: torch.Tensor) -> tuple[reference.RowGather, reference.PairSum] | None:
    return (taichi_gather, taichi_sum_pairs) if features.dtype in _TAICHI_ROW_DTYPES else None


forward, backward = reference.driver_functions(_cuda_rows)
