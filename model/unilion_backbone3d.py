"""UniLION 3D backbone (SPEC 4.6): the unified sparse backbone over merged LiDAR / camera / temporal voxels.

    input merge (sum duplicates of the concatenated modalities) -> LayerNorm
    -> 3D spatial feature descriptor at full resolution -> LayerNorm
    -> num_blocks x [UniLION block i -> VoxelMerging: SFD, voxel generation, merge down-scale (1, 1, 2), LayerNorm]
    -> output UniLION layer (window (13, 13, 2), group 256)

Paper setting: grid (Z, Y, X) = (32, 360, 360), dim 128, windows (13,13,32), (13,13,16), (13,13,8), (13,13,4),
groups 4096, 2048, 1024, 512, drop path 0.2, generation ratio 0.2; the output grid has Z = 32 / 2^4 = 2.
The LayerNorms after the input merge and after the first descriptor follow the authors' code.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.utils.checkpoint
from torch import nn

from unilion.autograd.merge import merge
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.kernels.keys import merged_shape
from unilion.model.sparse_conv import SpatialFeatureDescriptor
from unilion.model.unilion_block import UniLIONBlock, VoxelMerging
from unilion.model.unilion_layer import OperatorFactory, UniLIONLayer
from unilion.model.voxel_generation import DIFFUSION_OFFSETS

PAPER_WINDOWS: tuple[tuple[int, int, int], ...] = ((13, 13, 32), (13, 13, 16), (13, 13, 8), (13, 13, 4))
PAPER_GROUPS: tuple[int, ...] = (4096, 2048, 1024, 512)

# A CPU-sized setting that keeps every component: 3 blocks on a 16 x 128 x 128 grid, so the output still has Z = 2.
# (The same backbone as model/configs/tiny.yaml.)
TINY_CONFIG: dict[str, Any] = {
    "sparse_shape": (16, 128, 128),
    "dim": 32,
    "num_blocks": 3,
    "windows": ((8, 8, 16), (8, 8, 8), (8, 8, 4)),
    "group_sizes": (256, 128, 64),
    "output_window": (8, 8, 2),
    "output_group_size": 64,
    "drop_path": 0.1,
}


def _int_tuple(name: str, value: Sequence[int], length: int) -> tuple[int, ...]:
    out = tuple(int(v) for v in value)
    if len(out) != length or any(v <= 0 for v in out):
        raise ValueError(f"{name}: expected {length} positive ints, got {value!r}")
    return out


def _checkpointed_block(block: nn.Module, x: SparseVoxels, features: torch.Tensor) -> SparseVoxels:
    """``block(x)`` with the features as a tensor argument: checkpoint stashes and replays the RNG state of the
    devices of its tensor arguments only, so without it a CUDA drop path draws a new mask in the recompute."""
    return block(x.replace(features=features))


class UniLIONBackbone3D(nn.Module):
    """SparseVoxels [N, dim] on ``sparse_shape`` (Z, Y, X), possibly with duplicate sites -> SparseVoxels
    [M, dim] on ``out_spatial_shape`` (Z / 2^num_blocks, Y, X), coords sorted by key.

    Windows / down-scales are (x, y, z). ``drop_path_schedule``: "constant" (every operator block gets
    ``drop_path``) or "linear" (0 .. ``drop_path`` over the operator blocks in forward order).
    """

    def __init__(self, sparse_shape: Sequence[int] = (32, 360, 360), dim: int = 128,
                 windows: Sequence[Sequence[int]] = PAPER_WINDOWS, group_sizes: Sequence[int] = PAPER_GROUPS,
                 num_blocks: int | None = None, depth: int = 2,
                 block_down_scale: Sequence[int] | Sequence[Sequence[int]] = (2, 2, 2),
                 z_down_scale: Sequence[int] = (1, 1, 2), shifted: bool = True,
                 output_window: Sequence[int] = (13, 13, 2), output_group_size: int = 256, output_shifted: bool = True,
                 drop_path: float = 0.2, drop_path_schedule: str = "constant", generation_ratio: float = 0.2,
                 generation_offsets: Sequence[Sequence[int]] = DIFFUSION_OFFSETS,
                 operator: str | OperatorFactory = "mamba", operator_kwargs: Mapping[str, Any] | None = None,
                 pos_norm: str = "batch", checkpoint_blocks: bool = False) -> None:
        super().__init__()
        self.sparse_shape = _int_tuple("sparse_shape", sparse_shape, 3)
        num_blocks = len(windows) if num_blocks is None else int(num_blocks)
        if num_blocks <= 0:
            raise ValueError(f"num_blocks: expected a positive int, got {num_blocks}")
        if len(windows) != num_blocks or len(group_sizes) != num_blocks:
            raise ValueError(f"windows / group_sizes: expected num_blocks={num_blocks} entries, got "
                             f"{len(windows)} / {len(group_sizes)}")
        if drop_path_schedule not in ("constant", "linear"):
            raise ValueError(f"drop_path_schedule: expected 'constant' or 'linear', got {drop_path_schedule!r}")
        self.dim, self.num_blocks = int(dim), num_blocks
        self.windows = tuple(_int_tuple("windows", w, 3) for w in windows)
        self.group_sizes = tuple(int(g) for g in group_sizes)
        self.z_down_scale = _int_tuple("z_down_scale", z_down_scale, 3)
        scales = tuple(block_down_scale)
        if all(isinstance(v, int) for v in scales):  # one (x, y, z) scale for every stage
            scales = (scales,) * depth
        stage_scales = tuple(_int_tuple("block_down_scale", s, 3) for s in scales)

        per_block = 4 * depth
        total = num_blocks * per_block + 2
        if drop_path_schedule == "linear":
            rates = torch.linspace(0.0, float(drop_path), total).tolist() if total > 1 else [float(drop_path)]
        else:
            rates = [float(drop_path)] * total
        self.drop_path_rates = tuple(rates)

        self.input_norm = nn.LayerNorm(dim)
        self.input_sfd = SpatialFeatureDescriptor(dim)
        self.input_sfd_norm = nn.LayerNorm(dim)
        self.blocks = nn.ModuleList(
            UniLIONBlock(dim, self.windows[i], self.group_sizes[i], depth, stage_scales, shifted, operator,
                         operator_kwargs, rates[i * per_block:(i + 1) * per_block], pos_norm)
            for i in range(num_blocks))
        self.downs = nn.ModuleList(VoxelMerging(dim, self.z_down_scale, sfd=True, generation_ratio=generation_ratio,
                                                generation_offsets=generation_offsets) for _ in range(num_blocks))
        self.out_layer = UniLIONLayer(dim, output_window, output_group_size, output_shifted, operator, operator_kwargs,
                                      rates[-2:])
        # Activation checkpointing per block (a switch; the owner, e.g. UniLIONBackbone, may flip it): a block's
        # activations are recomputed in the backward instead of kept (GBs per block at the paper grid).
        self.checkpoint_blocks = bool(checkpoint_blocks)

    @property
    def out_spatial_shape(self) -> tuple[int, int, int]:
        shape = self.sparse_shape
        for _ in range(self.num_blocks):
            shape = merged_shape(shape, self.z_down_scale)
        return shape

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | Any, **overrides: Any) -> UniLIONBackbone3D:
        """From constructor keyword arguments in a mapping or a dataclass (e.g. ``model.config``'s
        ``Backbone3DConfig``, or a YAML section; lists become tuples), plus ``overrides`` (e.g. ``sparse_shape``,
        ``dim``, which live outside that section).

        Also understood: ``mamba`` / ``operator_kwargs`` (operator keyword arguments), ``operator`` as a mapping
        ``{"name": ..., **operator_kwargs}``, ``voxel_generation`` ``{"enabled", "ratio", "offsets"}``.
        Unknown keys raise ``ValueError``.
        """
        if dataclasses.is_dataclass(config) and not isinstance(config, type):
            config = dataclasses.asdict(config)
        if not isinstance(config, Mapping):
            raise TypeError(f"config: expected a mapping or a dataclass, got {type(config).__name__}")
        cfg = {**dict(config), **overrides}
        op_kwargs = dict(cfg.pop("operator_kwargs", None) or {})
        op = cfg.get("operator")
        if isinstance(op, Mapping):
            op = dict(op)
            if "name" not in op:
                raise ValueError("operator: a mapping needs a 'name' key")
            cfg["operator"] = op.pop("name")
            op_kwargs = {**op, **op_kwargs}
        mamba = cfg.pop("mamba", None)
        if mamba and str(cfg.get("operator", "mamba")).lower() == "mamba":
            op_kwargs = {**dict(mamba), **op_kwargs}
        if op_kwargs:
            cfg["operator_kwargs"] = op_kwargs
        generation = cfg.pop("voxel_generation", None)
        if generation is not None:
            generation = dict(generation)
            unknown = sorted(set(generation) - {"enabled", "ratio", "offsets"})
            if unknown:
                raise ValueError(f"voxel_generation: unknown key(s) {unknown}")
            enabled = generation.get("enabled", True)
            cfg["generation_ratio"] = float(generation.get("ratio", 0.2)) if enabled else 0.0
            if "offsets" in generation:
                cfg["generation_offsets"] = generation["offsets"]
        accepted = set(inspect.signature(cls.__init__).parameters) - {"self"}
        unknown = sorted(set(cfg) - accepted)
        if unknown:
            raise ValueError(f"config: unknown key(s) {unknown}; expected some of {sorted(accepted)}")

        def freeze(v: Any) -> Any:
            return tuple(freeze(x) for x in v) if isinstance(v, (list, tuple)) else v

        return cls(**{k: freeze(v) for k, v in cfg.items()})

    def merge_inputs(self, voxels: SparseVoxels) -> SparseVoxels:
        """Sum the features of duplicate sites (concatenated LiDAR / camera / temporal voxels), sorted by key."""
        return merge(voxels, (1, 1, 1), "sum").voxels

    def forward_merged(self, voxels: SparseVoxels) -> SparseVoxels:
        """The backbone on voxels with unique sites (``merge_inputs``' output)."""
        x = voxels.replace(features=self.input_norm(voxels.features))
        x = self.input_sfd(x)
        x = x.replace(features=self.input_sfd_norm(x.features))
        for block, down in zip(self.blocks, self.downs):
            if self.checkpoint_blocks and torch.is_grad_enabled():
                # the merging after the block stays outside: its voxel generation picks voxels by their feature
                # values, which a recompute through CUDA atomics (the reference's index_add_) may change
                x = torch.utils.checkpoint.checkpoint(_checkpointed_block, block, x, x.features, use_reentrant=False)
            else:
                x = block(x)
            x = down(x).voxels
        return self.out_layer(x)

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        if tuple(voxels.spatial_shape) != self.sparse_shape:
            raise ValueError(f"voxels: expected spatial_shape {self.sparse_shape}, got {tuple(voxels.spatial_shape)}")
        if voxels.num_channels != self.dim:
            raise ValueError(f"voxels: expected {self.dim} channels, got {voxels.num_channels}")
        return self.forward_merged(self.merge_inputs(voxels))

    def extra_repr(self) -> str:
        return (f"sparse_shape={self.sparse_shape}, dim={self.dim}, num_blocks={self.num_blocks}, "
                f"out_spatial_shape={self.out_spatial_shape}")
