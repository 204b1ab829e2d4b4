"""nuScenes (v1.0-mini / v1.0-trainval / v1.0-test) read through nuscenes-devkit into schema ``Sample``s.

What is read, and whose recipe it follows:

- LiDAR: the key-frame ``LIDAR_TOP`` sweep plus up to ``max_sweeps`` previous sweeps (the ``prev`` chain of
  sample_data, key frames included, nearest first), each moved into the key frame's LiDAR frame through the
  global frame (sweep LiDAR → sweep ego → global → key ego → key LiDAR), sweep points within 1 m of their
  own sensor (|x| < 1 and |y| < 1) dropped, Δt = key time − sweep time in seconds: mmdet3d's
  ``LoadPointsFromMultiSweeps`` on the info files of its nuScenes converter (deterministic: the nearest
  sweeps, no random choice).
- Cameras: the six key-frame images (RGB), intrinsics, camera → ego and that camera's own ego pose.
- Boxes: devkit ``Box`` moved global → ego → LiDAR (as ``NuScenes.get_sample_data``), yaw of the box's
  heading in the LiDAR frame, velocity from ``NuScenes.box_velocity`` rotated into the LiDAR axes (NaN → 0),
  classes by mmdet3d's NameMapping (other categories dropped), instance id = row of the instance table.
- Agent futures: the instance's annotations at the next 6 key frames (VAD), ego future: the LiDAR origin at
  the next 6 key frames (VAD's ``get_global_sensor_pose``), both in the key frame's LiDAR frame; command by
  :func:`unilion.data.command.driving_command`.
- Map masks (when ``maps/expansion/<location>.json`` exists): ``NuScenesMap.get_map_mask`` on a 100 m patch
  centred on the LiDAR and rotated by its heading, as BEVFusion's ``LoadBEVSegmentation`` (divider =
  road_divider ∪ lane_divider).
- Occupancy (when ``<occ_root>/<scene name>/<sample token>/labels.npz`` exists): Occ3D-nuScenes
  ``semantics`` and ``mask_camera``.

Bad data raises :class:`NuScenesDataError` (a :class:`~unilion.data.errors.SampleDataError`) naming the file
and the sample token: a LiDAR file that is missing, truncated (not whole rows of 5 float32) or corrupt
(non-finite or implausible coordinates), a missing or unreadable image, a NaN / Inf pose, calibration or
annotation, an annotation category that is in neither ``NUSCENES_CATEGORY_TO_CLASS`` nor
``NUSCENES_IGNORED_CATEGORIES``, unreadable Occ3D labels. ``DrivingDataset(on_error="skip")`` skips such
samples. A LiDAR file with no points is valid data.
"""

from __future__ import annotations

import logging
import os
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .boxes import wrap_angle
from .classes import (CAMERA_NAMES, DETECTION_CLASSES, MAP_CLASSES, NUSCENES_CATEGORY_TO_CLASS,
                      NUSCENES_IGNORED_CATEGORIES)
from .command import driving_command
from .errors import SampleDataError
from .grids import MAP_GRID, OCC_GRID
from .schema import FUTURE_STEPS, MAX_SWEEPS, Sample

log = logging.getLogger(__name__)

# Map class -> map-expansion layers whose union it is (BEVFusion's LoadBEVSegmentation).
MAP_LAYERS: dict[str, tuple[str, ...]] = {name: (name,) for name in MAP_CLASSES}
MAP_LAYERS["divider"] = ("road_divider", "lane_divider")

REMOVE_CLOSE_M = 1.0
"""Sweep points with |x| and |y| both below this (their own sensor frame) are dropped (mmdet3d)."""
MAX_ABS_COORD_M = 1000.0
"""A LiDAR file with a coordinate beyond this (its own sensor frame) is corrupt (the sensor reaches ~100 m)."""


class NuScenesDataError(SampleDataError):
    """Bad nuScenes data; the message names the file and the sample token."""


@dataclass(frozen=True)
class FrameInfo:
    """Cheap per-frame metadata (no file is read): scene name, key-frame index, LiDAR timestamp (µs)."""

    scene_id: str
    frame_index: int
    timestamp: int


def _require_devkit():
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the nuScenes loader needs nuscenes-devkit: pip install 'unilion[nuscenes]'") from e
    return NuScenes


def pose_matrix(translation: Sequence[float], rotation_wxyz: Sequence[float]) -> np.ndarray:
    """float64 [4, 4] from a nuScenes (translation, quaternion w x y z) record: the frame → its parent."""
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation_wxyz).rotation_matrix
    m[:3, 3] = translation
    return m


