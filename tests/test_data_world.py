"""The procedural world: determinism, coverage of classes and commands, and ground truth consistent with the
rendered sensors (LiDAR returns in boxes, camera pixels where boxes project, map / occupancy / futures)."""

from __future__ import annotations

import numpy as np
import pytest

from unilion.data.boxes import box_corners, points_in_boxes
from unilion.data.classes import (COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT, DETECTION_CLASSES, DETECTION_TO_OCC,
                                  MAP_CLASSES, OCC_CLASSES, OCC_FREE)
from unilion.data.grids import MAP_GRID, OCC_GRID
from unilion.data.world import ground_truth as gt
from unilion.data.world.camera import CameraConfig, camera_rig, render_cameras
from unilion.data.world.ego import lidar2ego
from unilion.data.world.lidar import LidarConfig, render_sweep
from unilion.data.world.materials import STYLE_PLAIN
from unilion.data.world.poses import pose_matrix, rigid_inverse
from unilion.data.world.prisms import Prisms
from unilion.data.world.raycast import cast_fans
from unilion.data.world.scene import SceneConfig, render_scene
from unilion.data.world.town import Town

SMALL = SceneConfig(num_frames=8, num_sweeps=2, camera=CameraConfig(176, 96))
TINY = SceneConfig(num_frames=24, num_sweeps=0, lidar=LidarConfig(azimuth_steps=90), camera=CameraConfig(32, 18))


@pytest.fixture(scope="module")
def scene():
    return render_scene(0, SMALL)


@pytest.fixture(scope="module")
def samples(scene):
    return scene.samples()


def test_deterministic_by_seed() -> None:
    cfg = SceneConfig(num_frames=2, num_sweeps=1, camera=CameraConfig(64, 36))
    a, b = render_scene(4, cfg).samples(), render_scene(4, cfg).samples()
    assert a[0] == b[0] and a[1] == b[1]
    other = render_scene(5, cfg).sample(0)
    assert other.scene_id != a[0].scene_id and not np.array_equal(other.images, a[0].images)
    assert not np.array_equal(other.boxes, a[0].boxes)


def test_samples_validate_and_link(samples) -> None:
    for k, s in enumerate(samples):
        s.validate()
        assert s.frame_index == k and s.prev_token == (samples[k - 1].sample_token if k else "")
        assert s.timestamp - samples[0].timestamp == 500_000 * k
    assert samples[-1].next_token == "" and len({s.sample_token for s in samples}) == len(samples)


def test_classes_and_commands_all_occur() -> None:
    labels, commands = set(), set()
    turns = []
    for seed in (0, 2):
        frames = render_scene(seed, TINY).frames
        for f in frames:
            labels |= set(f.labels.tolist())
            commands.add(f.command)
        yaw = np.array([np.arctan2(f.ego2global[1, 0], f.ego2global[0, 0]) for f in frames])
        for k in range(len(frames) - 6):
            turn = np.angle(np.exp(1j * (yaw[k + 6] - yaw[k])))
            if abs(turn) > np.pi / 3:
                turns.append((turn, frames[k].command))
    assert labels == set(range(len(DETECTION_CLASSES)))
    assert commands == {COMMAND_RIGHT, COMMAND_LEFT, COMMAND_STRAIGHT}
    # the command follows the turn the ego then makes (counter-clockwise = left)
    assert turns and all(cmd == (COMMAND_LEFT if turn > 0 else COMMAND_RIGHT) for turn, cmd in turns)


def test_lidar_point_counts_and_sweeps(scene, samples) -> None:
    per_sweep = [sw.points.shape[0] for sw in scene.sweeps.values()]
    assert 20_000 <= min(per_sweep) and max(per_sweep) <= 40_000
    s = samples[3]
    dts = np.unique(s.points[:, 4])
    assert np.allclose(dts, [0.0, 0.05, 0.1]) and s.points.shape[0] == sum(
        scene.sweeps[n].points.shape[0] for n in scene.frame_sweeps[3])
    assert 0 <= s.points[:, 3].min() and s.points[:, 3].max() <= 255
    ground = s.points[np.abs(s.points[:, 2] + lidar2ego()[2, 3]) < 0.05]
    assert ground.shape[0] > 0.5 * s.points.shape[0]  # most returns are on the flat ground 1.84 m below


