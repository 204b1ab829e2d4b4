"""A scene of the procedural world: town, agents and ego simulated at 20 Hz, key frames at 2 Hz, every sensor
and ground truth rendered from that one state; deterministic by seed."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..classes import DETECTION_TO_OCC, OCC_CLASSES
from ..command import driving_command
from ..schema import MAX_SWEEPS, Sample
from . import ground_truth as gt
from . import materials as mat
from .agents import AgentCounts, spawn_agents
from .camera import CameraConfig, CameraRays, camera_rig, render_cameras
from .ego import EGO_CENTER_AHEAD, EGO_SIZE, lidar2ego, plan_ego
from .poses import pose_matrix, rigid_inverse
from .lidar import LidarConfig, render_sweep
from .paths import DS, resample_polyline
from .prisms import Prisms
from .raycast import RENDERERS
from .sweeps import Sweep, assemble_points
from .town import BUILDING, Town
from .traffic import DT, simulate

DEFAULT_RENDERER = "warp"     # chosen by measurement (bench/bench_world_render.py, bench/RESULTS.md)
STEPS_PER_FRAME = 10          # 20 Hz sweeps, 2 Hz key frames
BASE_TIMESTAMP = 1_600_000_000_000_000  # µs


@dataclass(frozen=True)
class SceneConfig:
    """What a scene renders: key frames, past sweeps per key frame (≤ 10), sensors, agents, and the
    half-size in metres (LiDAR frame, BEV) of the square inside which objects are annotated. ``renderer`` picks
    the ray-cast / camera backend (``raycast.RENDERERS``: 'warp' is the faster on the CPU, see bench/RESULTS.md);
    the backends render bit-identical scenes, so it is not part of the cache key (``cache_key_fields``)."""

    num_frames: int = 40
    num_sweeps: int = MAX_SWEEPS
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    agents: AgentCounts = field(default_factory=AgentCounts)
    annotation_range: float = 60.0
    renderer: str = DEFAULT_RENDERER

    def __post_init__(self) -> None:
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer: expected one of {RENDERERS}, got {self.renderer!r}")

    def cache_key_fields(self) -> dict:
        """The fields that determine the rendered output (all but ``renderer``), as a dict."""
        doc = dataclasses.asdict(self)
        del doc["renderer"]
        return doc


def scene_id_of(seed: int) -> str:
    """The scene id of seed ``seed``."""
    return f"world-{seed:07d}"


@dataclass
class RenderedScene:
    """A rendered scene: per key frame a Sample without points (``frames``), the sweeps by simulation step,
    and which steps each key frame's point cloud uses (key sweep first)."""

    scene_id: str
    frames: list[Sample]
    sweeps: dict[int, Sweep]
    frame_sweeps: list[list[int]]

    def sample(self, k: int) -> Sample:
        """Key frame ``k`` with its point cloud assembled from its sweeps."""
        f = self.frames[k]
        points = assemble_points([self.sweeps[n] for n in self.frame_sweeps[k]], f.lidar2global, f.timestamp)
        return dataclasses.replace(f, points=points)

    def samples(self) -> list[Sample]:
        return [self.sample(k) for k in range(len(self.frames))]


def _rng(seed: int, stream: int, *more: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream, *more]))


