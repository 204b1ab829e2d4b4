"""The sample schema: validate() accepts a well-formed sample and names the field of every malformed one;
box converters and the command rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from unilion.data import boxes as bx
from unilion.data.classes import (CAMERA_NAMES, COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT,
                                  DETECTION_CLASSES, DETECTION_TO_OCC, MAP_CLASSES, OCC_CLASSES, OCC_FREE)
from unilion.data.command import driving_command
from unilion.data.grids import MAP_GRID, OCC_GRID
from unilion.data.schema import Sample


def make_sample(m: int = 3, p: int = 100, h: int = 8, w: int = 16) -> Sample:
    rng = np.random.default_rng(0)
    eye = np.eye(4)
    boxes = np.zeros((m, 9), np.float32)
    boxes[:, :3] = rng.normal(size=(m, 3))
    boxes[:, 3:6] = (1.8, 4.5, 1.6)
    points = rng.normal(size=(p, 5)).astype(np.float32)
    points[:, 4] = np.abs(points[:, 4])
    return Sample(
        scene_id="scene-0001", frame_index=0, timestamp=1_000_000, sample_token="scene-0001_000",
        prev_token="", next_token="scene-0001_001",
        points=points, lidar2ego=eye.copy(), ego2global=eye.copy(),
        images=np.zeros((6, h, w, 3), np.uint8), cam_intrinsics=np.tile(np.eye(3), (6, 1, 1)),
        cam2ego=np.tile(eye, (6, 1, 1)), cam_ego2global=np.tile(eye, (6, 1, 1)),
        cam_timestamps=np.full(6, 1_000_000, np.int64),
        boxes=boxes, labels=np.arange(m, dtype=np.int64), instance_ids=np.arange(m, dtype=np.int64),
        num_lidar_points=np.zeros(m, np.int64),
        agent_future=np.zeros((m, 6, 2), np.float32), agent_future_mask=np.ones((m, 6), bool),
        map_masks=np.zeros((6, 200, 200), bool),
        occupancy=np.full((200, 200, 16), OCC_FREE, np.uint8),
        occupancy_camera_mask=np.zeros((200, 200, 16), bool),
        ego_future=np.zeros((6, 2), np.float32), ego_future_mask=np.ones(6, bool), command=2,
    )


def test_tables() -> None:
    assert len(DETECTION_CLASSES) == 10 and len(MAP_CLASSES) == 6 and len(OCC_CLASSES) == 18
    assert OCC_FREE == 17 and OCC_CLASSES[DETECTION_TO_OCC[DETECTION_CLASSES.index("car")]] == "car"
    assert CAMERA_NAMES[0] == "CAM_FRONT" and CAMERA_NAMES[3] == "CAM_BACK"
    assert MAP_GRID.shape == (200, 200) and OCC_GRID.shape == (200, 200, 16)
    assert np.isclose(OCC_GRID.centers(2)[0], -0.8) and np.isclose(MAP_GRID.centers(0)[-1], 49.75)


def test_valid_sample_passes() -> None:
    make_sample().validate()
    make_sample(m=0, p=0).validate()
    s = dataclasses.replace(make_sample(), map_masks=None, occupancy=None, occupancy_camera_mask=None)
    s.validate()


@pytest.mark.parametrize("field, value, match", [
    ("points", np.zeros((4, 4), np.float32), "points"),
    ("points", np.zeros((4, 5), np.float64), "points: expected dtype float32"),
    ("labels", np.zeros(2, np.int64), "labels: size M=2"),
    ("labels", np.array([0, 1, 10]), "labels"),
    ("boxes", np.full((3, 9), np.nan, np.float32), "boxes: contains NaN"),
    ("images", np.zeros((5, 8, 16, 3), np.uint8), "images"),
    ("map_masks", np.zeros((6, 200, 200), np.uint8), "map_masks"),
    ("occupancy", np.full((200, 200, 16), 18, np.uint8), "occupancy: values"),
    ("occupancy_camera_mask", None, "occupancy_camera_mask"),
    ("instance_ids", np.array([1, 1, 2]), "instance_ids"),
    ("lidar2ego", np.zeros((4, 4)), "lidar2ego: last row"),
    ("command", 3, "command"),
    ("command", 1.0, "command: expected int"),
    ("scene_id", 5, "scene_id"),
])
def test_validate_names_the_field(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(make_sample(), **{field: value}).validate()


def test_equality_is_exact() -> None:
    a, b = make_sample(), make_sample()
    assert a == b
    b.points[0, 0] += 1e-6
    assert a != b
    assert a != dataclasses.replace(make_sample(), labels=a.labels.astype(np.int32))


def test_lidar2img_projects_through_global() -> None:
    s = make_sample()
    s.cam_intrinsics[:] = [[100, 0, 8], [0, 100, 4], [0, 0, 1]]
    # camera 0 looks along LiDAR +y: camera z = LiDAR y, camera x = LiDAR x, camera y = -LiDAR z.
    cam2lidar = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]])
    s.cam2ego[0] = cam2lidar
    s.cam_ego2global[0][:3, 3] = (5.0, 0.0, 0.0)  # camera-time ego is 5 m further along x
    s.ego2global[:3, 3] = (5.0, 0.0, 0.0)
    uvd = s.lidar2img()[0] @ np.array([1.0, 10.0, 0.5, 1.0])
    u, v, d = uvd[0] / uvd[2], uvd[1] / uvd[2], uvd[2]
    assert np.allclose([u, v, d], [8 + 100 * 0.1, 4 - 100 * 0.05, 10.0])


def test_box_converters_round_trip() -> None:
    b = make_sample().boxes
    b[:, 6] = (0.3, -2.0, 3.0)
    mm = bx.to_mmdet3d_lidar(b)
    assert np.allclose(mm[:, 2], b[:, 2] - b[:, 5] / 2) and np.allclose(mm[:, 3], b[:, 4])
    assert np.allclose(bx.from_mmdet3d_lidar(mm), b)
    assert np.allclose(bx.bottom_to_center(bx.center_to_bottom(b)), b)


def test_corners_and_points_in_boxes() -> None:
    box = np.array([[1.0, 2.0, 0.5, 2.0, 4.0, 1.0, np.pi / 2, 0, 0]])
    corners = bx.box_corners(box)[0]
    # yaw 90°: length runs along y, width along x.
    assert np.allclose(corners.min(0), [0.0, 0.0, 0.0]) and np.allclose(corners.max(0), [2.0, 4.0, 1.0])
    pts = np.array([[1.0, 3.9, 0.5], [1.9, 2.0, 0.1], [2.1, 2.0, 0.5], [1.0, 2.0, 1.1]])
    assert bx.points_in_boxes(pts, box)[:, 0].tolist() == [True, True, False, False]
    assert bx.points_in_boxes(corners * 0.999 + 0.001 * box[0, :3], box).all()


def test_transform_boxes() -> None:
    box = np.array([[1.0, 0.0, 0.0, 1.0, 2.0, 1.0, 0.0, 3.0, 0.0]], np.float32)
    t = np.eye(4)
    t[:2, :2] = [[0, -1], [1, 0]]  # +90° about z
    t[:3, 3] = (0.0, 0.0, 1.0)
    out = bx.transform_boxes(box, t)[0]
    assert np.allclose(out[[0, 1, 2, 6, 7, 8]], [0.0, 1.0, 1.0, np.pi / 2, 0.0, 3.0], atol=1e-6)


@pytest.mark.parametrize("final_x, mask_last, want", [
    (2.5, True, COMMAND_RIGHT), (-2.0, True, COMMAND_LEFT), (1.9, True, COMMAND_STRAIGHT),
    (-5.0, False, COMMAND_RIGHT),  # last valid step (x = 3) decides
])
def test_driving_command(final_x: float, mask_last: bool, want: int) -> None:
    fut = np.zeros((6, 2), np.float32)
    fut[:, 1] = np.arange(1, 7) * 5.0
    fut[4, 0] = 3.0
    fut[5, 0] = final_x
    mask = np.ones(6, bool)
    mask[5] = mask_last
    assert driving_command(fut, mask) == want
    assert driving_command(fut, np.zeros(6, bool)) == COMMAND_STRAIGHT