def test_lidar_returns_on_agents_lie_in_their_boxes() -> None:
    town = Town(3)
    sensor = pose_matrix(np.array([5.0, -3.0]), 0.4) @ lidar2ego()
    centre = sensor[:2, 3]
    yaw = np.array([0.0, 1.0, 2.0, -1.5, 0.3])
    ang = np.array([0.2, 1.5, 2.9, 4.0, 5.3])
    dist = np.array([6.0, 9.0, 12.0, 15.0, 25.0])
    size = np.array([[1.95, 4.6, 1.7], [0.7, 0.7, 1.8], [2.9, 11.0, 3.5], [0.4, 0.4, 1.0], [2.5, 7.0, 2.8]])
    agents = Prisms(center=centre + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1),
                    half=size[:, [1, 0]] / 2, yaw=yaw, z0=np.zeros(5), z1=size[:, 2], kind=np.zeros(5, np.int64))
    points, hit = render_sweep(town, agents, np.full(5, 30.0), sensor, np.random.default_rng(0), LidarConfig())
    boxes = gt.boxes_in_frame(agents.center, yaw, np.zeros((5, 2)), size, sensor)
    inside = points_in_boxes(points, boxes, margin=0.05)
    for m in range(5):
        assert (hit == m).sum() > 10, m
        assert inside[hit == m, m].all(), m
    assert inside[hit < 0].any(axis=1).mean() < 0.01  # ground returns are (almost) never inside a box


def test_raycast_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    prisms = Prisms(center=rng.uniform(-20, 20, (12, 2)), half=rng.uniform(0.3, 3, (12, 2)),
                    yaw=rng.uniform(-3, 3, 12), z0=np.zeros(12), z1=rng.uniform(0.5, 6, 12),
                    kind=np.zeros(12, np.int64))
    origin = np.array([0.3, -0.2, 1.7])
    prisms = prisms.select(~prisms.contains_xy(origin[None, :2])[0])
    azimuth = rng.uniform(-np.pi, np.pi, 300)
    slope = np.tan(np.deg2rad(np.linspace(-25, 10, 9)))
    hits = cast_fans(origin, azimuth, slope, prisms, 80.0)
    # march each ray in 2 cm steps and find its first point inside a prism or below the ground
    t = np.arange(1, 4000) * 0.02
    for a in range(0, 300, 7):
        for k in range(9):
            pts = origin + t[:, None] * np.array([np.cos(azimuth[a]), np.sin(azimuth[a]), slope[k]])
            inside = prisms.contains_xy(pts[:, :2]) & (pts[:, 2:3] <= prisms.z1[None]) & (pts[:, 2:3] >= 0)
            first = np.flatnonzero(inside.any(1) | (pts[:, 2] < 0))
            want = t[first[0]] if first.size else np.inf
            assert (np.isinf(want) and np.isinf(hits.s[a, k])) or abs(hits.s[a, k] - want) < 0.05
            if first.size and pts[first[0], 2] >= 0:
                assert inside[first[0], hits.prism[a, k]]


def test_camera_projection_of_a_box_lands_on_its_pixels() -> None:
    cfg = CameraConfig(352, 192)
    k, cam2ego = camera_rig(cfg)
    ego2global = pose_matrix(np.array([12.0, 7.0]), 0.3)
    front = ego2global @ np.array([14.0, 1.0, 0.0, 1.0])
    box = Prisms(center=front[None, :2], half=np.array([[1.0, 2.5]]), yaw=np.array([0.3]), z0=np.zeros(1),
                 z1=np.array([2.0]), kind=np.zeros(1, np.int64))
    rgb = np.array([[250.0, 0.0, 250.0]])
    images, depth = render_cameras(Town(5), box, rgb, np.array([STYLE_PLAIN]), ego2global, k, cam2ego, cfg)
    img = images[0].astype(int)
    magenta = (img[..., 1] < 10) & (img[..., 0] > 150) & (img[..., 2] > 150)
    corners = box_corners(np.array([[front[0], front[1], 1.0, 5.0, 2.0, 2.0, 0.3]]))[0]
    global2pix = k[0] @ rigid_inverse(cam2ego[0])[:3] @ rigid_inverse(ego2global)
    uvw = (global2pix @ np.c_[corners, np.ones(8)].T).T
    uv = uvw[:, :2] / uvw[:, 2:]
    centre = uv.mean(0)
    assert magenta[int(round(centre[1])), int(round(centre[0]))]
    # the facing end wall (local -l/2): its corners project onto magenta pixels just inside, not just outside
    facing = [c for c in range(8) if not c & 1]
    for c in facing:
        inward = uv[c] + 3 * (centre - uv[c]) / np.linalg.norm(centre - uv[c])
        outward = uv[c] - 3 * (centre - uv[c]) / np.linalg.norm(centre - uv[c])
        assert magenta[int(round(inward[1])), int(round(inward[0]))], c
        assert not magenta[int(round(outward[1])), int(round(outward[0]))], c
    assert np.isclose(depth[0][int(round(centre[1])), int(round(centre[0]))], uvw[facing, 2].mean(), atol=0.6)
    assert not magenta.any() or magenta.sum() < img.shape[0] * img.shape[1] / 2
    assert not ((images[1:].astype(int)[..., 1] < 10) & (images[1:][..., 0] > 150)).any(axis=(1, 2))[2]


