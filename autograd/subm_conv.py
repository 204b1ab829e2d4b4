"""Submanifold sparse 3D convolution (spconv's ``SubMConv3d``): the output sites are the input sites.

Weight layout: ``weight[kz, ky, kx, C_in, C_out]``, indexed (dz, dy, dx) over the kernel; entry
(iz, iy, ix) multiplies the input voxel at (z + (iz - kz // 2) * dilation_z, y + (iy - ky // 2) * dilation_y,
x + (ix - kx // 2) * dilation_x): a cross-correlation like ``torch.nn.functional.conv3d`` (whose weight
[C_out, C_in, kz, ky, kx] converts with ``weight_from_conv3d``). spconv 2.x stores ``SubMConv3d.weight`` as
[C_out, kz, ky, kx, C_in] over the same (z, y, x) kernel axes: ``weight_from_spconv`` / ``weight_to_spconv``.

Kernel maps (rulebooks) are built once per coordinate set and shared by every layer over the same voxels:
``kernel_map(voxels, ..., indice_key=...)`` caches them on the voxels' coords tensor (as spconv's
``indice_key`` does on its tensor), or build one with ``build_kernel_map`` and pass it along.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from unilion.autograd import checks
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.kernels import current_backend, kernel
from unilion.kernels.subm_conv.reference import Rulebook, accumulation_dtype

Int3 = tuple[int, int, int]


@dataclass(frozen=True, eq=False)
class KernelMap:
    """The rulebook of one coordinate set (see ``unilion.kernels.subm_conv.reference``).

    ``rulebook.neighbors`` int32 [K, N] (input row per (offset, output), -1 if absent); ``rulebook.in_index`` /
    ``out_index`` int64 [P] (the pairs of every offset but the centre, offset-major, sorted by output within
    an offset); ``rulebook.starts`` (K + 1 host ints) delimit the offsets.
    """

    kernel_size: Int3
    dilation: Int3
    spatial_shape: Int3
    rulebook: Rulebook

    @property
    def num_voxels(self) -> int:
        return int(self.rulebook.neighbors.shape[1])

    @property
    def num_offsets(self) -> int:
        return int(self.rulebook.neighbors.shape[0])

    @property
    def device(self) -> torch.device:
        return self.rulebook.neighbors.device

    def pair_counts(self) -> tuple[int, ...]:
        """Pairs per offset (the centre counts its N identity pairs)."""
        s = self.rulebook.starts
        centre = self.num_offsets // 2
        return tuple(self.num_voxels if o == centre else s[o + 1] - s[o] for o in range(self.num_offsets))


_stats = {"builds": 0}


def kernel_map_builds() -> int:
    """How many kernel maps were built so far in this process (cache hits do not count)."""
    return _stats["builds"]


def _kernel_tuple(name: str, value: object, *, odd: bool) -> Int3:
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value,) * 3
    out = checks.int_tuple(name, value, 3)
    if odd and any(k % 2 == 0 for k in out):
        raise ValueError(f"{name}: submanifold convolution needs odd kernel sizes (a centre), got {value!r}")
    return out


def _nonzero(mask: torch.Tensor, count: int) -> torch.Tensor:
    """int64 [count] positions of the set entries of a 1-D bool ``mask`` holding ``count`` of them; with the count
    known, ``nonzero_static`` needs no host sync for the size (plain ``nonzero`` where a torch lacks its kernel)."""
    try:
        return torch.nonzero_static(mask, size=count).squeeze(1)
    except (NotImplementedError, RuntimeError):
        return mask.nonzero().squeeze(1)


def build_kernel_map(coords: torch.Tensor, spatial_shape: Sequence[int], kernel_size: int | Sequence[int] = 3,
                     dilation: int | Sequence[int] = 1, *, backend: str | None = None) -> KernelMap:
    """The rulebook of ``coords`` int32 [N, 4] (b, z, y, x), unique, inside ``spatial_shape`` (Z, Y, X).

    kernel_size / dilation: an int or (kz, ky, kx); kernel sizes must be odd. Raises ``ValueError`` on
    duplicated coords or coords outside the grid. Two host synchronisations: the bounds check, and the duplicate
    count with the pair counts.
    """
    checks.tensor("coords", coords, ndim=2, dtypes=(torch.int32,))
    if coords.shape[1] != 4:
        raise ValueError(f"coords: expected shape (N, 4) as (batch, z, y, x), got {tuple(coords.shape)}")
    shape = checks.int_tuple("spatial_shape", spatial_shape, 3)
    size = _kernel_tuple("kernel_size", kernel_size, odd=True)
    dil = _kernel_tuple("dilation", dilation, odd=False)
    n = coords.shape[0]
    if n:
        low, high = coords.aminmax(dim=0)
        bounds = torch.cat((low, high)).tolist()  # one host sync, no copy to the device
        if min(bounds[:4]) < 0 or any(h >= s for h, s in zip(bounds[5:], shape)):
            raise ValueError(f"coords: expected batch >= 0 and (z, y, x) inside spatial_shape {shape}")
    table, duplicates = kernel("subm_conv", "neighbors", current_backend(backend))(coords, shape, size, dil)
    centre = table.shape[0] // 2
    valid = table >= 0
    valid[centre] = False
    duplicates, *counts = torch.cat((duplicates, valid.sum(1))).tolist()  # one host sync for both
    if duplicates:
        raise ValueError(f"coords: {duplicates} voxel(s) repeat another voxel's (batch, z, y, x); submanifold "
                         f"convolution needs unique sites (merge duplicates first)")
    starts = [0]
    for c in counts:
        starts.append(starts[-1] + c)
    # Row-major entries: offset-major, sorted by output. int64: torch's index ops run slower on int32 on the CPU.
    entries = _nonzero(valid.view(-1), starts[-1])
    in_index = table.view(-1).index_select(0, entries).long()
    out_index = entries.remainder_(max(table.shape[1], 1))
    _stats["builds"] += 1
    return KernelMap(size, dil, shape, Rulebook(table, in_index, out_index, tuple(starts), {}))


# Kernel-map cache: coords tensor -> {(indice_key, kernel_size, dilation, spatial_shape): KernelMap}. Entries
# live as long as the coords tensor (weakref) and are dropped if it is modified in place (its version moves).
_cache: dict[int, tuple[weakref.ref, int, dict[tuple, KernelMap]]] = {}
_cache_lock = threading.RLock()  # re-entrant: a weakref callback may run while it is held


def _version(t: torch.Tensor) -> int:
    try:
        return t._version
    except RuntimeError:  # inference tensors keep no version counter (and cannot change outside inference mode)
        return -1


def _maps_of(coords: torch.Tensor) -> dict[tuple, KernelMap]:
    key = id(coords)
    with _cache_lock:
        entry = _cache.get(key)
        if entry is not None and entry[0]() is coords and entry[1] == _version(coords):
            return entry[2]
        maps: dict[tuple, KernelMap] = {}

        def drop(_: Any, key: int = key) -> None:
            with _cache_lock:
                current = _cache.get(key)
                if current is not None and current[0]() is None:
                    del _cache[key]

        _cache[key] = (weakref.ref(coords, drop), _version(coords), maps)
        return maps


def kernel_map(voxels: SparseVoxels, kernel_size: int | Sequence[int] = 3, dilation: int | Sequence[int] = 1,
               indice_key: Hashable | None = None, *, backend: str | None = None) -> KernelMap:
    """The kernel map of ``voxels``' coords: with an ``indice_key``, built once and shared by every call with
    the same coords tensor, key, kernel size and dilation (as spconv's ``indice_key``); without, built anew."""
    if not isinstance(voxels, SparseVoxels):
        raise TypeError(f"voxels: expected SparseVoxels, got {type(voxels).__name__}")
    if indice_key is None:
        return build_kernel_map(voxels.coords, voxels.spatial_shape, kernel_size, dilation, backend=backend)
    try:
        hash(indice_key)
    except TypeError:
        raise TypeError(f"indice_key: expected a hashable key (e.g. a str), got {type(indice_key).__name__}") from None
    maps = _maps_of(voxels.coords)
    key = (indice_key, _kernel_tuple("kernel_size", kernel_size, odd=True),
           _kernel_tuple("dilation", dilation, odd=False), voxels.spatial_shape)
    found = maps.get(key)
    if found is None:
        found = maps[key] = build_kernel_map(voxels.coords, voxels.spatial_shape, kernel_size, dilation,
                                             backend=backend)
    return found


class SubMConv3dFunction(torch.autograd.Function):
    """features [N, C_in], weight [K, C_in, C_out], bias [C_out] | None -> [N, C_out]."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, rulebook: Rulebook,
                backend: str) -> torch.Tensor:
        ctx.rulebook, ctx.backend = rulebook, backend
        ctx.save_for_backward(features, weight)
        return kernel("subm_conv", "forward", backend)(features, weight, bias, rulebook)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        features, weight = ctx.saved_tensors
        need_features, need_weight, need_bias = ctx.needs_input_grad[:3]
        grad_out = grad_out.contiguous()
        grad_features, grad_weight = None, None
        if need_features or need_weight:
            grad_features, grad_weight = kernel("subm_conv", "backward", ctx.backend)(
                grad_out, features, weight, ctx.rulebook, need_features, need_weight)
        grad_bias = grad_out.sum(0, dtype=accumulation_dtype(grad_out.dtype)).to(grad_out.dtype) if need_bias else None
        return grad_features, grad_weight, grad_bias, None, None


def subm_conv3d(features: torch.Tensor, kernel_map: KernelMap, weight: torch.Tensor,
                bias: torch.Tensor | None = None, *, backend: str | None = None) -> torch.Tensor:
    """Submanifold convolution of ``features`` [N, C_in] over ``kernel_map``'s voxels -> [N, C_out].

    weight [kz, ky, kx, C_in, C_out] (see the module docstring), bias [C_out] or None, both in the features'
    dtype (float16, bfloat16, float32 or float64; half types run their GEMMs in their dtype and sum the
    offsets in float32). Differentiable in features, weight and bias.
    """
    checks.tensor("features", features, ndim=2, dtypes=checks.FLOAT_DTYPES)
    if not isinstance(kernel_map, KernelMap):
        raise TypeError(f"kernel_map: expected KernelMap, got {type(kernel_map).__name__}")
    n, c_in = features.shape
    if n != kernel_map.num_voxels:
        raise ValueError(f"features: expected {kernel_map.num_voxels} rows (the kernel map's voxels), got {n}")
    checks.tensor("weight", weight, ndim=5, dtypes=(features.dtype,))
    if tuple(weight.shape[:3]) != kernel_map.kernel_size or weight.shape[3] != c_in:
        want = (*kernel_map.kernel_size, c_in, "C_out")
        raise ValueError(f"weight: expected shape {want} as (kz, ky, kx, C_in, C_out), got {tuple(weight.shape)}")
    c_out = weight.shape[4]
    if bias is not None:
        checks.tensor("bias", bias, dtypes=(features.dtype,), shape=(c_out,))
    named = [("features", features), ("kernel_map", kernel_map.rulebook.neighbors), ("weight", weight)]
    checks.same_device(named + ([("bias", bias)] if bias is not None else []))
    flat = weight.reshape(kernel_map.num_offsets, c_in, c_out)
    return SubMConv3dFunction.apply(features.contiguous(), flat.contiguous(), bias, kernel_map.rulebook,
                                    current_backend(backend))


def weight_from_spconv(weight: torch.Tensor) -> torch.Tensor:
    """spconv 2.x ``SubMConv3d.weight`` [C_out, kz, ky, kx, C_in] -> ours [kz, ky, kx, C_in, C_out]."""
    checks.tensor("weight", weight, ndim=5, dtypes=checks.FLOAT_DTYPES)
    return weight.permute(1, 2, 3, 4, 0).contiguous()


def weight_to_spconv(weight: torch.Tensor) -> torch.Tensor:
    """Ours [kz, ky, kx, C_in, C_out] -> spconv 2.x [C_out, kz, ky, kx, C_in]."""
    checks.tensor("weight", weight, ndim=5, dtypes=checks.FLOAT_DTYPES)
    return weight.permute(4, 0, 1, 2, 3).contiguous()


def weight_from_conv3d(weight: torch.Tensor) -> torch.Tensor:
    """``torch.nn.Conv3d`` weight [C_out, C_in, kz, ky, kx] -> ours [kz, ky, kx, C_in, C_out]."""
    checks.tensor("weight", weight, ndim=5, dtypes=checks.FLOAT_DTYPES)
    return weight.permute(2, 3, 4, 1, 0).contiguous()
