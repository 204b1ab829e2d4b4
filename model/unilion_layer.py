"""UniLION layer (SPEC 4.4): two linear-group-RNN operator blocks over the same voxels, the first on the X-order
window grouping, the second on the Y-order one (the Y block sees the X block's output).

Operators are pluggable: a registry maps a name to a factory ``(dim, drop_path, **kwargs) -> nn.Module`` whose
module maps groups (groups, G, dim) -> (groups, G, dim). "mamba" (``MambaBlock``) is registered; RWKV can be
added with ``register_operator``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from torch import nn

from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.window_partition import WindowPartition, window_partition
from unilion.model.mamba import MambaBlock

OperatorFactory = Callable[..., nn.Module]

_OPERATORS: dict[str, OperatorFactory] = {}


def register_operator(name: str, factory: OperatorFactory) -> None:
    """Register ``factory(dim, drop_path, **kwargs) -> module over (groups, G, dim)`` under ``name``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name: expected a non-empty str, got {name!r}")
    if not callable(factory):
        raise TypeError(f"factory: expected a callable, got {type(factory).__name__}")
    _OPERATORS[name.lower()] = factory


def operator_names() -> tuple[str, ...]:
    return tuple(sorted(_OPERATORS))


def build_operator(operator: str | OperatorFactory, dim: int, drop_path: float,
                   kwargs: Mapping[str, Any] | None = None) -> nn.Module:
    """One operator block from a registered name (case-insensitive) or a factory."""
    kwargs = dict(kwargs or {})
    if isinstance(operator, str):
        factory = _OPERATORS.get(operator.lower())
        if factory is None:
            raise ValueError(f"operator: unknown operator {operator!r}; registered: {', '.join(operator_names())}")
    elif callable(operator):
        factory = operator
    else:
        raise TypeError(f"operator: expected a registered name or a factory, got {type(operator).__name__}")
    return factory(dim, drop_path, **kwargs)


def _mamba(dim: int, drop_path: float, **kwargs: Any) -> nn.Module:
    return MambaBlock(dim, drop_path=drop_path, **kwargs)


register_operator("mamba", _mamba)


def _int3(name: str, value: Sequence[int]) -> tuple[int, int, int]:
    out = tuple(int(v) for v in value)
    if len(out) != 3 or any(v <= 0 for v in out):
        raise ValueError(f"{name}: expected 3 positive ints (x, y, z), got {value!r}")
    return out  # type: ignore[return-value]


def _pair(name: str, value: float | Sequence[float]) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        return float(value), float(value)
    out = tuple(float(v) for v in value)
    if len(out) != 2:
        raise ValueError(f"{name}: expected a float or 2 floats (x block, y block), got {value!r}")
    return out  # type: ignore[return-value]


class UniLIONLayer(nn.Module):
    """X-order then Y-order operator block over ``window_partition(voxels, window_shape, group_size, shifted)``.

    SparseVoxels [N, dim] in, same sites out (features [N, dim]). ``drop_path``: one rate or (x block, y block).
    """

    def __init__(self, dim: int, window_shape: Sequence[int], group_size: int, shifted: bool = False,
                 operator: str | OperatorFactory = "mamba", operator_kwargs: Mapping[str, Any] | None = None,
                 drop_path: float | Sequence[float] = 0.2) -> None:
        super().__init__()
        if int(group_size) <= 0:
            raise ValueError(f"group_size: expected a positive int, got {group_size!r}")
        self.dim = int(dim)
        self.window_shape = _int3("window_shape", window_shape)
        self.group_size = int(group_size)
        self.shifted = bool(shifted)
        rates = _pair("drop_path", drop_path)
        self.blocks = nn.ModuleList(build_operator(operator, self.dim, r, operator_kwargs) for r in rates)
        self.orders = ("x", "y")

    def partition(self, voxels: SparseVoxels) -> WindowPartition:
        """This layer's window partition of ``voxels`` (reusable by a layer with the same settings and sites)."""
        return window_partition(voxels, self.window_shape, self.group_size, self.shifted)

    def forward(self, voxels: SparseVoxels, partition: WindowPartition | None = None) -> SparseVoxels:
        if voxels.num_channels != self.dim:
            raise ValueError(f"voxels: expected {self.dim} channels, got {voxels.num_channels}")
        if voxels.num_voxels == 0:
            return voxels
        if partition is not None and partition.scatter_x.shape[0] != voxels.num_voxels:
            raise ValueError(f"partition: built for {partition.scatter_x.shape[0]} voxels, got {voxels.num_voxels}")
        part = self.partition(voxels) if partition is None else partition
        features = voxels.features
        for order, block in zip(self.orders, self.blocks):
            features = part.ungroup(block(part.group(features, order)), order)
        return voxels.replace(features=features)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, window_shape={self.window_shape}, group_size={self.group_size}, shifted={self.shifted}"

