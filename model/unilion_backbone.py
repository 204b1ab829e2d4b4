"""``UniLIONBackbone``: the whole UniLION backbone from a config (SPEC 2, paper §3), one set of weights for the
four input sets L, LT, LC, LCT chosen at call time.

    points -> LiDAR encoder ----------------------------\\
    images (+ LiDAR depth) -> camera encoder ------------+-> concat + merge (sum) -> UniLION 3D backbone
    memory bank -> ego-motion alignment -> Linear ------/      |                   -> height compression
                                                  store (detached) <-/              -> BEV backbone -> (B, C, H, W)

A modality that is switched off contributes no voxels; nothing else changes (paper Table "One model for all").
The temporal memory is read and written only when the input set has T.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn

from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.model.bev_backbone import BEVBackbone
from unilion.model.camera_encoder import CameraEncoder, CameraEncoding
from unilion.model.config import ModelConfig, load_config
from unilion.model.fusion import FusedVoxels, fuse_voxels
from unilion.model.height_compression import HeightCompression
from unilion.model.lidar_encoder import LidarEncoder
from unilion.model.temporal_memory import TemporalMemory, TemporalVoxels
from unilion.model.unilion_backbone3d import UniLIONBackbone3D

if TYPE_CHECKING:  # the model only reads a Batch's fields; no import of the data package at run time
    from unilion.data.collate import Batch

INPUT_SETS = ("L", "LT", "LC", "LCT")


def normalize_inputs(inputs: str) -> str:
    """Canonical input-set name ("L", "LT", "LC" or "LCT") of ``inputs`` (letters in any order, any case)."""
    letters = set(str(inputs).upper())
    name = "".join(c for c in "LCT" if c in letters)
    if letters - set("LCT") or name not in INPUT_SETS or len(letters) != len(str(inputs)):
        raise ValueError(f"inputs: expected one of {', '.join(INPUT_SETS)}, got {inputs!r}")
    return name


@dataclass(eq=False)
class BackboneOutput:
    """Output of ``UniLIONBackbone.forward``.

    bev: float (B, bev.out_channels, H, W), the shared BEV feature ((B, 384, 180, 180) at the paper config).
    voxels: the 3D backbone's output, SparseVoxels [M, dim] on (Z_out, Y, X).
    inputs: the input set used. counts: input voxels per modality ("lidar", "camera", "temporal", 0 when off) and
    after the merge ("merged"). temporal_used: bool (B,), the slot had a valid previous frame (all False
    without T). depth_loss: the camera encoder's weighted depth loss (a scalar) with C, else None.
    """

    bev: torch.Tensor
    voxels: SparseVoxels
    inputs: str
    counts: dict[str, int]
    temporal_used: torch.Tensor
    depth_loss: torch.Tensor | None = None
    camera: CameraEncoding | None = field(default=None, repr=False)


class UniLIONBackbone(nn.Module):
    """LiDAR encoder, camera encoder (if ``config.camera.enabled``), temporal memory (if
    ``config.temporal.enabled``), UniLION 3D backbone, height compression and BEV backbone.

    ``forward(batch, inputs)`` takes a ``unilion.data.collate.Batch`` (on the model's device) and an input set;
    ``inputs`` None uses every branch the config builds. Call ``reset_memory()`` between unrelated streams
    (slots also reset by themselves on a new scene, a gap > ``temporal.max_gap`` or a sequence start).
    """

    def __init__(self, config: ModelConfig, checkpoint_blocks: bool | None = None) -> None:
        super().__init__()
        self.config = config
        self.lidar = LidarEncoder.from_config(config)
        self.camera = CameraEncoder.from_config(config) if config.camera.enabled else None
        self.temporal = TemporalMemory.from_config(config) if config.temporal.enabled else None
        self.backbone3d = UniLIONBackbone3D.from_config(config.backbone3d, sparse_shape=config.grid.spatial_shape,
                                                        dim=config.dim)
        self.height_compression = HeightCompression(config.dim, config.output_z)
        self.bev = BEVBackbone.from_config(config)
        self.out_channels = self.bev.out_channels
        if checkpoint_blocks is not None:  # None: as the config's backbone3d.checkpoint_blocks
            self.checkpoint_blocks = checkpoint_blocks

    @property
    def checkpoint_blocks(self) -> bool:
        """Recompute each 3D-backbone block's activations in the backward instead of keeping them (training memory
        at the paper grid: about 2.4 GB per block for 3e4 voxels in float32 without it). The recompute runs the
        blocks' BatchNorms (position embedding) a second time, so their running statistics update twice a step."""
        return self.backbone3d.checkpoint_blocks

    @checkpoint_blocks.setter
    def checkpoint_blocks(self, value: bool) -> None:
        self.backbone3d.checkpoint_blocks = bool(value)

    @classmethod
    def from_config(cls, config: ModelConfig | str | Path, overrides: dict | None = None,
                    checkpoint_blocks: bool | None = None) -> UniLIONBackbone:
        """From a ``ModelConfig`` or a config name / YAML path (``load_config``, with ``overrides``);
        ``checkpoint_blocks`` None keeps the config's ``backbone3d.checkpoint_blocks``."""
        if not isinstance(config, ModelConfig):
            config = load_config(config, overrides)
        elif overrides:
            raise ValueError("overrides: only with a config name or path")
        return cls(config, checkpoint_blocks)

    @property
    def default_inputs(self) -> str:
        """Every branch the config builds: "L" + "C" (camera) + "T" (temporal)."""
        return "L" + ("C" if self.camera is not None else "") + ("T" if self.temporal is not None else "")

    @property
    def bev_shape(self) -> tuple[int, int]:
        return self.config.bev_shape

    def reset_memory(self) -> None:
        """Empty the temporal memory of every batch slot (no-op without one)."""
        if self.temporal is not None:
            self.temporal.reset()

    # ------------------------------------------------------------------------------------------ steps
    def check_inputs(self, inputs: str | None) -> str:
        """Canonical input set; raises if it needs a branch the config did not build."""
        name = self.default_inputs if inputs is None else normalize_inputs(inputs)
        if "C" in name and self.camera is None:
            raise ValueError(f"inputs {name!r}: the config has camera.enabled = false")
        if "T" in name and self.temporal is None:
            raise ValueError(f"inputs {name!r}: the config has temporal.enabled = false")
        return name

    def encode_lidar(self, batch: Batch) -> SparseVoxels:
        """LiDAR voxels [Nl, dim] of ``batch.points`` (float32 [P, 6]: batch index, x, y, z, intensity, dt)."""
        points = batch.points
        return self.lidar(points[:, 1:], points[:, 0].long(), batch.batch_size).voxels

    def encode_camera(self, batch: Batch) -> CameraEncoding:
        """Camera voxels [Nc, dim] (+ depth softmax and LiDAR depth maps) of ``batch.images``."""
        if self.camera is None:
            raise ValueError("encode_camera: the config has no camera branch")
        if batch.images is None:
            raise ValueError("batch.images: None, but the input set has C")
        points = batch.points
        return self.camera(batch.images, batch.cam2lidar, batch.cam_intrinsics, batch.img_aug_rot,
                           batch.img_aug_trans, batch.bda, points[:, 1:4], points[:, 0].long())

    def fetch_temporal(self, batch: Batch, dtype: torch.dtype = torch.float32) -> TemporalVoxels:
        """Aligned previous-frame voxels of every batch slot (the memory must exist). A slot resets on a new
        scene, a gap > max_gap, or the first frame of a sampler sequence (``sequence >= 0`` and
        ``sequence_start``)."""
        starts = batch.sequence_start & (batch.sequence >= 0)
        return self.temporal.fetch(batch.scene_ids, batch.timestamp, batch.lidar2global, starts,
                                   device=batch.points.device, dtype=dtype)

    def fuse(self, lidar: SparseVoxels, camera: SparseVoxels | None, temporal: SparseVoxels | None) -> FusedVoxels:
        """Concatenate and merge (sum) the modalities: the 3D backbone's input merge, done once here."""
        return fuse_voxels({"lidar": lidar, "camera": camera, "temporal": temporal})

    def bev_feature(self, voxels: SparseVoxels) -> torch.Tensor:
        """3D backbone output -> height compression -> BEV backbone: float (B, out_channels, H, W)."""
        return self.bev(self.height_compression(voxels))

    # ---------------------------------------------------------------------------------------- forward
    def forward(self, batch: Batch, inputs: str | None = None, depth_loss: bool = True) -> BackboneOutput:
        """The shared BEV feature of ``batch`` with the input set ``inputs`` ("L", "LT", "LC", "LCT"; None:
        every branch built). ``depth_loss``: also compute the camera depth loss (with C)."""
        name = self.check_inputs(inputs)
        lidar = self.encode_lidar(batch)
        camera = self.encode_camera(batch) if "C" in name else None
        temporal = self.fetch_temporal(batch, lidar.features.dtype) if "T" in name else None
        fused = self.fuse(lidar, camera.voxels if camera is not None else None,
                          temporal.voxels if temporal is not None else None)
        if temporal is not None:
            self.temporal.store(fused.voxels, batch.scene_ids, batch.timestamp, batch.lidar2global)
        voxels = self.backbone3d.forward_merged(fused.voxels)
        bev = self.bev_feature(voxels)
        loss = None
        if camera is not None and depth_loss and self.camera.depth_loss_weight > 0:
            loss = self.camera.depth_loss(camera)
        used = temporal.used if temporal is not None else torch.zeros(batch.batch_size, dtype=torch.bool,
                                                                       device=bev.device)
        return BackboneOutput(bev, voxels, name, fused.counts, used, loss, camera)

    def extra_repr(self) -> str:
        return (f"config={self.config.name!r}, inputs={self.default_inputs!r}, grid={self.config.grid.spatial_shape}, "
                f"bev=({self.out_channels}, {self.bev_shape[0]}, {self.bev_shape[1]})")
