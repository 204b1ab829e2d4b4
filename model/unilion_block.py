"""UniLION block (SPEC 4.5, paper Fig. "block"): a hierarchical encoder-decoder over sparse voxels.

Encoder stage i (i = 0 .. depth-1): add the learned position embedding, UniLION layer (the second stage, every
odd-indexed one, with shifted windows), then ``VoxelMerging``: 3D spatial feature descriptor, merge down-scale (2, 2, 2)
summing duplicates, LayerNorm. Decoder stage i: UniLION layer at the current resolution, voxel expanding onto
the skip voxels of the matching encoder stage (skip features + expanded features), LayerNorm.

Every layer of a block uses the block's window shape and group size in voxel units of its own resolution (as
the authors' code does: the window is not scaled with the down-scale, so it covers 2x / 4x the extent at
1/2 and 1/4 resolution). Decoder stage i has the shift setting of encoder stage i, so the last decoder runs
on the same sites with the same windows as the last encoder stage and reuses its window partition.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from unilion.autograd.merge import Merged, expand, merge
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.window_partition import WindowPartition
from unilion.model.position_embedding import PositionEmbedding
from unilion.model.sparse_conv import SpatialFeatureDescriptor
from unilion.model.unilion_layer import OperatorFactory, UniLIONLayer
from unilion.model.voxel_generation import DIFFUSION_OFFSETS, generate_voxels


class VoxelMerging(nn.Module):
    """[3D spatial feature descriptor ->] [voxel generation ->] merge (sum, ``downscale`` (sx, sy, sz)) -> LayerNorm.

    SparseVoxels [N, dim] -> ``Merged`` (voxels [M, dim] on ceil(grid / downscale), inverse, counts). With
    ``generation_ratio`` > 0 the zero-feature diffused copies are added at the input resolution before the
    merge (the authors' order), and ``inverse`` covers the N + 4K concatenated rows (originals first).
    """

    def __init__(self, dim: int, downscale: Sequence[int] = (2, 2, 2), sfd: bool = True,
                 generation_ratio: float = 0.0, generation_offsets: Sequence[Sequence[int]] = DIFFUSION_OFFSETS
                 ) -> None:
        super().__init__()
        self.downscale = tuple(int(s) for s in downscale)
        if len(self.downscale) != 3 or any(s <= 0 for s in self.downscale):
            raise ValueError(f"downscale: expected 3 positive ints (x, y, z), got {downscale!r}")
        if not 0.0 <= generation_ratio <= 1.0:
            raise ValueError(f"generation_ratio: expected a fraction in [0, 1], got {generation_ratio}")
        self.sfd = SpatialFeatureDescriptor(dim) if sfd else None
        self.generation_ratio = float(generation_ratio)
        self.generation_offsets = tuple(tuple(int(v) for v in o) for o in generation_offsets)
        self.norm = nn.LayerNorm(dim)

    def forward(self, voxels: SparseVoxels) -> Merged:
        if self.sfd is not None:
            voxels = self.sfd(voxels)
        if self.generation_ratio > 0:
            m = generate_voxels(voxels, self.generation_ratio, self.generation_offsets, self.downscale)
        else:
            m = merge(voxels, self.downscale, "sum")
        return Merged(m.voxels.replace(features=self.norm(m.voxels.features)), m.inverse, m.counts)

    def extra_repr(self) -> str:
        return f"downscale={self.downscale}, generation_ratio={self.generation_ratio}"


def _rates(drop_path: float | Sequence[float], count: int) -> list[float]:
    if isinstance(drop_path, (int, float)):
        return [float(drop_path)] * count
    rates = [float(r) for r in drop_path]
    if len(rates) != count:
        raise ValueError(f"drop_path: expected one rate or {count} rates (one per operator block), got {len(rates)}")
    return rates


class UniLIONBlock(nn.Module):
    """Hierarchical UniLION block: SparseVoxels [N, dim] -> the same sites, features [N, dim].

    ``drop_path``: one rate, or one per operator block in the order encoder 0 (x, y), encoder 1 (x, y), ...,
    decoder 0 (x, y), ... (4 * depth rates).
    """

    def __init__(self, dim: int, window_shape: Sequence[int], group_size: int, depth: int = 2,
                 down_scales: Sequence[Sequence[int]] | None = None, shifted: bool = True,
                 operator: str | OperatorFactory = "mamba", operator_kwargs: Mapping[str, Any] | None = None,
                 drop_path: float | Sequence[float] = 0.2, pos_norm: str = "batch") -> None:
        super().__init__()
        if depth <= 0:
            raise ValueError(f"depth: expected a positive int, got {depth}")
        down_scales = ((2, 2, 2),) * depth if down_scales is None else tuple(tuple(s) for s in down_scales)
        if len(down_scales) != depth:
            raise ValueError(f"down_scales: expected {depth} (x, y, z) scales, got {len(down_scales)}")
        self.dim, self.depth = int(dim), int(depth)
        self.window_shape, self.group_size = tuple(window_shape), int(group_size)
        self.shifts = tuple(bool(shifted) and i % 2 == 1 for i in range(depth))
        rates = _rates(drop_path, 4 * depth)

        def layer(i: int, shift: bool) -> UniLIONLayer:
            return UniLIONLayer(dim, window_shape, group_size, shift, operator, operator_kwargs,
                                rates[2 * i: 2 * i + 2])

        self.pos_embeds = nn.ModuleList(PositionEmbedding(dim, norm=pos_norm) for _ in range(depth))
        self.encoders = nn.ModuleList(layer(i, self.shifts[i]) for i in range(depth))
        self.downs = nn.ModuleList(VoxelMerging(dim, s) for s in down_scales)
        self.decoders = nn.ModuleList(layer(depth + i, self.shifts[i]) for i in range(depth))
        self.decoder_norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(depth))

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        skips: list[SparseVoxels] = []
        inverses: list[torch.Tensor] = []
        partitions: dict[tuple[int, bool], WindowPartition] = {}  # (level, shifted) -> partition
        x = voxels
        for level, (pos, enc, down) in enumerate(zip(self.pos_embeds, self.encoders, self.downs)):
            x = x.replace(features=x.features + pos(x))
            part = partitions[(level, enc.shifted)] = enc.partition(x)
            x = enc(x, part)
            skips.append(x)
            merged = down(x)
            inverses.append(merged.inverse)
            x = merged.voxels
        for i, (dec, norm) in enumerate(zip(self.decoders, self.decoder_norms)):
            level = self.depth - i  # resolution level of x: 0 = input
            x = dec(x, partitions.get((level, dec.shifted)))
            skip = skips[level - 1]
            x = skip.replace(features=norm(skip.features + expand(x.features, inverses[level - 1])))
        return x

    def extra_repr(self) -> str:
        return f"dim={self.dim}, depth={self.depth}, window_shape={self.window_shape}, group_size={self.group_size}"
