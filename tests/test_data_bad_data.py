"""Bad data (issue 6 item 6): corrupt / truncated point files, missing images, NaN poses and unknown classes raise
an error naming the file and the sample, on the tiny nuScenes fixture and on a corrupted procedural cache;
``on_error="skip"`` logs and skips them; a frame with no points is valid data all the way to a batch."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from unilion.data.augment import AugmentConfig
from unilion.data.augment_image import ImageAugConfig
from unilion.data.classes import DETECTION_CLASSES
from unilion.data.collate import collate
from unilion.data.dataset import DrivingDataset, FrameRequest
from unilion.data.errors import SampleDataError
from unilion.data.samplers import ClassBalancedSampler, SequenceBatchSampler
from unilion.data.world import cache
from unilion.data.world.camera import CameraConfig
from unilion.data.world.lidar import LidarConfig
from unilion.data.world.scene import SceneConfig
from unilion.data.world.source import ProceduralDataset

SMALL = AugmentConfig(image=ImageAugConfig(final_size=(24, 40)))
FAST = AugmentConfig(bev=None, image=ImageAugConfig(final_size=(24, 40)))  # skip tests: no BEV resampling
# 10 sweeps, so frame 1's point cloud uses a sweep stored in frame 0's file
CFG = SceneConfig(num_frames=3, num_sweeps=10, camera=CameraConfig(32, 18),
                  lidar=LidarConfig(beams=8, azimuth_steps=120))


# ------------------------------------------------------------------------------------------------- nuScenes
@pytest.fixture
def tiny(tmp_path):
    pytest.importorskip("nuscenes")
    from nuscenes_fixture import write_tiny_nuscenes

    return write_tiny_nuscenes(tmp_path / "ns")


def _source(tiny, **kwargs):
    from unilion.data.nuscenes_loader import NuScenesSource

    return NuScenesSource(tiny.root, tiny.version, **kwargs)


def _sd(source, index: int, channel: str) -> dict:
    rec = source.nusc.get("sample", source.sample_token(index))
    return source.nusc.get("sample_data", rec["data"][channel])


def _edit_table(tiny, table: str, token: str, **changes) -> None:
    path = Path(tiny.root) / tiny.version / f"{table}.json"
    rows = json.loads(path.read_text())
    row = next(r for r in rows if r["token"] == token)
    row.update(changes)
    path.write_text(json.dumps(rows))  # NaN is written as the JSON extension NaN, which json.load reads


def test_nuscenes_corrupt_point_files(tiny):
    from unilion.data.nuscenes_loader import NuScenesDataError

    source = _source(tiny)
    token = source.sample_token(2)
    key = Path(tiny.root) / _sd(source, 2, "LIDAR_TOP")["filename"]
    raw = key.read_bytes()
    key.write_bytes(raw[:-2])  # not even whole float32s
    with pytest.raises(NuScenesDataError, match=f"{key.name}.*truncated.*{token}") as err:
        source[2]
    assert err.value.path == str(key) and err.value.sample == token
    key.write_bytes(raw)
    # a sweep (not the key file) with a NaN coordinate, then with garbage of the right size
    sweep_sd = source.nusc.get("sample_data", _sd(source, 2, "LIDAR_TOP")["prev"])
    sweep = Path(tiny.root) / sweep_sd["filename"]
    pts = np.fromfile(sweep, np.float32).reshape(-1, 5)
    bad = pts.copy()
    bad[3, 1] = np.nan
    bad.tofile(sweep)
    with pytest.raises(NuScenesDataError, match=f"{sweep.name}.*corrupt.*{token}"):
        source[2]
    np.full(pts.shape, 3.0e33, np.float32).tofile(sweep)
    with pytest.raises(NuScenesDataError, match=f"{sweep.name}.*corrupt.*{token}"):
        source[2]
    sweep.unlink()
    with pytest.raises(NuScenesDataError, match=f"{sweep.name}.*{token}"):
        source[2]


def test_nuscenes_missing_or_corrupt_image(tiny):
    from unilion.data.nuscenes_loader import NuScenesDataError

    source = _source(tiny)
    token = source.sample_token(3)
    image = Path(tiny.root) / _sd(source, 3, "CAM_FRONT_LEFT")["filename"]
    image.write_bytes(image.read_bytes()[:40])
    with pytest.raises(NuScenesDataError, match=f"{image.name}.*CAM_FRONT_LEFT.*{token}"):
        source[3]
    image.unlink()
    with pytest.raises(NuScenesDataError, match=f"{image.name}.*CAM_FRONT_LEFT.*{token}"):
        source[3]
    assert source[4].validate().images.shape[0] == 6  # only that sample is affected
    _source(tiny, load_images=False, nusc=source.nusc)[3].validate()  # LiDAR-only reading never opens it


@pytest.mark.parametrize("table, channel, field", [("ego_pose", "LIDAR_TOP", "translation"),
                                                   ("calibrated_sensor", "CAM_BACK", "rotation"),
                                                   ("ego_pose", "CAM_FRONT", "rotation")])
def test_nuscenes_nan_pose(tiny, table, channel, field):
    from unilion.data.nuscenes_loader import NuScenesDataError

    source = _source(tiny)
    sd = _sd(source, 5, channel)
    record = sd["ego_pose_token" if table == "ego_pose" else "calibrated_sensor_token"]
    value = list(source.nusc.get(table, record)[field])
    value[1] = float("nan")
    _edit_table(tiny, table, record, **{field: value})
    source = _source(tiny)
    token = source.sample_token(5)
    with pytest.raises(NuScenesDataError, match=f"{table}.json.*{record}.*NaN.*{token}"):
        source[5]


def test_nuscenes_nan_in_a_future_pose_is_caught(tiny):
    from unilion.data.nuscenes_loader import NuScenesDataError

    source = _source(tiny)
    record = _sd(source, 4, "LIDAR_TOP")["ego_pose_token"]
    _edit_table(tiny, "ego_pose", record, translation=[float("nan"), 0.0, 0.0])
    source = _source(tiny)
    # frame 2 looks 6 key frames ahead: frame 4's pose is part of its ego future
    with pytest.raises(NuScenesDataError, match=f"ego_pose.json.*{source.sample_token(2)}"):
        source[2]


def test_nuscenes_unknown_and_ignored_categories(tiny):
    from unilion.data.nuscenes_loader import NuScenesDataError

    source = _source(tiny)
    labels = source.class_labels(1)
    cat = next(c for c in source.nusc.category if c["name"] == "vehicle.car")
    _edit_table(tiny, "category", cat["token"], name="animal")  # a known nuScenes category, not detected
    source = _source(tiny)
    assert len(source[1].labels) == len(labels) - np.sum(labels == DETECTION_CLASSES.index("car"))
    _edit_table(tiny, "category", cat["token"], name="vehicle.hovercraft")
    source = _source(tiny)
    token = source.sample_token(1)
    with pytest.raises(NuScenesDataError, match=f"category.json.*vehicle.hovercraft.*{token}"):
        source[1]
    with pytest.raises(NuScenesDataError, match="vehicle.hovercraft"):
        source.class_labels(1)


def test_nuscenes_skip_logs_and_substitutes(tiny, caplog):
    source = _source(tiny)
    # (a key LiDAR file is a sweep of the next frames too: corrupt an image, which only frame 1 reads)
    key = Path(tiny.root) / _sd(source, 1, "CAM_FRONT")["filename"]
    key.write_bytes(key.read_bytes()[:100])
    last = Path(tiny.root) / _sd(source, 7, "CAM_BACK")["filename"]  # last frame of scene-0001
    last.unlink()
    with pytest.raises(SampleDataError):
        DrivingDataset(source, FAST)[1]
    ds = DrivingDataset(source, FAST, on_error="skip")
    with caplog.at_level(logging.WARNING, logger="unilion.data.dataset"):
        item = ds[1]
    assert item.index == 2 and item.frame.sample.frame_index == 2
    assert any(key.name in r.getMessage() and source.sample_token(1) in r.getMessage() for r in caplog.records)
    assert ds[0].index == 0
    # within the scene a substitute keeps the sequence going; from the next scene it restarts it
    assert ds[FrameRequest(1, 0, False)].sequence_start is False
    sub = ds[FrameRequest(7, 0, False)]
    assert sub.index == 8 and sub.frame.sample.scene_id == "scene-0002" and sub.sequence_start is True
    loader = torch.utils.data.DataLoader(ds, batch_sampler=SequenceBatchSampler(ds, 2, shuffle=False),
                                         collate_fn=collate)
    batches = list(loader)
    assert len(batches) == 8 and all(torch.isfinite(b.points).all() for b in batches)
    assert [b.indices.tolist() for b in batches[:3]] == [[0, 8], [2, 9], [2, 10]]


def test_nuscenes_skip_in_the_class_balanced_sampler(tiny):
    source = _source(tiny)
    cat = next(c for c in source.nusc.category if c["name"] == "vehicle.car")
    _edit_table(tiny, "category", cat["token"], name="vehicle.hovercraft")
    ds = DrivingDataset(_source(tiny), on_error="skip")
    sampler = ClassBalancedSampler(ds)  # scene-0001 has a car in every frame: all its frames are bad
    drawn = set(sampler)
    assert not len(sampler.class_indices[0]) and drawn and drawn <= set(range(8, 16))
    assert ds[0].index == 8


def test_nuscenes_frame_without_points(tiny):
    source = _source(tiny, max_sweeps=0)
    key = Path(tiny.root) / _sd(source, 3, "LIDAR_TOP")["filename"]
    key.write_bytes(b"")
    sample = source[3].validate()
    assert sample.points.shape == (0, 5) and len(sample.boxes)
    ds = DrivingDataset(source, SMALL)
    batch = collate([ds[2], ds[3], ds[4]])
    sizes = [len(ds[i].frame.sample.points) for i in (2, 3, 4)]
    assert sizes[1] == 0 and sizes[0] > 0 and batch.points.shape == (sum(sizes), 6)
    assert (batch.points[:, 0] != 1).all() and batch.box_mask[1].any()


# --------------------------------------------------------------------------------------- procedural cache
@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world")
    ProceduralDataset(root, "train", num_scenes=2, config=CFG).prepare()
    return root


@pytest.fixture
def world(pristine, tmp_path):
    """A fresh copy of the cache and a dataset over it; the first scene is the one the tests corrupt."""
    root = tmp_path / "world"
    shutil.copytree(pristine, root)
    ds = ProceduralDataset(root, "train", num_scenes=2, config=CFG)
    return root / ds.scene_ids[0], ds


def _rewrite_npz(path: Path, **changes) -> None:
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data.update(changes)
    np.savez(path, **data)


def _token(ds, k: int) -> str:
    return f"{ds.scene_ids[0]}_{k:03d}"


def test_cache_truncated_frame_files(world):
    folder, ds = world
    path = folder / "001.npz"
    raw = path.read_bytes()
    for cut in (len(raw) // 2, len(raw) - 30, 100):
        path.write_bytes(raw[:cut])
        with pytest.raises(cache.CacheDataError, match=f"001.npz.*{_token(ds, 1)}") as err:
            ProceduralDataset(folder.parent, "train", num_scenes=2, config=CFG)[1]
        assert err.value.path == str(path) and err.value.sample == _token(ds, 1)
    path.write_bytes(raw)
    # frame 1's points need a sweep stored in frame 0's file: the error names that file and frame 1
    (folder / "000.npz").write_bytes((folder / "000.npz").read_bytes()[:5000])
    with pytest.raises(cache.CacheDataError, match=f"000.npz.*{_token(ds, 1)}"):
        ds[1]
    with pytest.raises(cache.CacheDataError, match=f"000.npz.*{_token(ds, 0)}"):
        ds.class_labels(0)
    ds[2].validate()


def test_cache_corrupt_points(world):
    folder, ds = world
    path = folder / "002.npz"
    with np.load(path) as z:
        points = z["sweep_points"].copy()
    points[7, 2] = np.inf
    _rewrite_npz(path, sweep_points=points)
    with pytest.raises(cache.CacheDataError, match=f"002.npz.*corrupt LiDAR points.*{_token(ds, 2)}"):
        ds[2]
    points[7, 2] = 4.0e12
    _rewrite_npz(path, sweep_points=points)
    with pytest.raises(cache.CacheDataError, match="corrupt LiDAR points"):
        ds[2]


def test_cache_missing_and_corrupt_images(world):
    folder, ds = world
    png = folder / "002_CAM_FRONT_RIGHT.png"
    data = png.read_bytes()
    png.write_bytes(data[:-30])
    with pytest.raises(cache.CacheDataError, match=f"002_CAM_FRONT_RIGHT.png.*truncated.*{_token(ds, 2)}"):
        ds[2]
    png.unlink()
    with pytest.raises(cache.CacheDataError, match=f"002_CAM_FRONT_RIGHT.png: missing image.*{_token(ds, 2)}"):
        ds[2]


@pytest.mark.parametrize("name", ["ego2global", "cam2ego", "sweep_lidar2global"])
def test_cache_nan_pose(world, name):
    folder, ds = world
    path = folder / "001.npz"
    with np.load(path) as z:
        pose = z[name].copy()
    pose.reshape(-1)[3] = np.nan
    _rewrite_npz(path, **{name: pose})
    with pytest.raises(cache.CacheDataError, match=f"001.npz.*{name}.*{_token(ds, 1)}.*NaN"):
        ds[1]


def test_cache_unknown_class(world):
    folder, ds = world
    meta_path = folder / "scene.json"
    meta = json.loads(meta_path.read_text())
    fresh = ds[0]
    assert meta["classes"] == list(DETECTION_CLASSES)
    # another class order is remapped by name
    meta["classes"] = list(reversed(DETECTION_CLASSES))
    meta_path.write_text(json.dumps(meta))
    flipped = ProceduralDataset(folder.parent, "train", num_scenes=2, config=CFG)
    np.testing.assert_array_equal(flipped[0].labels, len(DETECTION_CLASSES) - 1 - fresh.labels)
    np.testing.assert_array_equal(flipped.class_labels(0), len(DETECTION_CLASSES) - 1 - fresh.labels)
    # a name that is not a detection class
    meta["classes"] = ["hovercraft" if c == "car" else c for c in DETECTION_CLASSES]
    meta_path.write_text(json.dumps(meta))
    bad = ProceduralDataset(folder.parent, "train", num_scenes=2, config=CFG)
    with pytest.raises(cache.CacheDataError, match=f"000.npz.*unknown class.*hovercraft.*{_token(ds, 0)}"):
        bad[0]
    with pytest.raises(cache.CacheDataError, match="hovercraft"):
        bad.class_labels(0)
    # a label past the class table
    meta["classes"] = list(DETECTION_CLASSES)
    meta_path.write_text(json.dumps(meta))
    labels = fresh.labels.copy()
    labels[0] = 42
    _rewrite_npz(folder / "000.npz", labels=labels)
    with pytest.raises(cache.CacheDataError, match=f"000.npz.*labels.*{_token(ds, 0)}"):
        ProceduralDataset(folder.parent, "train", num_scenes=2, config=CFG)[0]


def test_cache_skip_yields_valid_batches(world, caplog):
    folder, ds = world
    (folder / "001_CAM_BACK.png").unlink()
    (folder / "002.npz").write_bytes(b"PK\x03\x04 not a zip any more")
    with pytest.raises(SampleDataError):
        DrivingDataset(ds, FAST)[1]
    dataset = DrivingDataset(ds, FAST, on_error="skip")
    with caplog.at_level(logging.WARNING, logger="unilion.data.dataset"):
        items = [dataset[i] for i in range(len(dataset))]
    assert [it.index for it in items] == [0, 3, 3, 3, 4, 5]
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "001_CAM_BACK.png" in messages and _token(ds, 1) in messages
    assert "002.npz" in messages and _token(ds, 2) in messages
    assert sum("skipping" in r.getMessage() for r in caplog.records) == 2  # each bad index logged once
    for it in items:
        it.frame.sample.validate()
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=SequenceBatchSampler(dataset, 2, shuffle=False),
                                         collate_fn=collate)
    batches = list(loader)
    assert [b.indices.tolist() for b in batches] == [[0, 3], [3, 4], [3, 5]]
    # frames 1 and 2 of scene 0 are replaced by frame 0 of scene 1: each restarts the slot's sequence
    assert [b.sequence_start.tolist() for b in batches] == [[True, True], [True, False], [True, False]]
    assert all(b.images.shape == (2, 6, 3, 24, 40) for b in batches)


def test_skip_gives_up_after_max_skips(world):
    folder, ds = world
    for k in range(3):
        (folder / f"{k:03d}_CAM_FRONT.png").unlink()
    with pytest.raises(SampleDataError, match="no loadable sample"):
        DrivingDataset(ds, FAST, on_error="skip", max_skips=2)[0]
    assert DrivingDataset(ds, FAST, on_error="skip", max_skips=3)[0].index == 3
    with pytest.raises(ValueError, match="on_error"):
        DrivingDataset(ds, on_error="ignore")


def test_procedural_frame_without_points(tmp_path):
    cfg = SceneConfig(num_frames=2, num_sweeps=1, camera=CameraConfig(32, 18),
                      lidar=LidarConfig(beams=8, azimuth_steps=120, dropout=1.0))  # every return dropped
    fresh = ProceduralDataset(None, "val", num_scenes=1, config=cfg)
    cached = ProceduralDataset(tmp_path, "val", num_scenes=1, config=cfg)
    assert cached[1] == fresh[1] and cached[1].validate().points.shape == (0, 5)
    assert len(fresh[1].boxes) and not fresh[1].num_lidar_points.any()
    ds = DrivingDataset(cached, SMALL)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=SequenceBatchSampler(ds, 1, shuffle=False),
                                         collate_fn=collate)
    batches = list(loader)
    assert len(batches) == 2
    for b in batches:
        assert b.points.shape == (0, 6) and b.points.dtype == torch.float32
        assert b.box_mask.any() and b.images.shape == (1, 6, 3, 24, 40) and torch.isfinite(b.boxes).all()
