"""A synthetic, self-consistent schema ``Sample`` for the augmentation and batching tests (no data source).

Geometry is nuScenes-like (LiDAR yawed -90° on the roof, six cameras around), objects are well separated
boxes with points inside them, the map has rectangular blocks and the occupancy a few boxes of classes.
"""

from __future__ import annotations

import math

import numpy as np

from unilion.data.classes import CAMERA_NAMES, OCC_FREE
from unilion.data.command import driving_command
from unilion.data.grids import MAP_GRID, OCC_GRID
from unilion.data.schema import FUTURE_STEPS, Sample

IMAGE_H, IMAGE_W = 36, 64
FOCAL = 40.0

# Map blocks per class in the LiDAR frame (x0, y0, x1, y1), asymmetric so flips and transposes show.
MAP_RECTS = {0: (-6.0, -30.0, 6.0, 40.0), 1: (-6.0, 10.0, 6.0, 14.0), 2: (8.0, -20.0, 12.0, 30.0),
             3: (0.0, 8.0, 6.0, 9.5), 4: (-35.0, 15.0, -15.0, 35.0), 5: (-0.25, -30.0, 0.25, 40.0)}
# Occupancy blocks in the EGO frame: (x0, y0, z0, x1, y1, z1) -> class.
OCC_BLOCKS = {(-20.0, -4.0, -1.0, 30.0, 4.0, 1.2): 11, (6.0, 6.0, -0.2, 10.0, 8.0, 1.8): 4,
              (-12.0, -15.0, 0.0, -9.0, -11.0, 3.0): 15}


def _pose(yaw: float, t) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def camera_poses() -> np.ndarray:
    """float64 [6, 4, 4] cam2ego: camera z along the camera's yaw, x right, y down."""
    out = []
    for yaw_deg in (0.0, -55.0, 55.0, 180.0, 110.0, -110.0):
        a = math.radians(yaw_deg)
        m = np.eye(4)
        m[:3, :3] = np.stack([[math.sin(a), -math.cos(a), 0.0], [0.0, 0.0, -1.0], [math.cos(a), math.sin(a), 0.0]],
                             axis=1)
        m[:3, 3] = (1.0 + 0.7 * math.cos(a), 0.4 * math.sin(a), 1.5)
        out.append(m)
    return np.stack(out)


def make_sample(seed: int = 0, num_boxes: int = 6, scene_id: str = "synthetic-0", frame_index: int = 0,
                timestamp: int = 1_000_000, with_dense: bool = True) -> Sample:
    rng = np.random.default_rng(seed)
    lidar2ego = _pose(-math.pi / 2, (0.94, 0.0, 1.84))
    ego2global = _pose(0.3 + 0.1 * frame_index, (100.0 + 2.0 * frame_index, 50.0, 0.0))
    # boxes on a ring, well apart
    boxes, pts = [], []
    for m in range(num_boxes):
        ang = 2 * math.pi * m / max(num_boxes, 1) + rng.uniform(-0.2, 0.2)
        r = rng.uniform(8.0, 25.0)
        w, length, h = rng.uniform(0.6, 2.5), rng.uniform(0.6, 5.0), rng.uniform(1.0, 3.0)
        box = [r * math.cos(ang), r * math.sin(ang), rng.uniform(-1.0, 0.5), w, length, h,
               rng.uniform(-math.pi, math.pi), rng.uniform(-5, 5), rng.uniform(-5, 5)]
        boxes.append(box)
        local = rng.uniform(-0.45, 0.45, (20, 3)) * np.array([length, w, h])
        c, s = math.cos(box[6]), math.sin(box[6])
        xyz = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + box[:3]
        pts.append(np.c_[xyz, np.full(20, 100.0 + m), rng.uniform(0, 0.5, 20)])
    background = np.c_[rng.uniform(-50, 50, (400, 2)), rng.uniform(-2.5, 4.5, 400), rng.uniform(0, 99, 400),
                       rng.choice([0.0, 0.05, 0.1], 400)]
    boxes_arr = np.asarray(boxes, np.float32).reshape(num_boxes, 9)
    if num_boxes:
        from unilion.data.boxes import points_in_boxes
        background = background[~points_in_boxes(background, boxes_arr, margin=0.3).any(axis=1)]
    points = np.concatenate([*pts, background]).astype(np.float32)

    images = np.zeros((len(CAMERA_NAMES), IMAGE_H, IMAGE_W, 3), np.uint8)
    intr = np.array([[FOCAL, 0.0, IMAGE_W / 2 - 0.5], [0.0, FOCAL, IMAGE_H / 2 - 0.5], [0.0, 0.0, 1.0]])
    future = np.cumsum(rng.uniform(-1, 1, (num_boxes, FUTURE_STEPS, 2)), axis=1).astype(np.float32)
    fmask = np.ones((num_boxes, FUTURE_STEPS), bool)
    if num_boxes:
        fmask[0, 3:] = False
        future[0, 3:] = 0
    ego_future = np.stack([0.5 * np.arange(1, 7) ** 1.5 * 0.4, 2.0 * np.arange(1, 7)], axis=1).astype(np.float32)
    ego_mask = np.ones(FUTURE_STEPS, bool)

    map_masks = occupancy = camera_mask = None
    if with_dense:
        xs, ys = np.meshgrid(MAP_GRID.centers(0), MAP_GRID.centers(1))  # [Y, X]
        map_masks = np.stack([(xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)
                              for x0, y0, x1, y1 in MAP_RECTS.values()])
        ox, oy, oz = np.meshgrid(*[OCC_GRID.centers(i) for i in range(3)], indexing="ij")
        occupancy = np.full(OCC_GRID.shape, OCC_FREE, np.uint8)
        for (x0, y0, z0, x1, y1, z1), cls in OCC_BLOCKS.items():
            occupancy[(ox >= x0) & (ox < x1) & (oy >= y0) & (oy < y1) & (oz >= z0) & (oz < z1)] = cls
        camera_mask = (ox > -30) & (ox < 35) & (np.abs(oy) < 30)

    return Sample(
        scene_id=scene_id, frame_index=frame_index, timestamp=timestamp, sample_token=f"{scene_id}-{frame_index}",
        prev_token="", next_token="", points=points, lidar2ego=lidar2ego, ego2global=ego2global, images=images,
        cam_intrinsics=np.tile(intr, (len(CAMERA_NAMES), 1, 1)), cam2ego=camera_poses(),
        cam_ego2global=np.tile(ego2global, (len(CAMERA_NAMES), 1, 1)),
        cam_timestamps=np.full(len(CAMERA_NAMES), timestamp, np.int64), boxes=boxes_arr,
        labels=(np.arange(num_boxes) % 10).astype(np.int64), instance_ids=np.arange(num_boxes, dtype=np.int64) * 7,
        num_lidar_points=np.full(num_boxes, 20, np.int64), agent_future=future, agent_future_mask=fmask,
        map_masks=map_masks, occupancy=occupancy, occupancy_camera_mask=camera_mask, ego_future=ego_future,
        ego_future_mask=ego_mask, command=driving_command(ego_future, ego_mask)).validate()
