"""Sparse convolution modules: spconv-style ``SubMConv3d`` and UniLION's 3D spatial feature descriptor."""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from typing import Any

import torch
from torch import nn

from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.subm_conv import kernel_map, subm_conv3d, weight_from_spconv


def _triple(name: str, value: int | Sequence[int]) -> tuple[int, int, int]:
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,) * 3
    if isinstance(value, Sequence) and len(value) == 3 and all(isinstance(v, int) and not isinstance(v, bool)
                                                                for v in value):
        return tuple(value)  # type: ignore[return-value]
    raise TypeError(f"{name}: expected an int or a sequence of 3 ints, got {value!r}")


class SubMConv3d(nn.Module):
    """Submanifold 3D convolution over ``SparseVoxels`` (spconv's ``SubMConv3d`` arguments).

    Output sites = input sites; features [N, in_channels] -> [N, out_channels]. ``weight`` is
    [kz, ky, kx, in_channels, out_channels] (see ``unilion.autograd.subm_conv``). Layers given the same
    ``indice_key`` over the same voxels share one kernel map. ``padding`` is ignored (submanifold), and
    ``stride`` must be 1: strided (regular) sparse convolution is not implemented yet (``ValueError``).
    Odd kernel sizes only; dilation is supported.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | Sequence[int] = 3,
                 stride: int | Sequence[int] = 1, padding: Any = None, dilation: int | Sequence[int] = 1,
                 bias: bool = True, indice_key: Hashable | None = None, *, device: Any = None,
                 dtype: torch.dtype | None = None) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("out_channels", out_channels)):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        if _triple("stride", stride) != (1, 1, 1):
            raise ValueError(f"stride: only stride 1 (submanifold) is implemented, got {stride!r}")
        self.kernel_size = _triple("kernel_size", kernel_size)
        if any(k <= 0 or k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"kernel_size: expected odd positive sizes, got {kernel_size!r}")
        self.dilation = _triple("dilation", dilation)
        if any(d <= 0 for d in self.dilation):
            raise ValueError(f"dilation: expected positive values, got {dilation!r}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.indice_key = indice_key
        factory = {"device": device, "dtype": dtype}
        self.weight = nn.Parameter(torch.empty(*self.kernel_size, in_channels, out_channels, **factory))
        self.bias = nn.Parameter(torch.empty(out_channels, **factory)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """spconv's init: kaiming-uniform with a = sqrt(5) over fan_in = in_channels * kernel volume, i.e.
        U(-1/sqrt(fan_in), 1/sqrt(fan_in)); the bias likewise."""
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        kmap = kernel_map(voxels, self.kernel_size, self.dilation, self.indice_key)
        return voxels.replace(features=subm_conv3d(voxels.features, kmap, self.weight, self.bias))

    @torch.no_grad()
    def load_spconv_weights(self, weight: torch.Tensor, bias: torch.Tensor | None = None) -> None:
        """Copy an spconv 2.x ``SubMConv3d``'s ``weight`` [C_out, kz, ky, kx, C_in] (and ``bias``)."""
        if (bias is None) != (self.bias is None):
            raise ValueError("bias: expected a bias exactly when this layer has one")
        self.weight.copy_(weight_from_spconv(weight))
        if bias is not None:
            self.bias.copy_(bias)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"dilation={self.dilation}, bias={self.bias is not None}, indice_key={self.indice_key!r}")


class SpatialFeatureDescriptor(nn.Module):
    """UniLION's 3D spatial feature descriptor: SubMConv3d 3x3x3 (no bias) -> LayerNorm -> GELU, restoring the
    local 3D neighbourhood that flattening voxels into 1D sequences loses. SparseVoxels in and out (same sites).

    Descriptors over the same voxels with the same ``indice_key`` (LION uses "subm") share one kernel map.
    """

    def __init__(self, channels: int, kernel_size: int | Sequence[int] = 3, indice_key: Hashable | None = "subm",
                 *, device: Any = None, dtype: torch.dtype | None = None) -> None:
        super().__init__()
        self.conv = SubMConv3d(channels, channels, kernel_size, bias=False, indice_key=indice_key, device=device,
                               dtype=dtype)
        self.norm = nn.LayerNorm(channels, device=device, dtype=dtype)
        self.act = nn.GELU()

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        out = self.conv(voxels)
        return out.replace(features=self.act(self.norm(out.features)))
