"""The nuScenes loader on a tiny dataset written in nuScenes format and read through the real devkit.

Expected values come from the fixture's closed-form ground truth (ego path, landmarks, tracks), not from the
devkit, so a wrong transform, sweep chain or future shows up as a mismatch.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuscenes")

from nuscenes_fixture import (  # noqa: E402
    CAMERAS, KEY_DT_US, KEY_FRAMES, NUM_LANDMARKS, SWEEPS_BEFORE_FIRST, TinyNuScenes, write_tiny_nuscenes)

from unilion.data.boxes import points_in_boxes  # noqa: E402
from unilion.data.classes import (  # noqa: E402
    COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT, DETECTION_CLASSES, MAP_CLASSES, NUSCENES_CATEGORY_TO_CLASS)
from unilion.data.grids import MAP_GRID  # noqa: E402
from unilion.data.nuscenes_loader import NuScenesDataError, NuScenesSource  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinyNuScenes:
    return write_tiny_nuscenes(tmp_path_factory.mktemp("nuscenes"), map_expansion=True)


@pytest.fixture(scope="module")
def source(tiny: TinyNuScenes) -> NuScenesSource:
    return NuScenesSource(tiny.root, tiny.version)


def _index(source: NuScenesSource, scene: str, frame: int) -> int:
    return next(i for i in range(len(source))
                if source.frame_info(i).scene_id == scene and source.frame_info(i).frame_index == frame)


def _global2lidar(tiny: TinyNuScenes, scene: int, t: float) -> np.ndarray:
    return np.linalg.inv(tiny.scenes[scene].ego2global(t) @ tiny.lidar2ego)


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]


def test_index_and_metadata(tiny, source):
    assert len(source) == 2 * KEY_FRAMES
    for i in range(len(source)):
        info = source.frame_info(i)
        scene = 0 if info.scene_id == "scene-0001" else 1
        assert source.sample_token(i) == tiny.sample_tokens[info.scene_id][info.frame_index]
        assert info.timestamp == tiny.scenes[scene].t0_us + info.frame_index * KEY_DT_US
    assert [source.frame_info(i).frame_index for i in range(KEY_FRAMES)] == list(range(KEY_FRAMES))
    sample = source[_index(source, "scene-0001", 4)].validate()
    assert (sample.scene_id, sample.frame_index) == ("scene-0001", 4)
    assert sample.prev_token == tiny.sample_tokens["scene-0001"][3]
    assert sample.next_token == tiny.sample_tokens["scene-0001"][5]
    np.testing.assert_array_equal(source.class_labels(_index(source, "scene-0001", 4)), sample.labels)


def test_split_by_scene_names(tiny, source):
    only = NuScenesSource(tiny.root, tiny.version, split=["scene-0002"], nusc=source.nusc)
    assert len(only) == KEY_FRAMES and {only.frame_info(i).scene_id for i in range(len(only))} == {"scene-0002"}
    with pytest.raises(ValueError, match="none of its scenes"):
        NuScenesSource(tiny.root, tiny.version, split="mini_val", nusc=only.nusc)


@pytest.mark.parametrize("frame, sweeps", [(0, SWEEPS_BEFORE_FIRST), (1, 10), (5, 10)])
def test_point_counts_and_sweep_times(tiny, source, frame, sweeps):
    sample = source[_index(source, "scene-0001", frame)]
    spec = tiny.scenes[0]
    def box_points(k: int) -> int:
        return sum(tr.num_lidar_pts for tr in spec.tracks if tr.frames[0] <= k <= tr.frames[1])

    key_count = NUM_LANDMARKS + box_points(frame) + 2
    # every sweep keeps its landmarks and loses its two points inside the 1 m square; the 10th sweep back is
    # the previous key frame's, with its box points
    previous_key = box_points(frame - 1) if frame and sweeps == 10 else 0
    assert sample.points.shape == (key_count + sweeps * NUM_LANDMARKS + previous_key, 5)
    dt = np.unique(np.round(sample.points[:, 4], 6))
    np.testing.assert_allclose(dt, 0.05 * np.arange(sweeps + 1), atol=1e-6)
    assert (sample.points[sample.points[:, 4] == 0].shape[0]) == key_count
    close = sample.points[:, 3] == 250
    assert close.sum() == 2 and (sample.points[close, 4] == 0).all()


def test_source_with_fewer_sweeps(tiny, source):
    few = NuScenesSource(tiny.root, tiny.version, max_sweeps=2, nusc=source.nusc)
    sample = few[_index(few, "scene-0001", 3)]
    assert np.unique(np.round(sample.points[:, 4], 6)).tolist() == pytest.approx([0.0, 0.05, 0.1])
    with pytest.raises(ValueError, match="max_sweeps"):
        NuScenesSource(tiny.root, tiny.version, max_sweeps=11, nusc=source.nusc)


@pytest.mark.parametrize("scene_name, frame", [("scene-0001", 0), ("scene-0001", 5), ("scene-0002", 3)])
def test_sweep_points_land_on_the_landmarks(tiny, source, scene_name, frame):
    """A landmark seen by every sweep lands at its key-frame LiDAR position, whichever sweep it came from."""
    scene = 0 if scene_name == "scene-0001" else 1
    sample = source[_index(source, scene_name, frame)]
    expected = _apply(_global2lidar(tiny, scene, TinyNuScenes.key_time(frame)), tiny.landmarks)
    landmark = sample.points[:, 3] < NUM_LANDMARKS
    got = sample.points[landmark]
    np.testing.assert_allclose(got[:, :3], expected[got[:, 3].astype(int)], atol=2e-3)
    # the ego moves 0.2 m between sweeps, so an untransformed sweep could not pass the check above
    assert len(np.unique(np.round(got[:, 4], 6))) > 1


def test_boxes_in_lidar_frame(tiny, source):
    for scene, spec in enumerate(tiny.scenes):
        for frame in (0, 3, 7):
            sample = source[_index(source, spec.name, frame)]
            t = TinyNuScenes.key_time(frame)
            g2l = _global2lidar(tiny, scene, t)
            kept = [(j, tr) for j, tr in enumerate(spec.tracks)
                    if tr.frames[0] <= frame <= tr.frames[1] and tr.category in NUSCENES_CATEGORY_TO_CLASS]
            assert sample.boxes.shape == (len(kept), 9)
            for m, (j, tr) in enumerate(kept):
                box = sample.boxes[m].astype(np.float64)
                np.testing.assert_allclose(box[:3], _apply(g2l, tr.center(t)), atol=1e-4)
                np.testing.assert_allclose(box[3:6], tr.size, atol=1e-6)
                heading = g2l[:3, :3] @ [math.cos(tr.yaw), math.sin(tr.yaw), 0.0]
                assert math.isclose(math.remainder(box[6] - math.atan2(heading[1], heading[0]), 2 * math.pi), 0.0,
                                    abs_tol=1e-5)
                velocity = (g2l[:3, :3] @ [*tr.velocity, 0.0])[:2]
                if tr.frames[0] == tr.frames[1]:
                    velocity = np.zeros(2)  # single annotation: devkit gives NaN
                np.testing.assert_allclose(box[7:9], velocity, atol=1e-4)
                assert DETECTION_CLASSES[sample.labels[m]] == NUSCENES_CATEGORY_TO_CLASS[tr.category]
                assert sample.num_lidar_points[m] == tr.num_lidar_pts
                # the points the fixture put inside this object's box are inside the loaded box
                own = sample.points[(sample.points[:, 3] == 100 + j) & (sample.points[:, 4] == 0)]
                assert len(own) == tr.num_lidar_pts
                assert points_in_boxes(own, sample.boxes[m:m + 1], margin=1e-3).all()
                others = sample.points[(sample.points[:, 3] != 100 + j) & (sample.points[:, 4] == 0)]
                assert not points_in_boxes(others, sample.boxes[m:m + 1]).any()


def test_instance_ids_follow_objects(tiny, source):
    ids = {}
    for frame in range(KEY_FRAMES):
        sample = source[_index(source, "scene-0001", frame)]
        labels = [DETECTION_CLASSES[x] for x in sample.labels]
        ids.setdefault("car", set()).add(int(sample.instance_ids[labels.index("car")]))
        assert len(set(sample.instance_ids.tolist())) == len(sample.instance_ids)
    assert len(ids["car"]) == 1
    other = source[_index(source, "scene-0002", 0)]
    assert not set(other.instance_ids.tolist()) & ids["car"]


def test_valid_flag_drops_boxes_without_returns(tiny, source):
    strict = NuScenesSource(tiny.root, tiny.version, use_valid_flag=True, nusc=source.nusc)
    i = _index(source, "scene-0001", 1)
    assert "bus" in [DETECTION_CLASSES[x] for x in source[i].labels]
    assert "bus" not in [DETECTION_CLASSES[x] for x in strict[i].labels]
    assert len(strict.class_labels(i)) == len(source.class_labels(i)) - 1


def test_agent_futures(tiny, source):
    spec = tiny.scenes[0]
    for frame in (0, 2, 4):
        sample = source[_index(source, spec.name, frame)]
        t = TinyNuScenes.key_time(frame)
        g2l = _global2lidar(tiny, 0, t)
        kept = [tr for tr in spec.tracks if tr.frames[0] <= frame <= tr.frames[1]
                and tr.category in NUSCENES_CATEGORY_TO_CLASS]
        for m, tr in enumerate(kept):
            now = _apply(g2l, tr.center(t))[:2]
            for k in range(6):
                f = frame + k + 1
                valid = f <= min(tr.frames[1], KEY_FRAMES - 1)
                assert sample.agent_future_mask[m, k] == valid, (tr.category, frame, k)
                if valid:
                    want = _apply(g2l, tr.center(TinyNuScenes.key_time(f)))[:2] - now
                    np.testing.assert_allclose(sample.agent_future[m, k], want, atol=1e-4)
                else:
                    assert (sample.agent_future[m, k] == 0).all()
    ped = source[_index(source, spec.name, 2)]
    m = [DETECTION_CLASSES[x] for x in ped.labels].index("pedestrian")
    assert ped.agent_future_mask[m].tolist() == [True, True, True, False, False, False]


def test_ego_future_and_command(tiny, source):
    commands = {}
    for scene, spec in enumerate(tiny.scenes):
        for frame in range(KEY_FRAMES):
            sample = source[_index(source, spec.name, frame)]
            t = TinyNuScenes.key_time(frame)
            g2l = _global2lidar(tiny, scene, t)
            steps = min(6, KEY_FRAMES - 1 - frame)
            assert sample.ego_future_mask.tolist() == [k < steps for k in range(6)]
            for k in range(steps):
                origin = (spec.ego2global(TinyNuScenes.key_time(frame + k + 1)) @ tiny.lidar2ego)[:3, 3]
                np.testing.assert_allclose(sample.ego_future[k], _apply(g2l, origin)[:2], atol=1e-4)
            # LiDAR +x is to the right: the last valid step's lateral offset decides (VAD)
            lateral = sample.ego_future[steps - 1, 0] if steps else 0.0
            want = COMMAND_RIGHT if lateral >= 2 else COMMAND_LEFT if lateral <= -2 else COMMAND_STRAIGHT
            assert sample.command == want
            commands[(spec.name, frame)] = sample.command
    assert commands[("scene-0001", 0)] == COMMAND_STRAIGHT
    assert commands[("scene-0001", 2)] == COMMAND_RIGHT
    assert commands[("scene-0002", 0)] == COMMAND_LEFT
    # the forward axis of the LiDAR is +y: a straight drive moves the ego along +y
    first = source[_index(source, "scene-0001", 0)]
    assert first.ego_future[0, 1] == pytest.approx(2.0, abs=1e-3) and abs(first.ego_future[0, 0]) < 1e-3


def test_cameras(tiny, source):
    frame = 2
    sample = source[_index(source, "scene-0001", frame)]
    spec = tiny.scenes[0]
    assert sample.images.shape == (6, 54, 96, 3) and sample.images.dtype == np.uint8
    for c, name in enumerate(CAMERAS):
        np.testing.assert_allclose(sample.cam_intrinsics[c], tiny.intrinsics)
        np.testing.assert_allclose(sample.cam2ego[c], tiny.cam2ego[name], atol=1e-9)
        ts = spec.t0_us + frame * KEY_DT_US + TinyNuScenes.camera_offset_us(c)
        assert sample.cam_timestamps[c] == ts
        np.testing.assert_allclose(sample.cam_ego2global[c], spec.ego2global((ts - spec.t0_us) * 1e-6), atol=1e-9)
        assert abs(int(sample.images[c, ..., 0].mean()) - 40 * c) <= 3  # JPEG keeps the camera's red level
        assert abs(int(sample.images[c, ..., 1].mean()) - 30 * frame) <= 3
    # a landmark in front of the front camera projects where the closed-form geometry says
    lidar2img = sample.lidar2img()[0]
    g2cam = np.linalg.inv(spec.ego2global((sample.cam_timestamps[0] - spec.t0_us) * 1e-6) @ tiny.cam2ego["CAM_FRONT"])
    cam = _apply(g2cam, tiny.landmarks)
    lid = _apply(_global2lidar(tiny, 0, TinyNuScenes.key_time(frame)), tiny.landmarks)
    proj = np.c_[lid, np.ones(len(lid))] @ lidar2img.T
    front = cam[:, 2] > 0.5
    pix = cam[front] @ tiny.intrinsics.T
    np.testing.assert_allclose(proj[front, :2] / proj[front, 2:3], pix[:, :2] / pix[:, 2:3], atol=1e-6)


def test_no_images(tiny, source):
    lidar_only = NuScenesSource(tiny.root, tiny.version, load_images=False, nusc=source.nusc)
    sample = lidar_only[0].validate()
    assert sample.images.shape == (6, 0, 0, 3)
    np.testing.assert_allclose(sample.cam_intrinsics, source[0].cam_intrinsics)


def _inside_polygon(points: np.ndarray, poly: np.ndarray, grow: float) -> np.ndarray:
    """bool [N]: point inside ``poly`` [K, 2] grown by ``grow`` metres (shrunk when negative)."""
    import shapely

    return shapely.contains_xy(shapely.Polygon(poly).buffer(grow, join_style="mitre"), points[:, 0], points[:, 1])


@pytest.mark.parametrize("frame", [0, 2])
def test_map_masks(tiny, source, frame):
    sample = source[_index(source, "scene-0001", frame)]
    assert sample.map_masks is not None and sample.map_masks.shape == (6, 200, 200)
    g2l = _global2lidar(tiny, 0, TinyNuScenes.key_time(frame))
    xs, ys = MAP_GRID.centers(0), MAP_GRID.centers(1)
    cx, cy = np.meshgrid(xs, ys)  # [iy, ix], as map_masks
    centers = np.stack([cx.ravel(), cy.ravel()], axis=1)
    for c, name in enumerate(MAP_CLASSES):
        if name == "divider":
            continue
        corners = tiny.map_polygons[name]
        local = _apply(g2l, np.c_[corners, np.zeros(4)])[:, :2]
        mask = sample.map_masks[c].ravel()
        # cells whose centres are 0.5 m inside / outside (the devkit rasterises with rounded vertices, half a
        # cell off the cell centres); a map with x and y swapped or a flipped axis fails both
        inner = _inside_polygon(centers, local, -0.5)
        outer = ~_inside_polygon(centers, local, 0.5)
        assert inner.sum() >= 2
        assert mask[inner].all(), name
        assert not mask[outer].any(), name
    # the divider is a line at x = -3 (first frame's LiDAR frame), y in [-15, 25]
    divider = sample.map_masks[MAP_CLASSES.index("divider")]
    line = _apply(g2l, np.c_[tiny.map_polygons["divider"], np.zeros(2)])[:, :2]
    mid = line.mean(axis=0)
    (ix, iy), inside = MAP_GRID.index(mid)
    assert inside and divider[iy - 1:iy + 2, ix - 1:ix + 2].any()
    assert divider.sum() < 400


def test_map_masks_absent_without_expansion(tiny, source, tmp_path):
    no_map = NuScenesSource(tiny.root, tiny.version, map_root=tmp_path, nusc=source.nusc)
    assert no_map[0].map_masks is None


def test_occupancy_when_present(tiny, source):
    for frame in (0, 3):
        sample = source[_index(source, "scene-0001", frame)]
        assert sample.occupancy.shape == (200, 200, 16) and sample.occupancy.dtype == np.uint8
        assert sample.occupancy[100 + frame, 60, 3] == 4
        assert (sample.occupancy[:, :, 0] == 11).all()
        assert sample.occupancy_camera_mask.dtype == np.bool_
        assert sample.occupancy_camera_mask[50:150, 50:150].all() and sample.occupancy_camera_mask.sum() == 100 * 100 * 16
    other = source[_index(source, "scene-0002", 0)].validate()
    assert other.occupancy is None and other.occupancy_camera_mask is None


def test_bad_files_name_the_file_and_sample(tmp_path):
    tiny = write_tiny_nuscenes(tmp_path / "bad")
    source = NuScenesSource(tiny.root, tiny.version)
    token = source.sample_token(1)
    rec = source.nusc.get("sample", token)
    lidar = Path(tiny.root) / source.nusc.get("sample_data", rec["data"]["LIDAR_TOP"])["filename"]
    raw = lidar.read_bytes()
    lidar.write_bytes(raw[:-4])
    with pytest.raises(NuScenesDataError, match=f"{lidar.name}.*truncated.*{token}"):
        source[1]
    lidar.write_bytes(raw)
    source[1]
    image = Path(tiny.root) / source.nusc.get("sample_data", rec["data"]["CAM_BACK"])["filename"]
    shutil.move(image, tmp_path / "moved.jpg")
    with pytest.raises(NuScenesDataError, match=f"{image.name}.*CAM_BACK.*{token}"):
        source[1]