def load_lidar_file(path: str | os.PathLike, sample_token: str) -> np.ndarray:
    """float32 [P, 5] (x, y, z, intensity, ring) from a ``.pcd.bin``; error naming the file if truncated."""
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as e:
        raise NuScenesDataError(f"{path}: cannot read LiDAR file of sample {sample_token}: {e}",
                                path, sample_token) from e
    if raw.size % 5 or os.path.getsize(path) % 4:
        raise NuScenesDataError(f"{path}: truncated LiDAR file of sample {sample_token} "
                                f"({os.path.getsize(path)} bytes, not whole rows of 5 float32)", path, sample_token)
    points = raw.reshape(-1, 5)
    xyz = points[:, :3]
    if not (np.isfinite(points).all() and (np.abs(xyz) <= MAX_ABS_COORD_M).all()):
        raise NuScenesDataError(f"{path}: corrupt LiDAR file of sample {sample_token} (non-finite values or "
                                f"coordinates beyond {MAX_ABS_COORD_M:g} m)", path, sample_token)
    return points


class NuScenesSource:
    """A sequence of schema ``Sample``s over a nuScenes data root, scene by scene in key-frame order.

    Args:
        dataroot: folder holding ``<version>/*.json``, ``samples/``, ``sweeps/`` (and optionally
            ``maps/expansion/``, ``gts/``).
        version: table folder, e.g. ``v1.0-mini``, ``v1.0-trainval``.
        split: None (every scene of the version), a devkit split name (``train``, ``val``, ``mini_train``,
            ``mini_val``, ...; ``nuscenes.utils.splits``) or a list of scene names.
        max_sweeps: past sweeps per sample (≤ ``MAX_SWEEPS``).
        load_images: False gives ``images`` of shape (6, 0, 0, 3) (LiDAR-only training reads no JPEG).
        use_valid_flag: drop boxes with no LiDAR and no radar return (mmdet3d's ``use_valid_flag``).
        map_root: folder with ``maps/expansion`` (default ``dataroot``); map masks are None without it.
        occ_root: folder with Occ3D's ``<scene>/<token>/labels.npz`` (default ``dataroot/gts``).
        nusc: an already loaded ``NuScenes`` to reuse.
    """

    def __init__(self, dataroot: str | os.PathLike, version: str = "v1.0-trainval",
                 split: str | Sequence[str] | None = None, *, max_sweeps: int = MAX_SWEEPS,
                 load_images: bool = True, use_valid_flag: bool = False,
                 map_root: str | os.PathLike | None = None, occ_root: str | os.PathLike | None = None,
                 nusc=None) -> None:
        if not 0 <= max_sweeps <= MAX_SWEEPS:
            raise ValueError(f"max_sweeps: expected 0..{MAX_SWEEPS}, got {max_sweeps}")
        self.dataroot = Path(dataroot)
        self.max_sweeps = max_sweeps
        self.load_images = load_images
        self.use_valid_flag = use_valid_flag
        self.map_root = Path(map_root) if map_root is not None else self.dataroot
        self.occ_root = Path(occ_root) if occ_root is not None else self.dataroot / "gts"
        if nusc is None:
            nusc = _require_devkit()(version=version, dataroot=str(self.dataroot), verbose=False)
        self.nusc = nusc
        self._maps: dict[str, object | None] = {}

        scenes = sorted(nusc.scene, key=lambda s: s["name"])
        if split is not None:
            names = set(_split_scenes(split))
            scenes = [s for s in scenes if s["name"] in names]
            missing = names - {s["name"] for s in scenes}
            if not scenes:
                raise ValueError(f"split {split!r}: none of its scenes is in {self.dataroot}/{version}")
            if missing:
                log.info("split %r: %d of its scenes are not in %s", split, len(missing), version)
        self._tokens: list[str] = []
        self._infos: list[FrameInfo] = []
        for scene in scenes:
            token, k = scene["first_sample_token"], 0
            while token:
                rec = nusc.get("sample", token)
                self._tokens.append(token)
                self._infos.append(FrameInfo(scene["name"], k, int(rec["timestamp"])))
                token, k = rec["next"], k + 1

    # ----------------------------------------------------------------------------------------- metadata
    def __len__(self) -> int:
        return len(self._tokens)

    def frame_info(self, index: int) -> FrameInfo:
        """Scene, frame index and timestamp of sample ``index`` without reading files."""
        return self._infos[index]

    def sample_token(self, index: int) -> str:
        return self._tokens[index]

    def class_labels(self, index: int) -> np.ndarray:
        """int64 [M] detection labels of sample ``index`` from the tables alone (for class-balanced sampling)."""
        rec = self.nusc.get("sample", self._tokens[index])
        return np.array([lab for _, lab in self._annotations(rec)], dtype=np.int64)

    # ----------------------------------------------------------------------------------------- loading
    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        nusc = self.nusc
        token = self._tokens[index]
        info = self._infos[index % len(self)]
        rec = nusc.get("sample", token)
        lidar_sd = nusc.get("sample_data", rec["data"]["LIDAR_TOP"])
        lidar2ego = self._calib(lidar_sd, token)
        ego2global = self._ego(lidar_sd, token)
        lidar2global = ego2global @ lidar2ego
        global2lidar = np.linalg.inv(lidar2global)

        points = self._points(lidar_sd, global2lidar, token)
        images, intrinsics, cam2ego, cam_ego2global, cam_ts = self._cameras(rec, token)
        boxes, labels, ids, npts, future, future_mask = self._boxes(rec, global2lidar)
        ego_future, ego_mask = self._ego_future(rec, global2lidar)
        map_masks = self._map_masks(rec, lidar2global)
        occupancy, camera_mask = self._occupancy(info.scene_id, token)
        return Sample(
            scene_id=info.scene_id, frame_index=info.frame_index, timestamp=int(rec["timestamp"]),
            sample_token=token, prev_token=rec["prev"], next_token=rec["next"],
            points=points, lidar2ego=lidar2ego, ego2global=ego2global,
            images=images, cam_intrinsics=intrinsics, cam2ego=cam2ego, cam_ego2global=cam_ego2global,
            cam_timestamps=cam_ts, boxes=boxes, labels=labels, instance_ids=ids, num_lidar_points=npts,
            agent_future=future, agent_future_mask=future_mask, map_masks=map_masks, occupancy=occupancy,
            occupancy_camera_mask=camera_mask, ego_future=ego_future, ego_future_mask=ego_mask,
            command=driving_command(ego_future, ego_mask),
        )

    def _table(self, name: str) -> Path:
        return Path(self.nusc.table_root) / f"{name}.json"

    def _pose(self, table: str, token: str, sd: dict, sample_token: str) -> np.ndarray:
        """The ``table`` record ``token`` (of sample_data ``sd``) as a matrix; error if it is not finite."""
        rec = self.nusc.get(table, token)
        values = [*rec["translation"], *rec["rotation"]]
        if not np.isfinite(np.asarray(values, dtype=np.float64)).all():
            path = self._table(table)
            raise NuScenesDataError(f"{path}: {table} {token} of {sd['filename']} contains NaN or Inf "
                                    f"(sample {sample_token})", path, sample_token)
        return pose_matrix(rec["translation"], rec["rotation"])

    def _calib(self, sd: dict, sample_token: str) -> np.ndarray:
        return self._pose("calibrated_sensor", sd["calibrated_sensor_token"], sd, sample_token)

    def _ego(self, sd: dict, sample_token: str) -> np.ndarray:
        return self._pose("ego_pose", sd["ego_pose_token"], sd, sample_token)

    def _points(self, key_sd: dict, global2lidar: np.ndarray, token: str) -> np.ndarray:
        key = load_lidar_file(self.dataroot / key_sd["filename"], token)
        clouds = [np.concatenate([key[:, :4], np.zeros((len(key), 1), np.float32)], axis=1)]
        sd = key_sd
        for _ in range(self.max_sweeps):
            if not sd["prev"]:
                break
            sd = self.nusc.get("sample_data", sd["prev"])
            raw = load_lidar_file(self.dataroot / sd["filename"], token)
            raw = raw[~((np.abs(raw[:, 0]) < REMOVE_CLOSE_M) & (np.abs(raw[:, 1]) < REMOVE_CLOSE_M))]
            sweep2key = global2lidar @ self._ego(sd, token) @ self._calib(sd, token)
            xyz = raw[:, :3].astype(np.float64) @ sweep2key[:3, :3].T + sweep2key[:3, 3]
            dt = np.full((len(raw), 1), (key_sd["timestamp"] - sd["timestamp"]) * 1e-6)
            clouds.append(np.concatenate([xyz, raw[:, 3:4], dt], axis=1).astype(np.float32))
        return np.concatenate(clouds, axis=0)

    def _cameras(self, rec: dict, token: str):
        from PIL import Image

        images, intrinsics, cam2ego, cam_ego2global, stamps = [], [], [], [], []
        for name in CAMERA_NAMES:
            if name not in rec["data"]:
                raise NuScenesDataError(f"{self._table('sample_data')}: sample {token} has no {name} sample_data",
                                        self._table("sample_data"), token)
            sd = self.nusc.get("sample_data", rec["data"][name])
            cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            k = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
            if k.shape != (3, 3) or not np.isfinite(k).all():
                path = self._table("calibrated_sensor")
                raise NuScenesDataError(f"{path}: camera_intrinsic of {sd['filename']} is not a finite 3x3 matrix "
                                        f"(sample {token})", path, token)
            intrinsics.append(k)
            cam2ego.append(self._calib(sd, token))
            cam_ego2global.append(self._ego(sd, token))
            stamps.append(int(sd["timestamp"]))
            if self.load_images:
                path = self.dataroot / sd["filename"]
                try:
                    with Image.open(path) as im:
                        images.append(np.asarray(im.convert("RGB")))
                except (OSError, ValueError) as e:
                    raise NuScenesDataError(f"{path}: cannot read {name} image of sample {token}: {e}",
                                            path, token) from e
        if self.load_images:
            if len({im.shape for im in images}) != 1:
                path = self.dataroot / self.nusc.get("sample_data", rec["data"][CAMERA_NAMES[0]])["filename"]
                raise NuScenesDataError(f"{path.parent.parent}: camera images of sample {token} differ in size "
                                        f"{sorted({im.shape for im in images})}", path.parent.parent, token)
            image_array = np.stack(images)
        else:
            image_array = np.zeros((len(CAMERA_NAMES), 0, 0, 3), np.uint8)
        return (image_array, np.stack(intrinsics), np.stack(cam2ego), np.stack(cam_ego2global),
                np.array(stamps, dtype=np.int64))

    def _annotations(self, rec: dict):
        """(annotation record, label) of the sample's annotations that map to a detection class; error on an
        unknown category or a non-finite box."""
        for ann_token in rec["anns"]:
            ann = self.nusc.get("sample_annotation", ann_token)
            name = NUSCENES_CATEGORY_TO_CLASS.get(ann["category_name"])
            if name is None:
                if ann["category_name"] not in NUSCENES_IGNORED_CATEGORIES:
                    path = self._table("category")
                    raise NuScenesDataError(f"{path}: unknown category {ann['category_name']!r} of annotation "
                                            f"{ann_token} (sample {rec['token']})", path, rec["token"])
                continue
            if not np.isfinite(np.asarray([*ann["translation"], *ann["size"], *ann["rotation"]], np.float64)).all():
                path = self._table("sample_annotation")
                raise NuScenesDataError(f"{path}: annotation {ann_token} contains NaN or Inf (sample {rec['token']})",
                                        path, rec["token"])
            if self.use_valid_flag and ann["num_lidar_pts"] + ann["num_radar_pts"] <= 0:
                continue
            yield ann, DETECTION_CLASSES.index(name)

    def _boxes(self, rec: dict, global2lidar: np.ndarray):
        nusc = self.nusc
        rot = global2lidar[:3, :3]
        rows, labels, ids, npts, futures, masks = [], [], [], [], [], []
        future_samples = self._future_samples(rec)
        for ann, label in self._annotations(rec):
            center = _to_frame(global2lidar, ann["translation"])
            heading = rot @ pose_matrix(ann["translation"], ann["rotation"])[:3, 0]
            velocity = nusc.box_velocity(ann["token"])
            velocity = np.where(np.isnan(velocity), 0.0, velocity)
            v = rot @ np.array([velocity[0], velocity[1], 0.0])  # horizontal global velocity (mmdet3d)
            w, length, h = ann["size"]
            rows.append([*center, w, length, h, np.arctan2(heading[1], heading[0]), v[0], v[1]])
            labels.append(label)
            ids.append(nusc.getind("instance", ann["instance_token"]))
            npts.append(ann["num_lidar_pts"])
            # Walk the instance's track and pick the annotations on the next key frames.
            fut = np.zeros((FUTURE_STEPS, 2))
            mask = np.zeros(FUTURE_STEPS, dtype=bool)
            step_of = {tok: k for k, tok in enumerate(future_samples)}
            nxt = ann
            while nxt["next"]:
                nxt = nusc.get("sample_annotation", nxt["next"])
                k = step_of.get(nxt["sample_token"])
                if k is None:
                    break
                fut[k] = _to_frame(global2lidar, nxt["translation"])[:2] - center[:2]
                mask[k] = True
            futures.append(fut)
            masks.append(mask)
        m = len(rows)
        boxes = np.asarray(rows, dtype=np.float64).reshape(m, 9)
        boxes[:, 6] = wrap_angle(boxes[:, 6])
        return (boxes.astype(np.float32), np.asarray(labels, np.int64), np.asarray(ids, np.int64),
                np.asarray(npts, np.int64), np.asarray(futures, np.float32).reshape(m, FUTURE_STEPS, 2),
                np.asarray(masks, bool).reshape(m, FUTURE_STEPS))

    def _future_samples(self, rec: dict) -> list[str]:
        """Tokens of the next ``FUTURE_STEPS`` key frames of the scene (fewer at its end)."""
        out, token = [], rec["next"]
        while token and len(out) < FUTURE_STEPS:
            out.append(token)
            token = self.nusc.get("sample", token)["next"]
        return out

    def _ego_future(self, rec: dict, global2lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        future = np.zeros((FUTURE_STEPS, 2))
        mask = np.zeros(FUTURE_STEPS, dtype=bool)
        for k, token in enumerate(self._future_samples(rec)):
            sd = self.nusc.get("sample_data", self.nusc.get("sample", token)["data"]["LIDAR_TOP"])
            origin = (self._ego(sd, rec["token"]) @ self._calib(sd, rec["token"]))[:3, 3]
            future[k] = _to_frame(global2lidar, origin)[:2]
            mask[k] = True
        return future.astype(np.float32), mask

    def _map_masks(self, rec: dict, lidar2global: np.ndarray) -> np.ndarray | None:
        scene = self.nusc.get("scene", rec["scene_token"])
        location = self.nusc.get("log", scene["log_token"])["location"]
        if location not in self._maps:
            path = self.map_root / "maps" / "expansion" / f"{location}.json"
            if path.exists():
                from nuscenes.map_expansion.map_api import NuScenesMap

                self._maps[location] = NuScenesMap(dataroot=str(self.map_root), map_name=location)
            else:
                self._maps[location] = None
        nmap = self._maps[location]
        if nmap is None:
            return None
        (x0, y0), (x1, y1) = MAP_GRID.low, MAP_GRID.high
        if x0 != -x1 or y0 != -y1:  # pragma: no cover - the grid is fixed
            raise NotImplementedError("map grid must be centred on the LiDAR")
        heading = lidar2global[:3, 0]
        angle = np.degrees(np.arctan2(heading[1], heading[0]))
        layers = sorted({layer for names in MAP_LAYERS.values() for layer in names})
        nx, ny = MAP_GRID.shape
        # patch_box = (x, y, height along the patch's y, width along its x); canvas (rows = y, cols = x)
        raster = nmap.get_map_mask((lidar2global[0, 3], lidar2global[1, 3], y1 - y0, x1 - x0), angle,
                                   layers, (ny, nx))
        by_layer = dict(zip(layers, raster.astype(bool)))
        return np.stack([np.logical_or.reduce([by_layer[layer] for layer in MAP_LAYERS[name]])
                         for name in MAP_CLASSES])

    def _occupancy(self, scene_name: str, token: str) -> tuple[np.ndarray | None, np.ndarray | None]:
        path = self.occ_root / scene_name / token / "labels.npz"
        if not path.exists():
            return None, None
        try:
            with np.load(path) as z:
                semantics, camera = z["semantics"], z["mask_camera"]
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise NuScenesDataError(f"{path}: cannot read Occ3D labels of sample {token}: {e}", path, token) from e
        if semantics.shape != OCC_GRID.shape or camera.shape != OCC_GRID.shape:
            raise NuScenesDataError(f"{path}: expected Occ3D arrays of shape {OCC_GRID.shape}, got "
                                    f"{semantics.shape} and {camera.shape} (sample {token})", path, token)
        return semantics.astype(np.uint8), camera.astype(bool)


def _to_frame(transform: np.ndarray, point: Sequence[float]) -> np.ndarray:
    return transform[:3, :3] @ np.asarray(point, dtype=np.float64) + transform[:3, 3]


def _split_scenes(split: str | Sequence[str]) -> list[str]:
    if not isinstance(split, str):
        return list(split)
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes(verbose=False)
    if split not in splits:
        raise ValueError(f"split: expected one of {', '.join(sorted(splits))} or a list of scene names, got {split!r}")
    return splits[split]
