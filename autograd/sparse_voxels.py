"""``SparseVoxels``: the sparse 3D tensor every op and module passes around.

features [N, C] float; coords [N, 4] int32 as (batch, z, y, x) (spconv's order); spatial_shape (Z, Y, X);
batch_size. Converts to and from spconv's ``SparseConvTensor`` fields without importing spconv.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from unilion.autograd import checks


@dataclass(frozen=True, eq=False)
class SparseVoxels:
    """Sparse voxels of a batch. Validated on construction (shapes, dtypes, device, coords in range)."""

    features: torch.Tensor
    coords: torch.Tensor
    spatial_shape: tuple[int, int, int]
    batch_size: int
    validate: bool = field(default=True, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "spatial_shape", checks.int_tuple("spatial_shape", self.spatial_shape, 3))
        checks.positive_int("batch_size", self.batch_size)
        features = checks.tensor("features", self.features, ndim=2, dtypes=checks.FLOAT_DTYPES)
        coords = checks.tensor("coords", self.coords, ndim=2, dtypes=(torch.int32,))
        if coords.shape[1] != 4:
            raise ValueError(f"coords: expected shape (N, 4) as (batch, z, y, x), got {tuple(coords.shape)}")
        if features.shape[0] != coords.shape[0]:
            raise ValueError(
                f"features: expected {coords.shape[0]} rows (one per coord), got {features.shape[0]}"
            )
        checks.same_device([("coords", coords), ("features", features)])
        if self.validate and coords.shape[0] > 0:
            upper = torch.tensor((self.batch_size, *self.spatial_shape), device=coords.device, dtype=torch.int32)
            if bool(((coords < 0) | (coords >= upper)).any()):
                raise ValueError(
                    f"coords: every (batch, z, y, x) must lie in [0, {(self.batch_size, *self.spatial_shape)})"
                )

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.features.shape[1])

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def replace(self, **changes: Any) -> SparseVoxels:
        """A copy with some fields replaced, e.g. ``voxels.replace(features=new_features)``."""
        fields = dict(features=self.features, coords=self.coords, spatial_shape=self.spatial_shape,
                      batch_size=self.batch_size)
        unknown = set(changes) - set(fields)
        if unknown:
            raise ValueError(f"replace: unknown field(s) {sorted(unknown)}; expected some of {sorted(fields)}")
        # Coords are unchanged when only features change: skip the range check then.
        keep_coords = "coords" not in changes and "spatial_shape" not in changes and "batch_size" not in changes
        fields.update(changes)
        return SparseVoxels(**fields, validate=not keep_coords)

    def to(self, device: torch.device | str) -> SparseVoxels:
        return SparseVoxels(self.features.to(device), self.coords.to(device), self.spatial_shape,
                            self.batch_size, validate=False)

    def keys(self) -> torch.Tensor:
        """Linear key ((b*Z + z)*Y + y)*X + x of every voxel, int64 [N]."""
        z_size, y_size, x_size = self.spatial_shape
        c = self.coords.long()
        return ((c[:, 0] * z_size + c[:, 1]) * y_size + c[:, 2]) * x_size + c[:, 3]

    # spconv interop -------------------------------------------------------------------------
    def to_spconv_fields(self) -> tuple[torch.Tensor, torch.Tensor, list[int], int]:
        """``(features, indices, spatial_shape, batch_size)`` as ``spconv.SparseConvTensor(*fields)`` takes."""
        return self.features, self.coords, list(self.spatial_shape), self.batch_size

    @classmethod
    def from_spconv_fields(cls, features: torch.Tensor, indices: torch.Tensor, spatial_shape: Sequence[int],
                           batch_size: int) -> SparseVoxels:
        """From spconv's fields (``t.features, t.indices, t.spatial_shape, t.batch_size``)."""
        return cls(features, indices.to(torch.int32), tuple(int(s) for s in spatial_shape), int(batch_size))

    @classmethod
    def from_spconv(cls, sparse_conv_tensor: Any) -> SparseVoxels:
        """From any object with spconv ``SparseConvTensor``'s attributes (duck-typed; spconv not imported)."""
        t = sparse_conv_tensor
        return cls.from_spconv_fields(t.features, t.indices, t.spatial_shape, t.batch_size)