def test_map_masks_match_the_road_layout(samples) -> None:
    s = samples[4]
    m = {name: s.map_masks[c] for c, name in enumerate(MAP_CLASSES)}
    (ix, iy), ok = MAP_GRID.index(np.zeros(2))
    assert ok and m["drivable_area"][iy, ix]                   # the ego is on the road
    for name in ("ped_crossing", "stop_line", "carpark_area", "divider"):
        assert not (m[name] & ~m["drivable_area"]).any(), name
    assert not (m["walkway"] & m["drivable_area"]).any()
    for name in MAP_CLASSES:
        assert any(x.map_masks[MAP_CLASSES.index(name)].any() for x in samples), name
    # ego future points lie on drivable cells
    idx, inside = MAP_GRID.index(s.ego_future[s.ego_future_mask].astype(np.float64))
    assert m["drivable_area"][idx[inside, 1], idx[inside, 0]].all()
    # bright ground returns are paint, which only exists on crossings, stop lines and dividers
    key = s.points[(s.points[:, 4] == 0) & (np.abs(s.points[:, 2] + 1.84) < 0.05) & (s.points[:, 3] > 60)]
    idx, inside = MAP_GRID.index(key[:, :2].astype(np.float64))
    painted = np.pad(m["ped_crossing"] | m["stop_line"] | m["divider"], 1)
    near = np.zeros(inside.sum(), bool)
    for dy in (-1, 0, 1):  # cells are sampled at their centres, so a painted edge may fall in the next cell
        for dx in (-1, 0, 1):
            near |= painted[idx[inside, 1] + 1 + dy, idx[inside, 0] + 1 + dx]
    assert inside.sum() > 50 and near.mean() > 0.99


def test_occupancy_matches_the_world(samples) -> None:
    s = samples[2]
    occ = s.occupancy
    ground_iz = int((0.0 - OCC_GRID.low[2]) / OCC_GRID.step[2])
    assert (occ[:, :, ground_iz] != OCC_FREE).all() and (occ[:, :, :ground_iz] == OCC_FREE).all()
    centres = (s.lidar2ego[:3, :3] @ s.boxes[:, :3].T.astype(np.float64)).T + s.lidar2ego[:3, 3]
    idx, inside = OCC_GRID.index(centres)
    alone = points_in_boxes(s.boxes[:, :3], s.boxes).sum(1) == 1
    want = np.array([DETECTION_TO_OCC[int(c)] for c in s.labels])
    sel = inside & alone
    assert sel.sum() > 5 and (occ[idx[sel, 0], idx[sel, 1], idx[sel, 2]] == want[sel]).all()
    # LiDAR returns above the ground sit on occupied voxels (or next to one)
    key = s.points[s.points[:, 4] == 0].astype(np.float64)
    ego = key[:, :3] @ s.lidar2ego[:3, :3].T + s.lidar2ego[:3, 3]
    ego = ego[(ego[:, 2] > 0.3) & (ego[:, 2] < 5.0)]
    idx, inside = OCC_GRID.index(ego)
    idx = idx[inside]
    padded = np.pad(occ != OCC_FREE, 1)
    near = np.zeros(idx.shape[0], bool)
    for d in ((0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
        near |= padded[idx[:, 0] + 1 + d[0], idx[:, 1] + 1 + d[1], idx[:, 2] + 1 + d[2]]
    assert idx.shape[0] > 500 and near.mean() > 0.97
    assert "manmade" in {OCC_CLASSES[v] for v in np.unique(occ)}
    vis = s.occupancy_camera_mask
    (fx, fy, fz), _ = OCC_GRID.index(np.array([10.0, 0.0, 0.0]))
    assert vis[fx, fy, fz] and not vis[:, :, 0].any()          # the road ahead is seen, below ground never
    assert 0.05 < vis.mean() < 0.9


def test_futures_follow_the_next_frames(samples) -> None:
    for k in range(len(samples) - 1):
        a, b = samples[k], samples[k + 1]
        rel = rigid_inverse(a.lidar2global) @ b.lidar2global
        assert np.allclose(a.ego_future[0], rel[:2, 3], atol=1e-4)
        common, ia, ib = np.intersect1d(a.instance_ids, b.instance_ids, return_indices=True)
        moved = (rel[:3, :3] @ b.boxes[ib, :3].T.astype(np.float64)).T + rel[:3, 3]
        assert np.allclose(a.boxes[ia, :2] + a.agent_future[ia, 0], moved[:, :2], atol=1e-3)
        assert a.agent_future_mask[ia, 0].all()
        speed_err = np.abs(np.linalg.norm(a.boxes[ia, 7:9], axis=1) - np.linalg.norm(moved[:, :2] - a.boxes[ia, :2],
                                                                                     axis=1) / 0.5)
        assert np.median(speed_err) < 0.5
    last = samples[-1]
    assert not last.ego_future_mask.any() and not last.agent_future_mask.any()
    assert samples[-2].ego_future_mask.tolist() == [True] + [False] * 5
