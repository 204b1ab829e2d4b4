"""Global (BEV) augmentation: rotation about z, uniform scaling, translation and x / y flips of the whole
key frame, as one 4×4 matrix ``bda`` (LiDAR frame → augmented LiDAR frame) applied consistently to every
geometric field of a ``Sample``.

``bda = F @ T(t) @ S(s) @ R(θ)``: rotate by θ counter-clockwise about +z, scale by s, translate by t, then
flip (``flip_x``: x → −x, ``flip_y``: y → −y) — BEVFusion's ``lidar_aug_matrix`` (GlobalRotScaleTrans, then
RandomFlip3D). The camera lift receives the same matrix as ``bev_aug`` together with the UN-augmented
camera → LiDAR poses, so lifted camera voxels land where the augmented points are.

Fields, with A = bda[:3, :3] and t = bda[:3, 3]:

- points xyz → A·p + t; boxes: centre → A·c + t, sizes × s, yaw → heading of A·(cos, sin, 0), velocity →
  A[:2, :2]·v (mmdet3d scales velocities with the boxes);
- agent and ego futures are displacements from "now", so they get A[:2, :2] only (no translation): the ego
  stays at the origin of its plan;
- the driving command swaps left ↔ right under a mirror (det A < 0): the mirrored scene turns the other way;
- map masks (``MAP_GRID``, LiDAR frame) and occupancy (``OCC_GRID``, ego frame) are resampled by nearest
  cell: a target cell takes the value at the inverse-mapped cell centre (outside → empty / free, camera
  mask False). The ego frame moves rigidly with the LiDAR: occupancy uses ``lidar2ego @ bda @ ego2lidar``.
- calibration (lidar2ego, ego2global, camera poses) is left unchanged: it describes the real sensors; the
  augmented frame is reached through ``bda`` (augmented LiDAR → global = ``lidar2global @ inv(bda)``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .boxes import wrap_angle
from .classes import COMMAND_LEFT, COMMAND_RIGHT, OCC_FREE
from .grids import MAP_GRID, OCC_GRID, Grid
from .schema import Sample


@dataclass(frozen=True)
class BevAugParams:
    """One draw of the global augmentation: rotation (rad, CCW about +z), scale, translation (m) and flips."""

    rotation: float = 0.0
    scale: float = 1.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    flip_x: bool = False
    flip_y: bool = False

    def matrix(self) -> np.ndarray:
        """float64 [4, 4] ``bda`` = F @ T @ S @ R (LiDAR frame → augmented LiDAR frame)."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        m = np.eye(4)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:3, :3] *= self.scale
        m[:3, 3] = self.translation
        flip = np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0, 1.0, 1.0])
        return flip @ m


@dataclass(frozen=True)
class BevAugConfig:
    """Ranges of the global augmentation (BEVFusion's nuScenes values by default).

    rotation_range: uniform θ in radians; scale_range: uniform s; translation_std: normal t per axis (m);
    flip_x_prob / flip_y_prob: probability of each mirror.
    """

    rotation_range: tuple[float, float] = (-math.pi / 4, math.pi / 4)
    scale_range: tuple[float, float] = (0.9, 1.1)
    translation_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    flip_x_prob: float = 0.5
    flip_y_prob: float = 0.5

    def draw(self, rng: np.random.Generator) -> BevAugParams:
        """One random ``BevAugParams`` (always five draws, so streams stay aligned across configs)."""
        rotation = rng.uniform(*self.rotation_range)
        scale = rng.uniform(*self.scale_range)
        translation = rng.normal(0.0, 1.0, 3) * np.asarray(self.translation_std, dtype=np.float64)
        flips = rng.uniform(size=2)
        return BevAugParams(float(rotation), float(scale), tuple(float(v) for v in translation),
                            bool(flips[0] < self.flip_x_prob), bool(flips[1] < self.flip_y_prob))

    @staticmethod
    def none() -> BevAugConfig:
        """A config that always draws the identity."""
        return BevAugConfig((0.0, 0.0), (1.0, 1.0), (0.0, 0.0, 0.0), 0.0, 0.0)


def transform_points(points: np.ndarray, bda: np.ndarray) -> np.ndarray:
    """Copy of ``points`` [P, ≥3] (float32) with xyz mapped by ``bda``; other columns unchanged."""
    out = np.array(points, copy=True)
    out[:, :3] = (points[:, :3].astype(np.float64) @ bda[:3, :3].T + bda[:3, 3]).astype(points.dtype)
    return out


def transform_boxes_affine(boxes: np.ndarray, bda: np.ndarray) -> np.ndarray:
    """Boxes [M, 9] (schema convention) under a rotation / uniform scale / mirror / translation ``bda``.

    Unlike :func:`unilion.data.boxes.transform_boxes`, mirrors and scaling are handled: sizes scale by the
    (uniform) scale, the heading follows A·(cos, sin), velocities get A[:2, :2]. float32 [M, 9].
    """
    a = bda[:3, :3]
    scale = abs(np.linalg.det(a)) ** (1.0 / 3.0)
    b = np.asarray(boxes, dtype=np.float64)
    out = b.copy()
    out[:, :3] = b[:, :3] @ a.T + bda[:3, 3]
    out[:, 3:6] = b[:, 3:6] * scale
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6])], axis=1) @ a[:2, :2].T
    out[:, 6] = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    out[:, 7:9] = b[:, 7:9] @ a[:2, :2].T
    return out.astype(np.float32)


