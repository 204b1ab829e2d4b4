"""Temporal memory bank (SPEC 4.7, paper §3 "Temporal Feature Learning"): the previous frame's voxels of each
batch slot, aligned into the current frame by ego motion, as extra input voxels of the 3D backbone.

Per batch slot the bank keeps the voxels of that slot's last frame, stored *after* the frame's input merge (so
they are the multi-modal voxels that frame's backbone saw, its own temporal voxels included — a streaming
memory): the voxel centres in the global frame (float64, metres) and the features (detached). At the next
frame of the same scene, no more than ``max_gap`` seconds later, the centres go into the current (augmented)
LiDAR frame, are voxelized on the current grid (points out of range dropped), and their features pass through a
Linear: these are the temporal voxels, concatenated with the current LiDAR / camera voxels and merged (sum of
duplicates, ``unilion.model.fusion``). A new scene, a gap > ``max_gap`` (or a step back in time), a repeated
timestamp or the start of a sampler sequence resets the slot.

Frames: ``Batch.lidar2global`` maps the *augmented* LiDAR frame to global (``data.augment``: ``lidar2global @
inv(bda)``), so no separate ``bda`` step is needed: world = lidar2global_prev @ p_prev, p_cur =
inv(lidar2global_cur) @ world. Frames of one training sequence share one augmentation draw.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.voxelize import check_grid, voxelize

US_PER_S = 1_000_000


@dataclass
class MemorySlot:
    """One batch slot's stored frame: scene id, timestamp (µs), voxel centres float64 [N, 3] (x, y, z) in the
    global frame, features [N, C] (detached)."""

    scene_id: str
    timestamp: int
    world_xyz: torch.Tensor
    features: torch.Tensor


class TemporalVoxels(NamedTuple):
    """Output of ``TemporalMemory.fetch``."""

    voxels: SparseVoxels  # [N, C] on the current grid; coords may repeat (merge them with the current voxels)
    used: torch.Tensor  # bool (B,): the slot had a valid previous frame


class TemporalMemory(nn.Module):
    """Memory bank over batch slots + the Linear that maps stored features to temporal voxel features.

    ``point_range`` (x0, y0, z0, x1, y1, z1) and ``voxel_size`` define the grid (the LiDAR encoder's); ``dim``
    the feature width; ``max_gap`` seconds between consecutive frames of a slot.
    """

    def __init__(self, point_range: Sequence[float], voxel_size: Sequence[float], dim: int,
                 max_gap: float = 2.0, bias: bool = False) -> None:
        super().__init__()
        self.point_range, self.voxel_size, self.spatial_shape = check_grid(point_range, voxel_size)
        if max_gap <= 0:
            raise ValueError(f"max_gap: expected seconds > 0, got {max_gap}")
        self.dim, self.max_gap = int(dim), float(max_gap)
        self.proj = nn.Linear(dim, dim, bias=bias)
        self.slots: list[MemorySlot | None] = []

    @classmethod
    def from_config(cls, config) -> TemporalMemory:  # config: unilion.model.config.ModelConfig
        """From a ``ModelConfig`` (``grid``, ``dim``, ``temporal.max_gap``)."""
        return cls(config.grid.point_range, config.grid.voxel_size, config.dim, config.temporal.max_gap)

    # ------------------------------------------------------------------------------------------- state
    def reset(self, slot: int | None = None) -> None:
        """Forget every slot (``slot`` None) or one slot."""
        if slot is None:
            self.slots = []
        elif slot < len(self.slots):
            self.slots[slot] = None

    def slot(self, index: int) -> MemorySlot | None:
        """The stored frame of batch slot ``index`` (None: empty)."""
        return self.slots[index] if index < len(self.slots) else None

    def is_valid(self, index: int, scene_id: str, timestamp: int, sequence_start: bool = False) -> bool:
        """Whether slot ``index`` holds the previous frame of (``scene_id``, ``timestamp`` µs): same scene,
        0 < gap <= max_gap, and not the first frame of a sampler sequence."""
        prev = self.slot(index)
        if prev is None or sequence_start or prev.scene_id != scene_id:
            return False
        gap = (int(timestamp) - prev.timestamp) / US_PER_S
        return 0.0 < gap <= self.max_gap

    # ----------------------------------------------------------------------------------------- fetch
    def fetch(self, scene_ids: Sequence[str], timestamps: torch.Tensor, lidar2global: torch.Tensor,
              sequence_start: torch.Tensor | None = None, *, device: torch.device | str | None = None,
              dtype: torch.dtype = torch.float32) -> TemporalVoxels:
        """Temporal voxels of the current batch.

        scene_ids: B strings; timestamps: int64 (B,) µs; lidar2global: float64 (B, 4, 4) current augmented LiDAR
        frame -> global; sequence_start: bool (B,) or None (True resets the slot, e.g. ``Batch.sequence_start``
        where ``Batch.sequence >= 0``). Slots that are not valid successors are reset. Returns features
        ``proj(stored)`` [N, dim] (``dtype``, gradients reach only ``proj``) and int32 coords on the grid.
        """
        batch = len(scene_ids)
        device = torch.device(device) if device is not None else lidar2global.device
        starts = [False] * batch if sequence_start is None else [bool(s) for s in sequence_start.tolist()]
        times = [int(t) for t in timestamps.tolist()]
        xyz_parts, feat_parts, batch_parts = [], [], []
        used = torch.zeros(batch, dtype=torch.bool)
        for b in range(batch):
            if not self.is_valid(b, scene_ids[b], times[b], starts[b]):
                self.reset(b)
                continue
            prev = self.slots[b]
            used[b] = True
            global2lidar = torch.linalg.inv(lidar2global[b].to(device=device, dtype=torch.float64))
            world = prev.world_xyz.to(device)
            xyz_parts.append(world @ global2lidar[:3, :3].T + global2lidar[:3, 3])
            feat_parts.append(prev.features.to(device))
            batch_parts.append(torch.full((world.shape[0],), b, dtype=torch.int32, device=device))
        if xyz_parts:
            xyz, stored = torch.cat(xyz_parts), torch.cat(feat_parts).to(dtype)
            batch_idx = torch.cat(batch_parts)
        else:
            xyz = torch.zeros((0, 3), dtype=torch.float64, device=device)
            stored = torch.zeros((0, self.dim), dtype=dtype, device=device)
            batch_idx = torch.zeros((0,), dtype=torch.int32, device=device)
        # Re-voxelize with the op the LiDAR encoder uses (same half-open range and flooring) on float32 local
        # coordinates, as the LiDAR points are; duplicates stay separate rows here and are summed by the input
        # merge with everything else.
        vox = voxelize(xyz.to(torch.float32), batch_idx, self.point_range, self.voxel_size)
        keep = vox.point2voxel >= 0
        coords = vox.coords[vox.point2voxel[keep]]
        # The Linear runs even on zero rows, so proj always joins the graph (zero gradient, never None).
        features = self.proj(stored[keep])
        voxels = SparseVoxels(features, coords, self.spatial_shape, max(batch, 1), validate=False)
        return TemporalVoxels(voxels, used.to(device))

    # ----------------------------------------------------------------------------------------- store
    def voxel_centres(self, coords: torch.Tensor) -> torch.Tensor:
        """float64 [N, 3] (x, y, z) centres in metres of int coords [N, 4] (b, z, y, x) on this grid."""
        low = torch.tensor(self.point_range[:3], dtype=torch.float64, device=coords.device)
        size = torch.tensor(self.voxel_size, dtype=torch.float64, device=coords.device)
        return (coords[:, [3, 2, 1]].to(torch.float64) + 0.5) * size + low

    @torch.no_grad()
    def store(self, voxels: SparseVoxels, scene_ids: Sequence[str], timestamps: torch.Tensor,
              lidar2global: torch.Tensor) -> None:
        """Remember ``voxels`` (this frame's merged input, coords on this grid) for every batch slot, replacing
        what the slot held. Features are detached; centres go to the global frame through ``lidar2global``
        float64 (B, 4, 4)."""
        if tuple(voxels.spatial_shape) != self.spatial_shape:
            raise ValueError(f"voxels: expected spatial_shape {self.spatial_shape}, got {voxels.spatial_shape}")
        batch = len(scene_ids)
        while len(self.slots) < batch:
            self.slots.append(None)
        times = [int(t) for t in timestamps.tolist()]
        centres = self.voxel_centres(voxels.coords)
        features = voxels.features.detach()
        sample = voxels.coords[:, 0].long()
        for b in range(batch):
            mask = sample == b
            pose = lidar2global[b].to(device=centres.device, dtype=torch.float64)
            world = centres[mask] @ pose[:3, :3].T + pose[:3, 3]
            self.slots[b] = MemorySlot(scene_ids[b], times[b], world, features[mask])

    def extra_repr(self) -> str:
        return f"dim={self.dim}, spatial_shape={self.spatial_shape}, max_gap={self.max_gap}"