def render_scene(seed: int, config: SceneConfig = SceneConfig()) -> RenderedScene:
    """Simulate and render scene ``seed``."""
    if not 0 <= config.num_sweeps <= MAX_SWEEPS:
        raise ValueError(f"num_sweeps: expected 0..{MAX_SWEEPS}, got {config.num_sweeps}")
    if config.num_frames < 1:
        raise ValueError(f"num_frames: expected >= 1, got {config.num_frames}")
    town = Town(seed)
    first_key = config.num_sweeps
    steps = first_key + STEPS_PER_FRAME * (config.num_frames - 1) + 1
    horizon = steps * DT
    ego = plan_ego(town, _rng(seed, 3), horizon)
    route_pts, route_yaw = resample_polyline(ego.route)
    travelled = route_pts[: int(ego.cruise * horizon / DS) + 1: 50]
    heading = np.array([[np.cos(route_yaw[0]), np.sin(route_yaw[0])]])
    ego_start = Prisms(center=route_pts[:1] + EGO_CENTER_AHEAD * heading,
                       half=np.array([[EGO_SIZE[1] / 2, EGO_SIZE[0] / 2]]), yaw=route_yaw[:1],
                       z0=np.zeros(1), z1=np.array([EGO_SIZE[2]]), kind=np.zeros(1, np.int64))
    agents = spawn_agents(town, _rng(seed, 2), travelled, horizon, config.agents, ego_start)
    traj = simulate(agents, ego.route, ego.cruise, EGO_SIZE, EGO_CENTER_AHEAD, steps)
    n_agents = len(agents)

    static = town.static
    static_rgb, static_intensity, static_style = mat.static_appearance(static.kind, _rng(seed, 4))
    agent_rgb, agent_intensity, agent_style = mat.agent_appearance(agents.label, _rng(seed, 5))
    rgb = np.vstack([static_rgb, agent_rgb])
    intensity = np.concatenate([static_intensity, agent_intensity])
    style = np.concatenate([static_style, agent_style])
    occ_class = np.concatenate([
        np.where(static.kind == BUILDING, OCC_CLASSES.index("manmade"), OCC_CLASSES.index("vegetation")),
        [DETECTION_TO_OCC[int(c)] for c in agents.label]]).astype(np.uint8)

    def prisms_at(n: int) -> Prisms:
        moving = Prisms(center=traj.center[n, :n_agents], half=agents.size[:, [1, 0]] / 2,
                        yaw=traj.yaw[n, :n_agents], z0=np.zeros(n_agents), z1=agents.size[:, 2],
                        kind=agents.label)
        return Prisms.concat([static, moving])

    ego2global = [pose_matrix(traj.ego_origin[n], traj.yaw[n, n_agents]) for n in range(steps)]
    l2e = lidar2ego()
    lidar2global = [e @ l2e for e in ego2global]
    lidar_origin = np.array([p[:3, 3] for p in lidar2global])
    timestamp = [BASE_TIMESTAMP + seed * 1_000_000_000 + (n - first_key) * 50_000 for n in range(steps)]
    key_steps = [first_key + STEPS_PER_FRAME * k for k in range(config.num_frames)]
    frame_sweeps = [[n - j for j in range(config.num_sweeps + 1)] for n in key_steps]

    sweeps: dict[int, Sweep] = {}
    for n in sorted({n for fs in frame_sweeps for n in fs}):
        pts, _ = render_sweep(town, prisms_at(n), intensity, lidar2global[n], _rng(seed, 6, n), config.lidar,
                              config.renderer)
        sweeps[n] = Sweep(points=pts, lidar2global=lidar2global[n], timestamp=timestamp[n])

    intrinsics, cam2ego = camera_rig(config.camera)
    rays = CameraRays.of(intrinsics, config.camera)
    visibility = gt.CameraVisibility(intrinsics, cam2ego, (config.camera.height, config.camera.width))
    scene_id = scene_id_of(seed)
    token = [f"{scene_id}_{k:03d}" for k in range(config.num_frames)]
    last = key_steps[-1]
    frames = []
    for k, n in enumerate(key_steps):
        world = prisms_at(n)
        images, depth = render_cameras(town, world, rgb, style, ego2global[n], intrinsics, cam2ego, config.camera,
                                       config.renderer, rays)
        l2g = lidar2global[n]
        local = rigid_inverse(l2g)[:2, :2] @ (traj.center[n, :n_agents] - l2g[:2, 3]).T
        sel = np.flatnonzero(np.all(np.abs(local.T) < config.annotation_range, axis=1))
        boxes = gt.boxes_in_frame(traj.center[n, sel], traj.yaw[n, sel], traj.velocity[n, sel],
                                  agents.size[sel], l2g)
        fut, fut_mask = gt.displacement_future(traj.center[:, sel], n, STEPS_PER_FRAME, last, l2g)
        ego_fut, ego_mask = gt.ego_future(lidar_origin, n, STEPS_PER_FRAME, last, l2g)
        key_points = sweeps[n].points
        frames.append(Sample(
            scene_id=scene_id, frame_index=k, timestamp=timestamp[n], sample_token=token[k],
            prev_token=token[k - 1] if k > 0 else "", next_token=token[k + 1] if k + 1 < len(token) else "",
            points=np.zeros((0, 5), np.float32), lidar2ego=l2e, ego2global=ego2global[n],
            images=images, cam_intrinsics=intrinsics, cam2ego=cam2ego,
            cam_ego2global=np.tile(ego2global[n], (6, 1, 1)), cam_timestamps=np.full(6, timestamp[n], np.int64),
            boxes=boxes, labels=agents.label[sel].copy(), instance_ids=sel.astype(np.int64),
            num_lidar_points=gt.count_points_in_boxes(key_points, boxes),
            agent_future=fut, agent_future_mask=fut_mask,
            map_masks=gt.map_masks(town, l2g),
            occupancy=gt.occupancy(town, world, occ_class, ego2global[n]),
            occupancy_camera_mask=visibility(depth),
            ego_future=ego_fut, ego_future_mask=ego_mask, command=driving_command(ego_fut, ego_mask),
        ))
    return RenderedScene(scene_id=scene_id, frames=frames, sweeps=sweeps, frame_sweeps=frame_sweeps)


def generate_scene(seed: int, num_frames: int = 40, **config: object) -> list[Sample]:
    """The samples of scene ``seed`` (``config``: other ``SceneConfig`` fields)."""
    return render_scene(seed, SceneConfig(num_frames=num_frames, **config)).samples()
