"""The procedural world's renderer backends: the Warp kernels (fan ray cast, six-camera shading, LiDAR returns)
give bit-identical outputs to the numpy path; the backend is an execution choice outside the cache key."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from unilion.data.world import materials as mat
from unilion.data.world.camera import CameraConfig, CameraRays, camera_rig, render_cameras
from unilion.data.world.ground_tables import GroundTables
from unilion.data.world.lidar import LidarConfig, render_sweep
from unilion.data.world.poses import pose_matrix
from unilion.data.world.prisms import Prisms
from unilion.data.world.raycast import FACE_TOP, cast_fans
from unilion.data.world.scene import SceneConfig, render_scene
from unilion.data.world.source import ProceduralDataset
from unilion.data.world.town import Town

pytest.importorskip("warp")

SMALL = SceneConfig(num_frames=2, num_sweeps=2, lidar=LidarConfig(azimuth_steps=360), camera=CameraConfig(96, 54))


def _hits_equal(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("s", "prism", "face"))


def test_cast_fans_backends_agree_bit_for_bit_with_ties() -> None:
    rng = np.random.default_rng(3)
    n = 40
    prisms = Prisms(center=rng.uniform(-25, 25, (n, 2)), half=rng.uniform(0.3, 4, (n, 2)), yaw=rng.uniform(-3, 3, n),
                    z0=np.zeros(n), z1=rng.uniform(0.5, 12, n), kind=np.zeros(n, np.int64))
    # two boxes sharing their front wall (x = 9.0) and roof height: rays through both tie on s; then a low box
    # (roof below the origin) whose roof the descending rays see
    twins = Prisms(center=np.array([[10.0, 0.0], [10.0, 0.5], [4.0, -3.0]]), half=np.ones((3, 2)),
                   yaw=np.zeros(3), z0=np.zeros(3), z1=np.array([3.0, 3.0, 1.0]), kind=np.zeros(3, np.int64))
    prisms = Prisms.concat([prisms, twins])
    origin = np.array([0.2, 0.1, 1.8])
    azimuth = rng.uniform(-np.pi, np.pi, 700)
    azimuth[:50] = np.linspace(-0.08, 0.13, 50)  # into the twins
    slope = np.tan(np.deg2rad(np.linspace(-30, 12, 23)))
    a = cast_fans(origin, azimuth, slope, prisms, 80.0, "numpy")
    b = cast_fans(origin, azimuth, slope, prisms, 80.0, "warp")
    assert _hits_equal(a, b)
    twin_hits = a.prism[:50]
    assert (twin_hits == n + 1).any()  # the later twin wins the shared wall on both backends
    assert (a.face == FACE_TOP).any() and (a.prism >= 0).mean() > 0.05 and a.ground.any()
    assert np.isinf(a.s).any()  # some rays meet nothing


def _junction(town: Town) -> tuple[float, float]:
    """The road junction nearest the town's centre (buildings stand around it)."""
    return float(town.road_x[np.abs(town.road_x).argmin()]), float(town.road_y[np.abs(town.road_y).argmin()])


def test_cast_fans_per_ray_slopes_and_empty_world() -> None:
    rng = np.random.default_rng(4)
    town = Town(2)
    origin = np.array([*_junction(town), 1.6])
    azimuth = np.linspace(-np.pi, np.pi, 300, endpoint=False)
    slope = rng.uniform(-0.4, 0.3, (300, 17))  # [A, K] slopes
    a = cast_fans(origin, azimuth, slope, town.static, 120.0, "numpy")
    assert _hits_equal(a, cast_fans(origin, azimuth, slope, town.static, 120.0, "warp"))
    assert (a.prism >= 0).any()
    empty = town.static.select(np.zeros(len(town.static), bool))
    e = cast_fans(origin, azimuth, slope, empty, 120.0, "warp")
    assert _hits_equal(e, cast_fans(origin, azimuth, slope, empty, 120.0, "numpy")) and (e.prism < 0).all()
    with pytest.raises(ValueError, match="renderer"):
        cast_fans(origin, azimuth, slope, empty, 120.0, "cuda")


def test_ground_tables_match_town_ground() -> None:
    town = Town(1)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-400, 400, 50_000), rng.uniform(-400, 400, 50_000)
    code = GroundTables.of(town).code(x, y)
    g = town.ground(x, y)
    assert np.array_equal(code & 3, g.surface) and np.array_equal((code >> 2) & 3, g.paint)
    assert len(np.unique(g.surface)) == 4 and (g.paint > 0).any()


