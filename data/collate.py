"""Collate ``DatasetItem``s (or ``AugmentedSample``s) into the tensors the model takes.

Frames and conventions of every field are documented on :class:`Batch`. Geometry matrices are float64
(``lidar2global`` holds translations of kilometres); the camera op takes them as they are.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .augment import AugmentedSample
from .classes import MAP_CLASSES, OCC_FREE
from .dataset import DatasetItem
from .grids import MAP_GRID, OCC_GRID

IMAGENET_MEAN = (123.675, 116.28, 103.53)
IMAGENET_STD = (58.395, 57.12, 57.375)
"""RGB normalisation on the 0–255 scale (mmdet3d / torchvision ImageNet values)."""


@dataclass(eq=False)
class Batch:
    """A batch of B frames. Ragged objects are padded to M = the batch's largest object count.

    points: float32 [ΣP, 6] (batch index, x, y, z, intensity, Δt), augmented LiDAR frame, samples in order.
    images: float32 (B, 6, 3, H, W) normalised RGB, or None when the frames carry no images.
    cam_intrinsics: float64 (B, 6, 3, 3) K of the original images.
    cam2lidar: float64 (B, 6, 4, 4) camera → UN-augmented key-frame LiDAR frame: the ``cam2ego`` argument of
        ``camera_lift`` (which applies ``bda``). For ``project_points_to_cameras`` on augmented points use
        ``bda @ cam2lidar``.
    img_aug_rot: float64 (B, 6, 3, 3), img_aug_trans: float64 (B, 6, 3): original pixel → augmented pixel.
    bda: float64 (B, 4, 4) LiDAR frame → augmented LiDAR frame.
    lidar2global: float64 (B, 4, 4) augmented LiDAR frame → global (for the temporal memory's alignment).
    lidar2ego: float64 (B, 4, 4) (un-augmented) LiDAR → ego.
    boxes: float32 (B, M, 9) schema convention, augmented frame, zero padding; labels: int64 (B, M), −1
        padding; box_mask: bool (B, M); instance_ids: int64 (B, M), −1 padding; num_lidar_points: int64 (B, M).
    agent_future: float32 (B, M, 6, 2) displacements; agent_future_mask: bool (B, M, 6).
    ego_future: float32 (B, 6, 2); ego_future_mask: bool (B, 6); command: int64 (B,).
    map_masks: bool (B, 6, 200, 200) [class, y, x] (False where missing); map_valid: bool (B,).
    occupancy: uint8 (B, 200, 200, 16) [x, y, z], ego frame (free where missing); occupancy_camera_mask: bool
        (B, 200, 200, 16); occupancy_valid: bool (B,).
    scene_ids, sample_tokens: list[str]; frame_index, timestamp (µs): int64 (B,); indices: int64 (B,)
        dataset indices; sequence: int64 (B,) (−1: none); sequence_start: bool (B,) (reset the slot's memory).
    """

    points: torch.Tensor
    images: torch.Tensor | None
    cam_intrinsics: torch.Tensor
    cam2lidar: torch.Tensor
    img_aug_rot: torch.Tensor
    img_aug_trans: torch.Tensor
    bda: torch.Tensor
    lidar2global: torch.Tensor
    lidar2ego: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    box_mask: torch.Tensor
    instance_ids: torch.Tensor
    num_lidar_points: torch.Tensor
    agent_future: torch.Tensor
    agent_future_mask: torch.Tensor
    ego_future: torch.Tensor
    ego_future_mask: torch.Tensor
    command: torch.Tensor
    map_masks: torch.Tensor
    map_valid: torch.Tensor
    occupancy: torch.Tensor
    occupancy_camera_mask: torch.Tensor
    occupancy_valid: torch.Tensor
    scene_ids: list[str]
    sample_tokens: list[str]
    frame_index: torch.Tensor
    timestamp: torch.Tensor
    indices: torch.Tensor
    sequence: torch.Tensor
    sequence_start: torch.Tensor

    @property
    def batch_size(self) -> int:
        return len(self.scene_ids)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """A copy with every tensor on ``device``."""
        moved = {f.name: (v.to(device, non_blocking=non_blocking) if isinstance(v, torch.Tensor) else v)
                 for f in dataclasses.fields(self) for v in [getattr(self, f.name)]}
        return Batch(**moved)

    def pin_memory(self) -> Batch:
        """Pinned copy (DataLoader ``pin_memory=True`` calls this)."""
        return Batch(**{f.name: (v.pin_memory() if isinstance(v, torch.Tensor) else v)
                        for f in dataclasses.fields(self) for v in [getattr(self, f.name)]})


def _pad(arrays: Sequence[np.ndarray], fill, dtype) -> tuple[torch.Tensor, int]:
    m = max((len(a) for a in arrays), default=0)
    out = np.full((len(arrays), m, *arrays[0].shape[1:]), fill, dtype=dtype)
    for b, a in enumerate(arrays):
        out[b, :len(a)] = a
    return torch.from_numpy(out), m


def collate(items: Sequence[DatasetItem | AugmentedSample], image_mean: Sequence[float] = IMAGENET_MEAN,
            image_std: Sequence[float] = IMAGENET_STD) -> Batch:
    """Stack a list of frames into a :class:`Batch` (the DataLoader ``collate_fn``)."""
    if not items:
        raise ValueError("collate: empty batch")
    wrapped = [it if isinstance(it, DatasetItem) else DatasetItem(it, -1) for it in items]
    frames = [w.frame for w in wrapped]
    samples = [f.sample for f in frames]
    b = len(samples)

    points = [np.concatenate([np.full((len(s.points), 1), i, np.float32), s.points], axis=1)
              for i, s in enumerate(samples)]
    sizes = {s.images.shape for s in samples}
    if len(sizes) > 1:
        raise ValueError(f"collate: frames have different image sizes {sorted(sizes)}")
    images = None
    if min(samples[0].images.shape[1:3]) > 0:
        x = torch.from_numpy(np.stack([s.images for s in samples])).permute(0, 1, 4, 2, 3).float()
        mean = torch.tensor(image_mean, dtype=torch.float32).view(1, 1, 3, 1, 1)
        std = torch.tensor(image_std, dtype=torch.float32).view(1, 1, 3, 1, 1)
        images = (x - mean) / std

    boxes, m = _pad([s.boxes for s in samples], 0.0, np.float32)
    labels, _ = _pad([s.labels for s in samples], -1, np.int64)
    ids, _ = _pad([s.instance_ids for s in samples], -1, np.int64)
    npts, _ = _pad([s.num_lidar_points for s in samples], 0, np.int64)
    future, _ = _pad([s.agent_future for s in samples], 0.0, np.float32)
    future_mask, _ = _pad([s.agent_future_mask for s in samples], False, np.bool_)
    box_mask = torch.zeros((b, m), dtype=torch.bool)
    for i, s in enumerate(samples):
        box_mask[i, :len(s.boxes)] = True

    map_masks = np.zeros((b, len(MAP_CLASSES), *MAP_GRID.shape[::-1]), dtype=np.bool_)
    occupancy = np.full((b, *OCC_GRID.shape), OCC_FREE, dtype=np.uint8)
    camera_mask = np.zeros((b, *OCC_GRID.shape), dtype=np.bool_)
    for i, s in enumerate(samples):
        if s.map_masks is not None:
            map_masks[i] = s.map_masks
        if s.occupancy is not None:
            occupancy[i] = s.occupancy
            camera_mask[i] = s.occupancy_camera_mask

    def f64(values) -> torch.Tensor:
        return torch.from_numpy(np.stack(values).astype(np.float64))

    return Batch(
        points=torch.from_numpy(np.concatenate(points, axis=0)),
        images=images,
        cam_intrinsics=f64([s.cam_intrinsics for s in samples]),
        cam2lidar=f64([f.cam2lidar() for f in frames]),
        img_aug_rot=f64([f.img_aug_rot for f in frames]),
        img_aug_trans=f64([f.img_aug_trans for f in frames]),
        bda=f64([f.bda for f in frames]),
        lidar2global=f64([f.lidar2global for f in frames]),
        lidar2ego=f64([s.lidar2ego for s in samples]),
        boxes=boxes, labels=labels, box_mask=box_mask, instance_ids=ids, num_lidar_points=npts,
        agent_future=future, agent_future_mask=future_mask,
        ego_future=torch.from_numpy(np.stack([s.ego_future for s in samples])),
        ego_future_mask=torch.from_numpy(np.stack([s.ego_future_mask for s in samples])),
        command=torch.tensor([s.command for s in samples], dtype=torch.int64),
        map_masks=torch.from_numpy(map_masks),
        map_valid=torch.tensor([s.map_masks is not None for s in samples]),
        occupancy=torch.from_numpy(occupancy), occupancy_camera_mask=torch.from_numpy(camera_mask),
        occupancy_valid=torch.tensor([s.occupancy is not None for s in samples]),
        scene_ids=[s.scene_id for s in samples], sample_tokens=[s.sample_token for s in samples],
        frame_index=torch.tensor([s.frame_index for s in samples], dtype=torch.int64),
        timestamp=torch.tensor([s.timestamp for s in samples], dtype=torch.int64),
        indices=torch.tensor([w.index for w in wrapped], dtype=torch.int64),
        sequence=torch.tensor([w.sequence for w in wrapped], dtype=torch.int64),
        sequence_start=torch.tensor([w.sequence_start for w in wrapped], dtype=torch.bool),
    )
