"""The sample schema: one key frame with every modality and target, as every data source returns it.

Frames (all right-handed, metres):

- LiDAR frame: the key frame's top LiDAR. On nuScenes (and in the procedural world) +x points right,
  +y forward, +z up. Points, boxes, map masks, agent futures and the ego future are in this frame.
- ego frame: the vehicle at the LiDAR's timestamp (x forward, y left, z up, origin on the ground under the
  rear axle). The occupancy grid is in this frame (Occ3D's definition; see :data:`~unilion.data.grids.OCC_GRID`).
- global frame: the map / world frame.

Transforms are float64 [4, 4] homogeneous matrices ``a2b`` mapping column vectors from frame a to frame b.
Times are integer microseconds. Conventions of the other fields: boxes in :mod:`unilion.data.boxes`,
grids in :mod:`unilion.data.grids`, name tables in :mod:`unilion.data.classes`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .classes import CAMERA_NAMES, COMMANDS, DETECTION_CLASSES, MAP_CLASSES, OCC_CLASSES
from .grids import MAP_GRID, OCC_GRID

MAX_SWEEPS = 10
"""Past LiDAR sweeps a sample may carry besides its key-frame sweep."""
FUTURE_STEPS = 6
"""Future steps of agent and ego futures."""
FUTURE_DT_S = 0.5
"""Seconds between future steps (2 Hz key frames)."""
NUM_CAMERAS = len(CAMERA_NAMES)

# name -> (dtype, shape); str dims are sizes shared between fields ("M" boxes, "P" points, ...).
_ARRAY_SPECS: dict[str, tuple[type, tuple[int | str, ...]]] = {
    "points": (np.float32, ("P", 5)),
    "lidar2ego": (np.float64, (4, 4)),
    "ego2global": (np.float64, (4, 4)),
    "images": (np.uint8, (NUM_CAMERAS, "H", "W", 3)),
    "cam_intrinsics": (np.float64, (NUM_CAMERAS, 3, 3)),
    "cam2ego": (np.float64, (NUM_CAMERAS, 4, 4)),
    "cam_ego2global": (np.float64, (NUM_CAMERAS, 4, 4)),
    "cam_timestamps": (np.int64, (NUM_CAMERAS,)),
    "boxes": (np.float32, ("M", 9)),
    "labels": (np.int64, ("M",)),
    "instance_ids": (np.int64, ("M",)),
    "num_lidar_points": (np.int64, ("M",)),
    "agent_future": (np.float32, ("M", FUTURE_STEPS, 2)),
    "agent_future_mask": (np.bool_, ("M", FUTURE_STEPS)),
    "map_masks": (np.bool_, (len(MAP_CLASSES), *MAP_GRID.shape[::-1])),
    "occupancy": (np.uint8, OCC_GRID.shape),
    "occupancy_camera_mask": (np.bool_, OCC_GRID.shape),
    "ego_future": (np.float32, (FUTURE_STEPS, 2)),
    "ego_future_mask": (np.bool_, (FUTURE_STEPS,)),
}
_OPTIONAL = ("map_masks", "occupancy", "occupancy_camera_mask")
_TRANSFORMS = ("lidar2ego", "ego2global", "cam2ego", "cam_ego2global")


@dataclass(eq=False)
class Sample:
    """One key frame. Arrays are numpy; M = boxes, P = points, H × W = image size.

    Meta:
        scene_id: the scene's name; train and val never share one.
        frame_index: index of this key frame in its scene (0-based; key frames at 2 Hz).
        timestamp: the key frame's LiDAR time, µs.
        sample_token / prev_token / next_token: unique id of this frame and of its neighbours in the scene
            ('' at the scene's ends), as nuScenes links samples.

    LiDAR:
        points: float32 [P, 5] (x, y, z, intensity, Δt): key-frame sweep plus up to ``MAX_SWEEPS`` past sweeps,
            all moved into the key frame's LiDAR frame; intensity in [0, 255] (nuScenes scale); Δt = key
            timestamp − sweep timestamp in seconds (0 for the key sweep, > 0 for past ones, as mmdet3d's
            LoadPointsFromMultiSweeps). P may be 0.
        lidar2ego, ego2global: float64 [4, 4]; ``lidar2global`` is their product.

    Cameras (axis 0 in ``CAMERA_NAMES`` order):
        images: uint8 [6, H, W, 3] RGB, row 0 at the top of the image.
        cam_intrinsics: float64 [6, 3, 3] pinhole K in pixels of ``images`` (u right, v down; camera frame
            x right, y down, z forward, OpenCV).
        cam2ego: float64 [6, 4, 4] camera → ego at the camera's own timestamp.
        cam_ego2global: float64 [6, 4, 4] that ego pose → global.
        cam_timestamps: int64 [6] µs.

    Objects (row m of every field is the same object):
        boxes: float32 [M, 9] (x, y, z, w, l, h, yaw, vx, vy), convention in :mod:`unilion.data.boxes`.
        labels: int64 [M] indices into ``DETECTION_CLASSES``.
        instance_ids: int64 [M] ≥ 0, distinct within the sample, the same object keeps its id across the scene.
        num_lidar_points: int64 [M] key-frame-sweep LiDAR returns inside the box (nuScenes ``num_lidar_pts``).
        agent_future: float32 [M, 6, 2] xy displacement of the box centre at t + 0.5 s … t + 3 s from its
            centre now, in the key frame's LiDAR frame (cumulative, not per-step; VAD's per-step offsets are
            ``np.diff`` with a leading zero).
        agent_future_mask: bool [M, 6] step k is known (the object is still annotated then).

    Dense targets (optional: ``None`` where the source has none, e.g. nuScenes without the map expansion):
        map_masks: bool [6, 200, 200] indexed [class, iy, ix] on :data:`~unilion.data.grids.MAP_GRID` (LiDAR frame).
        occupancy: uint8 [200, 200, 16] indexed [ix, iy, iz] on :data:`~unilion.data.grids.OCC_GRID`
            (EGO frame), values index ``OCC_CLASSES`` (17 = free).
        occupancy_camera_mask: bool [200, 200, 16] voxel is observed by some camera (Occ3D ``mask_camera``).

    Planning:
        ego_future: float32 [6, 2] xy of the LiDAR origin at t + 0.5 s … t + 3 s in the key frame's LiDAR
            frame (cumulative; = displacement, since the origin is the LiDAR now).
        ego_future_mask: bool [6] step k exists (the scene has not ended).
        command: int, 0 = right, 1 = left, 2 = straight (``COMMANDS``), from
            :func:`unilion.data.command.driving_command`.
    """

    scene_id: str
    frame_index: int
    timestamp: int
    sample_token: str
    prev_token: str
    next_token: str
    points: np.ndarray
    lidar2ego: np.ndarray
    ego2global: np.ndarray
    images: np.ndarray
    cam_intrinsics: np.ndarray
    cam2ego: np.ndarray
    cam_ego2global: np.ndarray
    cam_timestamps: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    instance_ids: np.ndarray
    num_lidar_points: np.ndarray
    agent_future: np.ndarray
    agent_future_mask: np.ndarray
    map_masks: np.ndarray | None
    occupancy: np.ndarray | None
    occupancy_camera_mask: np.ndarray | None
    ego_future: np.ndarray
    ego_future_mask: np.ndarray
    command: int

    @property
    def lidar2global(self) -> np.ndarray:
        """float64 [4, 4] LiDAR → global at the key frame."""
        return self.ego2global @ self.lidar2ego

    def lidar2cam(self) -> np.ndarray:
        """float64 [6, 4, 4] key-frame LiDAR → each camera (through global, so camera-time ego motion counts)."""
        global2cam_ego = np.linalg.inv(self.cam_ego2global)
        return np.linalg.inv(self.cam2ego) @ global2cam_ego @ self.lidar2global[None]

    def lidar2img(self) -> np.ndarray:
        """float64 [6, 4, 4] key-frame LiDAR → homogeneous pixels (u·d, v·d, d, 1), d = depth in metres."""
        k = np.tile(np.eye(4), (NUM_CAMERAS, 1, 1))
        k[:, :3, :3] = self.cam_intrinsics
        return k @ self.lidar2cam()

    @staticmethod
    def array_fields() -> tuple[str, ...]:
        """Names of the array-valued fields."""
        return tuple(_ARRAY_SPECS)

    def validate(self) -> Sample:
        """Check every field's type, dtype, shape and value range; raise ``ValueError`` naming the field."""
        for name in ("scene_id", "sample_token", "prev_token", "next_token"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name}: expected str, got {type(getattr(self, name)).__name__}")
        for name in ("frame_index", "timestamp", "command"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name}: expected int, got {type(value).__name__}")
        if not self.scene_id or not self.sample_token:
            raise ValueError("scene_id/sample_token: must be non-empty")
        if self.frame_index < 0:
            raise ValueError(f"frame_index: must be >= 0, got {self.frame_index}")
        if self.command not in range(len(COMMANDS)):
            raise ValueError(f"command: expected 0..{len(COMMANDS) - 1}, got {self.command}")

        sizes: dict[str, int] = {}
        for name, (dtype, shape) in _ARRAY_SPECS.items():
            value = getattr(self, name)
            if value is None and name in _OPTIONAL:
                continue
            _check_array(name, value, dtype, shape, sizes)
        if (self.occupancy is None) != (self.occupancy_camera_mask is None):
            raise ValueError("occupancy_camera_mask: must be given exactly when occupancy is")

        for name in ("points", "boxes", "agent_future", "ego_future", "cam_intrinsics", *_TRANSFORMS):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: contains NaN or Inf")
        for name in _TRANSFORMS:
            bottom = getattr(self, name)[..., 3, :]
            if not np.array_equal(bottom, np.broadcast_to([0.0, 0.0, 0.0, 1.0], bottom.shape)):
                raise ValueError(f"{name}: last row must be (0, 0, 0, 1)")
        if self.points.shape[0] and (self.points[:, 4].min() < 0):
            raise ValueError("points: Δt (column 4) must be >= 0 (past sweeps are positive)")
        if self.boxes.shape[0] and self.boxes[:, 3:6].min() <= 0:
            raise ValueError("boxes: sizes w, l, h must be > 0")
        if self.labels.size and (self.labels.min() < 0 or self.labels.max() >= len(DETECTION_CLASSES)):
            raise ValueError(f"labels: expected 0..{len(DETECTION_CLASSES) - 1}")
        if self.instance_ids.size and (self.instance_ids.min() < 0
                                       or np.unique(self.instance_ids).size != self.instance_ids.size):
            raise ValueError("instance_ids: must be >= 0 and distinct")
        if self.num_lidar_points.size and self.num_lidar_points.min() < 0:
            raise ValueError("num_lidar_points: must be >= 0")
        if self.occupancy is not None and self.occupancy.max() >= len(OCC_CLASSES):
            raise ValueError(f"occupancy: values must be < {len(OCC_CLASSES)}")
        return self

    def __eq__(self, other: object) -> bool:
        """Field-wise exact equality (arrays by dtype, shape and value)."""
        if not isinstance(other, Sample):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)
                        and a.dtype == b.dtype and np.array_equal(a, b)):
                    return False
            elif a != b:
                return False
        return True


def _check_array(name: str, value: object, dtype: type, shape: tuple[int | str, ...],
                 sizes: dict[str, int]) -> None:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name}: expected numpy.ndarray, got {type(value).__name__}")
    if value.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {np.dtype(dtype)}, got {value.dtype}")
    want = "(" + ", ".join(str(s) for s in shape) + ")"
    if value.ndim != len(shape):
        raise ValueError(f"{name}: expected shape {want}, got {value.shape}")
    for size, spec in zip(value.shape, shape):
        if isinstance(spec, str):
            if sizes.setdefault(spec, size) != size:
                raise ValueError(f"{name}: size {spec}={size} disagrees with {spec}={sizes[spec]} of earlier fields")
        elif size != spec:
            raise ValueError(f"{name}: expected shape {want}, got {value.shape}")