def _street_view(seed: int) -> tuple[Town, Prisms, np.ndarray, np.ndarray, np.ndarray]:
    """A town, its static prisms plus two cars in front of an ego at a junction, colours, styles, ego pose."""
    town = Town(seed)
    x, y = _junction(town)
    ego = pose_matrix(np.array([x + 2.0, y - 30.0]), np.pi / 2)
    cars = Prisms(center=(ego @ np.array([[9.0, 0.5, 0, 1], [16.0, -3.0, 0, 1]]).T)[:2].T,
                  half=np.array([[2.3, 0.95], [2.3, 0.95]]), yaw=np.full(2, np.pi / 2), z0=np.zeros(2),
                  z1=np.full(2, 1.6), kind=np.zeros(2, np.int64))
    prisms = Prisms.concat([town.static, cars])
    rgb_s, _, style_s = mat.static_appearance(town.static.kind, np.random.default_rng(1))
    rgb = np.vstack([rgb_s, [[200.0, 30.0, 30.0], [60.0, 70.0, 160.0]]])
    style = np.concatenate([style_s, [mat.STYLE_VEHICLE, mat.STYLE_VEHICLE]])
    return town, prisms, rgb, style, ego


@pytest.mark.parametrize("size", [(352, 192), (61, 37)])
def test_render_cameras_backends_agree_bit_for_bit(size: tuple[int, int]) -> None:
    town, prisms, rgb, style, ego = _street_view(3)
    cfg = CameraConfig(*size)
    k, cam2ego = camera_rig(cfg)
    rays = CameraRays.of(k, cfg)
    img_n, depth_n = render_cameras(town, prisms, rgb, style, ego, k, cam2ego, cfg, "numpy", rays)
    img_w, depth_w = render_cameras(town, prisms, rgb, style, ego, k, cam2ego, cfg, "warp", rays)
    assert img_n.shape == img_w.shape == (6, cfg.height, cfg.width, 3) and depth_w.dtype == np.float32
    assert np.array_equal(img_n, img_w)
    assert np.array_equal(depth_n, depth_w)  # inf where nothing is hit, on both
    # the views cover sky, ground and prisms, and the glass colour (windows / car glass) occurs
    assert np.isinf(depth_n).any() and np.isfinite(depth_n).mean() > 0.3
    assert (img_n == mat.GLASS_RGB.astype(np.uint8)).all(axis=-1).any()


def test_render_sweep_backends_agree_bit_for_bit() -> None:
    town, prisms, _, _, ego = _street_view(5)
    pose = ego.copy()
    pose[2, 3] = 1.84
    intensity = np.linspace(10.0, 120.0, len(prisms))
    pts_n, hit_n = render_sweep(town, prisms, intensity, pose, np.random.default_rng(9), LidarConfig(), "numpy")
    pts_w, hit_w = render_sweep(town, prisms, intensity, pose, np.random.default_rng(9), LidarConfig(), "warp")
    assert pts_n.dtype == pts_w.dtype == np.float32 and pts_n.shape[0] > 20_000
    assert np.array_equal(pts_n, pts_w) and np.array_equal(hit_n, hit_w)
    assert (hit_n < 0).any() and (hit_n >= 0).any() and len(np.unique(pts_n[:, 3])) > 20


def test_scenes_are_identical_across_backends() -> None:
    a = render_scene(6, dataclasses.replace(SMALL, renderer="numpy"))
    b = render_scene(6, dataclasses.replace(SMALL, renderer="warp"))
    assert a.frame_sweeps == b.frame_sweeps and sorted(a.sweeps) == sorted(b.sweeps)
    for n in a.sweeps:
        assert np.array_equal(a.sweeps[n].points, b.sweeps[n].points)
    for sa, sb in zip(a.samples(), b.samples()):
        assert sa == sb


def test_renderer_is_validated_and_outside_the_cache_key(tmp_path) -> None:
    with pytest.raises(ValueError, match="renderer"):
        SceneConfig(renderer="gpu")
    assert "renderer" not in SMALL.cache_key_fields()
    assert SMALL.cache_key_fields() == dataclasses.replace(SMALL, renderer="numpy").cache_key_fields()
    cfg = dataclasses.replace(SMALL, num_frames=1)
    written = ProceduralDataset(tmp_path, num_scenes=1, config=dataclasses.replace(cfg, renderer="numpy"))
    written.prepare()
    read = ProceduralDataset(tmp_path, num_scenes=1, config=dataclasses.replace(cfg, renderer="warp"))
    assert read[0] == written[0]  # a cache written by one backend serves the other
    other = ProceduralDataset(tmp_path, num_scenes=1, config=dataclasses.replace(cfg, annotation_range=30.0))
    with pytest.raises(ValueError, match="different SceneConfig"):
        other[0]


def test_bench_times_every_part_and_restores_the_renderer() -> None:
    from unilion.bench import bench_world_render as bench
    from unilion.data.world import scene as scene_module

    before = scene_module.render_cameras
    cfg = dataclasses.replace(SMALL, renderer="warp")
    times = bench.time_scene(cfg, seed=2)
    assert scene_module.render_cameras is before  # the timers are removed again
    assert set(times) == {"total", *bench.PARTS}
    assert all(times[p] > 0 for p in bench.PARTS[:-1])
    assert times["other"] >= 0 and abs(sum(times[p] for p in bench.PARTS) - times["total"]) < 1e-9
    table = bench.markdown({"warp": {"frame": [times], "scene": [times]}}, cfg.num_frames, "0.00 0.00 0.00")
    assert table.count("| warp |") == 2 and "1.00x" in table
