"""Writes a tiny nuScenes-format dataset (v1.0-mini layout) that the real nuscenes-devkit reads.

Two scenes of 8 key frames at 2 Hz with LiDAR sweeps at 20 Hz (three sweeps before the first key frame),
six cameras per key frame (timestamps a few ms after the LiDAR's, so camera ego poses differ from the LiDAR
one), annotated instances with tracks, optionally a map expansion JSON and Occ3D occupancy files.

The ground truth the files were made from is returned as :class:`TinyNuScenes`, so tests can compute what
a loader must produce independently of the devkit (ego pose as a closed-form function of time, landmark
points fixed in the world, object tracks as functions of time).

Every point of a LiDAR file is tagged through its intensity: landmark k has intensity k (0..19), the points
placed inside instance j's box have 100 + j, the points right at the sensor (inside mmdet3d's 1 m
``remove_close`` square) have 250. The ring column carries the sample_data's index within its scene.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

VERSION = "v1.0-mini"
LOCATION = "singapore-onenorth"
IMAGE_W, IMAGE_H = 96, 54
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAMERA_YAW_DEG = {"CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -55.0, "CAM_FRONT_LEFT": 55.0, "CAM_BACK": 180.0,
                  "CAM_BACK_LEFT": 110.0, "CAM_BACK_RIGHT": -110.0}
KEY_FRAMES = 8
SWEEPS_PER_KEY = 10  # LiDAR sample_data per key-frame interval (20 Hz over 0.5 s): the key one + 9 sweeps
SWEEPS_BEFORE_FIRST = 3
LIDAR_DT_US = 50_000
KEY_DT_US = 500_000
SPEED = 4.0  # ego speed, m/s
NUM_LANDMARKS = 20

# LiDAR mounted like nuScenes' LIDAR_TOP: yawed -90° (x right, y forward) plus a small tilt, so every
# rotation axis matters in the transforms.
LIDAR_TRANSLATION = (0.94, 0.02, 1.84)
LIDAR_ROTATION = Rotation.from_euler("zyx", (-90.0, 0.6, -0.8), degrees=True)


def _quat(rotation: Rotation) -> list[float]:
    """nuScenes quaternion order (w, x, y, z)."""
    x, y, z, w = rotation.as_quat()
    return [float(w), float(x), float(y), float(z)]


def _pose(rotation: Rotation, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation.as_matrix()
    m[:3, 3] = translation
    return m


@dataclass
class Track:
    """An annotated object: category, size (w, l, h) and a global pose as a function of time (s)."""

    category: str
    size: tuple[float, float, float]
    start: tuple[float, float, float]  # global centre at scene time 0
    velocity: tuple[float, float]  # global, m/s (constant)
    yaw: float  # global heading, rad (for a moving object: the direction of motion)
    frames: tuple[int, int]  # annotated key frames [first, last]
    num_lidar_pts: int = 5
    num_radar_pts: int = 0

    def center(self, t: float) -> np.ndarray:
        return np.array([self.start[0] + self.velocity[0] * t, self.start[1] + self.velocity[1] * t,
                         self.start[2]])


@dataclass
class SceneSpec:
    name: str
    origin: tuple[float, float]  # global ego position at scene time 0
    heading: float  # ego heading at time 0, rad
    turn_start: float  # s: drives straight until then, then turns at ``yaw_rate``
    yaw_rate: float  # rad/s, + = left
    t0_us: int  # timestamp of the first key frame
    tracks: list[Track] = field(default_factory=list)
    occupancy: bool = False

    def ego_state(self, t: float) -> tuple[np.ndarray, float]:
        """Ego (x, y) global and heading at scene time t (s; may be negative: sweeps before the scene)."""
        h0, (x0, y0) = self.heading, self.origin
        straight = min(t, self.turn_start)
        x = x0 + SPEED * straight * math.cos(h0)
        y = y0 + SPEED * straight * math.sin(h0)
        if t <= self.turn_start or self.yaw_rate == 0.0:
            if t > self.turn_start:
                x += SPEED * (t - self.turn_start) * math.cos(h0)
                y += SPEED * (t - self.turn_start) * math.sin(h0)
            return np.array([x, y]), h0
        radius = SPEED / self.yaw_rate
        dt = t - self.turn_start
        h = h0 + self.yaw_rate * dt
        x += radius * (math.sin(h) - math.sin(h0))
        y += -radius * (math.cos(h) - math.cos(h0))
        return np.array([x, y]), h

    def ego2global(self, t: float) -> np.ndarray:
        xy, h = self.ego_state(t)
        return _pose(Rotation.from_euler("z", h), (xy[0], xy[1], 0.0))


@dataclass
class TinyNuScenes:
    """What was written: the data root, version and the ground truth the files came from."""

    root: Path
    version: str
    scenes: list[SceneSpec]
    landmarks: np.ndarray  # float64 [NUM_LANDMARKS, 3] global
    lidar2ego: np.ndarray
    cam2ego: dict[str, np.ndarray]
    intrinsics: np.ndarray
    sample_tokens: dict[str, list[str]]  # scene name -> key-frame sample tokens in order
    instance_tokens: dict[str, list[str]]  # scene name -> instance token per track
    map_polygons: dict[str, np.ndarray] = field(default_factory=dict)  # layer -> [4, 2] global corners

    @staticmethod
    def key_time(k: int) -> float:
        """Scene time (s) of key frame k."""
        return k * KEY_DT_US * 1e-6

    @staticmethod
    def camera_offset_us(c: int) -> int:
        """Camera c fires this long after the LiDAR key frame."""
        return 7_000 + 4_000 * c


def default_scenes(occupancy: bool = True) -> list[SceneSpec]:
    """Scene 1 drives straight, then turns right at 2 s; scene 2 turns left from 0.5 s."""
    common = dict(num_lidar_pts=5)
    s1 = SceneSpec("scene-0001", origin=(600.0, 1200.0), heading=0.3, turn_start=2.0, yaw_rate=-0.5,
                   t0_us=1_533_151_603_547_590, occupancy=occupancy, tracks=[
                       Track("vehicle.car", (1.9, 4.5, 1.6), (612.0, 1206.0, 0.8), (3.0, 1.0),
                             math.atan2(1.0, 3.0), (0, KEY_FRAMES - 1), **common),
                       Track("human.pedestrian.adult", (0.6, 0.7, 1.75), (606.0, 1196.0, 0.9), (0.0, 1.2),
                             math.pi / 2, (2, 5), **common),
                       Track("movable_object.barrier", (2.0, 0.5, 1.0), (595.0, 1208.0, 0.5), (0.0, 0.0), 1.0,
                             (0, KEY_FRAMES - 1), **common),
                       Track("animal", (0.4, 0.8, 0.5), (603.0, 1203.0, 0.25), (0.0, 0.0), 0.0,
                             (0, KEY_FRAMES - 1), **common),
                       Track("vehicle.bus.rigid", (2.9, 11.0, 3.4), (620.0, 1190.0, 1.7), (0.0, 0.0), -0.4,
                             (0, 3), num_lidar_pts=0, num_radar_pts=0),
                   ])
    s2 = SceneSpec("scene-0002", origin=(700.0, 1300.0), heading=-1.2, turn_start=0.5, yaw_rate=0.45,
                   t0_us=1_533_151_703_547_590, tracks=[
                       Track("vehicle.truck", (2.5, 7.0, 3.0), (706.0, 1290.0, 1.5), (1.0, -3.0),
                             math.atan2(-3.0, 1.0), (0, KEY_FRAMES - 1), **common),
                       Track("movable_object.trafficcone", (0.4, 0.4, 0.7), (698.0, 1296.0, 0.35), (0.0, 0.0),
                             0.0, (1, KEY_FRAMES - 1), **common),
                       # a single annotation: the devkit's velocity is NaN, the loader's 0
                       Track("vehicle.bicycle", (0.7, 1.8, 1.2), (702.0, 1302.0, 0.6), (0.0, 0.0), 2.0,
                             (3, 3), **common),
                   ])
    return [s1, s2]


def _landmarks(scenes: list[SceneSpec]) -> np.ndarray:
    """Static world points around both scenes' paths (global)."""
    rng = np.random.default_rng(7)
    out = []
    for spec in scenes:
        for t in np.linspace(-0.5, KEY_FRAMES * 0.5, NUM_LANDMARKS // len(scenes)):
            xy, h = spec.ego_state(float(t))
            side = rng.uniform(4.0, 12.0) * rng.choice([-1.0, 1.0])
            out.append([xy[0] - side * math.sin(h), xy[1] + side * math.cos(h), rng.uniform(0.3, 2.5)])
    return np.asarray(out, dtype=np.float64)


def _camera_poses() -> dict[str, np.ndarray]:
    """cam2ego per camera: camera z forward along its yaw, x right, y down, mounted 1.5 m up."""
    poses = {}
    for name in CAMERAS:
        a = math.radians(CAMERA_YAW_DEG[name])
        fwd = np.array([math.cos(a), math.sin(a), 0.0])
        right = np.array([math.sin(a), -math.cos(a), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        m = np.eye(4)
        m[:3, :3] = np.stack([right, down, fwd], axis=1)
        m[:3, 3] = (1.0 + 0.7 * math.cos(a), 0.4 * math.sin(a), 1.5)
        poses[name] = m
    return poses


def write_tiny_nuscenes(root: Path, scenes: list[SceneSpec] | None = None, map_expansion: bool = False,
                        version: str = VERSION) -> TinyNuScenes:
    """Write the dataset under ``root`` and return what it holds."""
    root = Path(root)
    scenes = default_scenes() if scenes is None else scenes
    tables: dict[str, list[dict]] = {k: [] for k in (
        "scene", "sample", "sample_data", "sample_annotation", "instance", "category", "attribute",
        "visibility", "sensor", "calibrated_sensor", "ego_pose", "log", "map")}
    counter = [0]

    def token(kind: str) -> str:
        counter[0] += 1
        return f"{kind}{counter[0]:027d}"[-32:]

    # Static tables.
    for i, (level, desc) in enumerate((("v0-40", "0-40%"), ("v40-60", "40-60%"), ("v60-80", "60-80%"),
                                       ("v80-100", "80-100%")), start=1):
        tables["visibility"].append({"token": str(i), "level": level, "description": desc})
    moving = {"token": token("attr"), "name": "vehicle.moving", "description": "moving"}
    tables["attribute"].append(moving)
    categories: dict[str, str] = {}
    for spec in scenes:
        for track in spec.tracks:
            if track.category not in categories:
                categories[track.category] = token("cat")
                tables["category"].append({"token": categories[track.category], "name": track.category,
                                           "description": track.category})
    sensors = {}
    for channel, modality in [("LIDAR_TOP", "lidar"), *((c, "camera") for c in CAMERAS)]:
        sensors[channel] = token("sensor")
        tables["sensor"].append({"token": sensors[channel], "channel": channel, "modality": modality})
    lidar2ego = _pose(LIDAR_ROTATION, LIDAR_TRANSLATION)
    cam2ego = _camera_poses()
    intrinsics = np.array([[60.0, 0.0, IMAGE_W / 2 - 0.5], [0.0, 60.0, IMAGE_H / 2 + 1.5], [0.0, 0.0, 1.0]])
    calib = {"LIDAR_TOP": token("calib")}
    tables["calibrated_sensor"].append({"token": calib["LIDAR_TOP"], "sensor_token": sensors["LIDAR_TOP"],
                                        "translation": list(LIDAR_TRANSLATION), "rotation": _quat(LIDAR_ROTATION),
                                        "camera_intrinsic": []})
    for name in CAMERAS:
        calib[name] = token("calib")
        tables["calibrated_sensor"].append({
            "token": calib[name], "sensor_token": sensors[name], "translation": cam2ego[name][:3, 3].tolist(),
            "rotation": _quat(Rotation.from_matrix(cam2ego[name][:3, :3])),
            "camera_intrinsic": intrinsics.tolist()})
    log_token, map_token = token("log"), token("map")
    tables["log"].append({"token": log_token, "logfile": "tiny-log", "vehicle": "n015",
                          "date_captured": "2018-08-01", "location": LOCATION})
    (root / "maps").mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(root / "maps" / f"{map_token}.png")
    tables["map"].append({"token": map_token, "log_tokens": [log_token], "category": "semantic_prior",
                          "filename": f"maps/{map_token}.png"})

    landmarks = _landmarks(scenes)
    global2lidar_at = lambda spec, t: np.linalg.inv(spec.ego2global(t) @ lidar2ego)  # noqa: E731
    sample_tokens: dict[str, list[str]] = {}
    instance_tokens: dict[str, list[str]] = {}

    def ego_pose(spec: SceneSpec, timestamp: int) -> str:
        t = (timestamp - spec.t0_us) * 1e-6
        pose = spec.ego2global(t)
        tok = token("ego")
        tables["ego_pose"].append({"token": tok, "timestamp": timestamp, "translation": pose[:3, 3].tolist(),
                                   "rotation": _quat(Rotation.from_matrix(pose[:3, :3]))})
        return tok

    for spec in scenes:
        scene_token = token("scene")
        samples = [token("sample") for _ in range(KEY_FRAMES)]
        sample_tokens[spec.name] = samples
        for k, tok in enumerate(samples):
            tables["sample"].append({"token": tok, "timestamp": spec.t0_us + k * KEY_DT_US,
                                     "prev": samples[k - 1] if k else "",
                                     "next": samples[k + 1] if k + 1 < KEY_FRAMES else "",
                                     "scene_token": scene_token})
        tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": KEY_FRAMES,
                                "first_sample_token": samples[0], "last_sample_token": samples[-1],
                                "name": spec.name, "description": "tiny"})

        # Annotations and instances.
        ann_by_frame: dict[int, list[tuple[int, Track]]] = {k: [] for k in range(KEY_FRAMES)}
        instance_tokens[spec.name] = []
        for j, track in enumerate(spec.tracks):
            inst = token("inst")
            instance_tokens[spec.name].append(inst)
            first, last = track.frames
            anns = [token("ann") for _ in range(first, last + 1)]
            for i, k in enumerate(range(first, last + 1)):
                ann_by_frame[k].append((j, track))
                center = track.center(TinyNuScenes.key_time(k))
                tables["sample_annotation"].append({
                    "token": anns[i], "sample_token": samples[k], "instance_token": inst,
                    "visibility_token": "4", "attribute_tokens": [moving["token"]] if any(track.velocity) else [],
                    "translation": center.tolist(), "size": list(track.size),
                    "rotation": _quat(Rotation.from_euler("z", track.yaw)),
                    "prev": anns[i - 1] if i else "", "next": anns[i + 1] if i + 1 < len(anns) else "",
                    "num_lidar_pts": track.num_lidar_pts, "num_radar_pts": track.num_radar_pts})
            tables["instance"].append({"token": inst, "category_token": categories[track.category],
                                       "nbr_annotations": len(anns), "first_annotation_token": anns[0],
                                       "last_annotation_token": anns[-1]})

        # LiDAR sample_data: sweeps before the first key frame, then key frames with their sweeps.
        lidar_dir = root / "samples" / "LIDAR_TOP"
        sweep_dir = root / "sweeps" / "LIDAR_TOP"
        lidar_dir.mkdir(parents=True, exist_ok=True)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        times = [spec.t0_us + i * LIDAR_DT_US for i in range(-SWEEPS_BEFORE_FIRST,
                                                             (KEY_FRAMES - 1) * SWEEPS_PER_KEY + 1)]
        lidar_tokens = [token("sdlidar") for _ in times]
        rng = np.random.default_rng(len(spec.name) + int(spec.origin[0]))
        for i, (ts, tok) in enumerate(zip(times, lidar_tokens)):
            rel = ts - spec.t0_us
            key = rel >= 0 and rel % KEY_DT_US == 0
            k_next = max(0, -(-rel // KEY_DT_US))  # the key frame this sample_data belongs to
            t = rel * 1e-6
            g2l = global2lidar_at(spec, t)
            pts = [np.c_[landmarks @ g2l[:3, :3].T + g2l[:3, 3], np.arange(NUM_LANDMARKS)]]
            if key:
                for j, track in ann_by_frame[int(k_next)]:
                    local = rng.uniform(-0.4, 0.4, (track.num_lidar_pts, 3)) * np.array(track.size)[[1, 0, 2]]
                    c, s = math.cos(track.yaw), math.sin(track.yaw)
                    world = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + track.center(t)
                    pts.append(np.c_[world @ g2l[:3, :3].T + g2l[:3, 3], np.full(len(world), 100 + j)])
            pts.append(np.array([[0.3, -0.2, -0.5, 250.0], [-0.6, 0.5, 0.1, 250.0]]))
            cloud = np.concatenate(pts)
            cloud = np.c_[cloud, np.full(len(cloud), float(i))].astype(np.float32)
            stem = f"n015-tiny__LIDAR_TOP__{ts}.pcd.bin"
            rel_path = f"{'samples' if key else 'sweeps'}/LIDAR_TOP/{stem}"
            cloud.tofile(root / rel_path)
            tables["sample_data"].append({
                "token": tok, "sample_token": samples[int(k_next)], "ego_pose_token": ego_pose(spec, ts),
                "calibrated_sensor_token": calib["LIDAR_TOP"], "timestamp": ts, "fileformat": "pcd",
                "is_key_frame": bool(key), "height": 0, "width": 0, "filename": rel_path,
                "prev": lidar_tokens[i - 1] if i else "", "next": lidar_tokens[i + 1] if i + 1 < len(times) else ""})

        # Camera sample_data: key frames only.
        for c, name in enumerate(CAMERAS):
            cam_dir = root / "samples" / name
            cam_dir.mkdir(parents=True, exist_ok=True)
            toks = [token("sdcam") for _ in range(KEY_FRAMES)]
            for k in range(KEY_FRAMES):
                ts = spec.t0_us + k * KEY_DT_US + TinyNuScenes.camera_offset_us(c)
                image = np.zeros((IMAGE_H, IMAGE_W, 3), np.uint8)
                image[..., 0] = 40 * c  # camera id in red, key frame in green, a gradient in blue
                image[..., 1] = 30 * k
                image[..., 2] = np.linspace(0, 255, IMAGE_W, dtype=np.uint8)[None]
                rel_path = f"samples/{name}/n015-tiny__{name}__{ts}.jpg"
                Image.fromarray(image).save(root / rel_path, quality=95)
                tables["sample_data"].append({
                    "token": toks[k], "sample_token": samples[k], "ego_pose_token": ego_pose(spec, ts),
                    "calibrated_sensor_token": calib[name], "timestamp": ts, "fileformat": "jpg",
                    "is_key_frame": True, "height": IMAGE_H, "width": IMAGE_W, "filename": rel_path,
                    "prev": toks[k - 1] if k else "", "next": toks[k + 1] if k + 1 < KEY_FRAMES else ""})

        if spec.occupancy:
            for k, tok in enumerate(samples):
                folder = root / "gts" / spec.name / tok
                folder.mkdir(parents=True, exist_ok=True)
                semantics = np.full((200, 200, 16), 17, np.uint8)
                semantics[:, :, 0] = 11  # driveable surface on the lowest layer
                semantics[100 + k, 60, 3] = 4  # a car voxel that moves with the frame index
                mask_camera = np.zeros((200, 200, 16), np.uint8)
                mask_camera[50:150, 50:150] = 1
                np.savez_compressed(folder / "labels.npz", semantics=semantics, mask_lidar=mask_camera,
                                    mask_camera=mask_camera)

    info = TinyNuScenes(root, version, scenes, landmarks, lidar2ego, cam2ego, intrinsics, sample_tokens,
                        instance_tokens)
    if map_expansion:
        info.map_polygons = _write_map_expansion(root, scenes[0], lidar2ego)

    table_dir = root / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(rows))
    return info


def _write_map_expansion(root: Path, spec: SceneSpec, lidar2ego: np.ndarray) -> dict[str, np.ndarray]:
    """A map expansion JSON with one polygon per polygon layer and one divider line, placed relative to the
    first key frame's LiDAR pose: layer -> [4, 2] global polygon corners (for the divider, a 2-point line
    padded with its endpoints)."""
    lidar2global = spec.ego2global(0.0) @ lidar2ego
    # Rectangles in the first key frame's LiDAR frame (x right, y forward): (x0, y0, x1, y1).
    rects = {"drivable_area": (-6.0, -20.0, 6.0, 30.0), "ped_crossing": (-5.0, 10.0, 5.0, 13.0),
             "walkway": (8.0, -10.0, 11.0, 20.0), "stop_line": (0.5, 7.0, 5.0, 9.0),
             "carpark_area": (-30.0, 15.0, -15.0, 35.0)}
    js: dict[str, object] = {"version": "1.3", "canvas_edge": [1585.6, 2025.0]}
    for layer in ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
                  "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
                  "traffic_light", "lane_connector"):
        js[layer] = []
    js["arcline_path_3"], js["connectivity"] = {}, {}
    counter = [0]

    def node(xy: np.ndarray) -> str:
        counter[0] += 1
        tok = f"node{counter[0]}"
        js["node"].append({"token": tok, "x": float(xy[0]), "y": float(xy[1])})
        return tok

    to_global = lambda pts: (np.c_[pts, np.zeros(len(pts)), np.ones(len(pts))] @ lidar2global.T)[:, :2]  # noqa
    out = {}
    for layer, (x0, y0, x1, y1) in rects.items():
        corners = to_global(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
        out[layer] = corners
        poly = f"poly_{layer}"
        js["polygon"].append({"token": poly, "exterior_node_tokens": [node(c) for c in corners], "holes": []})
        if layer == "drivable_area":
            js[layer].append({"token": f"{layer}0", "polygon_tokens": [poly]})
        elif layer == "stop_line":
            js[layer].append({"token": f"{layer}0", "polygon_token": poly, "stop_line_type": "STOP_SIGN",
                              "ped_crossing_tokens": [], "traffic_light_tokens": [], "road_block_token": ""})
        else:
            js[layer].append({"token": f"{layer}0", "polygon_token": poly})
    line_pts = to_global(np.array([[-3.0, -15.0], [-3.0, 25.0]]))
    out["divider"] = line_pts
    js["line"].append({"token": "line0", "node_tokens": [node(p) for p in line_pts]})
    js["lane_divider"].append({"token": "lane_divider0", "line_token": "line0", "lane_divider_segments": []})
    folder = root / "maps" / "expansion"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{LOCATION}.json").write_text(json.dumps(js))
    return out