def resample_grid(values: Sequence[np.ndarray], grid: Grid, target2source: np.ndarray,
                  fills: Sequence[object]) -> list[np.ndarray]:
    """Nearest-cell resampling of dense grids through one point map.

    values: arrays of shape ``grid.shape`` (axes in the grid's axis order), all resampled alike.
    target2source: float64 [d+1, d+1] homogeneous map from target cell centres to source positions (metres).
    Returns arrays like ``values``: each target cell takes the value of the source cell containing its
    mapped centre, ``fills[i]`` where that lies outside the grid.
    """
    d = len(grid.shape)
    for v in values:
        if v.shape != grid.shape:
            raise ValueError(f"resample_grid: expected values of shape {grid.shape}, got {v.shape}")
    m = np.asarray(target2source, dtype=np.float64)
    # source cell index along axis r, by broadcasting the separable terms over the target grid axes
    # (no [N, d] matrix of cell centres: ~10x faster on the 640k-voxel occupancy grid)
    centers = [grid.centers(i).reshape([-1 if j == i else 1 for j in range(d)]) for i in range(d)]
    flat = np.zeros(grid.shape, dtype=np.int64)
    inside = np.ones(grid.shape, dtype=bool)
    for r in range(d):
        pos = sum((m[r, i] / grid.step[r]) * centers[i] for i in range(d)) + (m[r, d] - grid.low[r]) / grid.step[r]
        idx = np.floor(pos).astype(np.int64)
        inside &= (idx >= 0) & (idx < grid.shape[r])
        flat = flat * grid.shape[r] + idx
    flat = flat[inside]
    out = []
    for v, fill in zip(values, fills):
        o = np.full(grid.shape, fill, dtype=v.dtype)
        o[inside] = v.reshape(-1)[flat]
        out.append(o)
    return out


def augment_map_masks(masks: np.ndarray, bda: np.ndarray) -> np.ndarray:
    """Map masks bool [C, Y, X] on ``MAP_GRID`` (LiDAR frame) resampled into the augmented frame."""
    inv = np.linalg.inv(bda)
    t2s = np.eye(3)
    t2s[:2, :2] = inv[:2, :2]
    t2s[:2, 2] = inv[:2, 3]
    # resample_grid works in the grid's (x, y) axis order; masks are [C, Y, X]
    return np.stack([m.T for m in resample_grid([m.T for m in masks], MAP_GRID, t2s, [False] * len(masks))])


def occupancy_transform(lidar2ego: np.ndarray, bda: np.ndarray) -> np.ndarray:
    """float64 [4, 4] ego → augmented ego (the ego frame rigidly attached to the augmented LiDAR)."""
    return lidar2ego @ bda @ np.linalg.inv(lidar2ego)


def augment_occupancy(occupancy: np.ndarray, camera_mask: np.ndarray, lidar2ego: np.ndarray,
                      bda: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy uint8 [X, Y, Z] and camera mask bool [X, Y, Z] on ``OCC_GRID`` (ego frame), resampled."""
    t2s = np.linalg.inv(occupancy_transform(lidar2ego, bda))
    occ, mask = resample_grid([occupancy, camera_mask], OCC_GRID, t2s, [np.uint8(OCC_FREE), False])
    return occ, mask


def augment_sample_bev(sample: Sample, bda: np.ndarray) -> Sample:
    """A new ``Sample`` with every geometric field moved by ``bda`` (see the module docstring)."""
    bda = np.asarray(bda, dtype=np.float64)
    a2 = bda[:2, :2]
    command = sample.command
    if np.linalg.det(a2) < 0 and command in (COMMAND_LEFT, COMMAND_RIGHT):
        command = COMMAND_LEFT if command == COMMAND_RIGHT else COMMAND_RIGHT
    map_masks = None if sample.map_masks is None else augment_map_masks(sample.map_masks, bda)
    occupancy, camera_mask = sample.occupancy, sample.occupancy_camera_mask
    if occupancy is not None:
        occupancy, camera_mask = augment_occupancy(occupancy, camera_mask, sample.lidar2ego, bda)
    return dataclasses.replace(
        sample,
        points=transform_points(sample.points, bda),
        boxes=transform_boxes_affine(sample.boxes, bda),
        agent_future=(sample.agent_future.astype(np.float64) @ a2.T).astype(np.float32),
        ego_future=(sample.ego_future.astype(np.float64) @ a2.T).astype(np.float32),
        map_masks=map_masks, occupancy=occupancy, occupancy_camera_mask=camera_mask, command=command)
