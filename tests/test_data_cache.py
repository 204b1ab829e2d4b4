"""The on-disk cache and the dataset source: exact round trip, splits, atomic files, errors naming the file."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from unilion.data.world import cache
from unilion.data.world.camera import CameraConfig
from unilion.data.world.png import decode_png, encode_png
from unilion.data.world.scene import SceneConfig, render_scene
from unilion.data.world.source import ProceduralDataset

CFG = SceneConfig(num_frames=3, num_sweeps=3, camera=CameraConfig(64, 36))


def test_png_round_trip_and_corruption() -> None:
    img = np.random.default_rng(0).integers(0, 256, (7, 11, 3)).astype(np.uint8)
    data = encode_png(img)
    assert np.array_equal(decode_png(data), img)
    with pytest.raises(ValueError, match="x.png: truncated"):
        decode_png(data[:-20], "x.png")
    broken = bytearray(data)
    broken[40] ^= 0xFF
    with pytest.raises(ValueError, match="x.png"):
        decode_png(bytes(broken), "x.png")


def test_round_trip_is_exact(tmp_path) -> None:
    scene = render_scene(7, CFG)
    cache.write_scene(tmp_path, scene, {"note": "test"}, "train")
    back = cache.read_scene(tmp_path, scene.scene_id)
    fresh = scene.samples()
    assert len(back) == len(fresh) and all(a == b for a, b in zip(back, fresh))
    for s in back:
        s.validate()
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]
    index = json.loads((tmp_path / "index.json").read_text())
    assert index["scenes"][scene.scene_id] == {"split": "train", "num_frames": 3}
    meta = cache.scene_meta(tmp_path, scene.scene_id)
    assert [f["sample_token"] for f in meta["frames"]] == [s.sample_token for s in fresh]


def test_optional_fields_round_trip(tmp_path) -> None:
    scene = render_scene(7, SceneConfig(num_frames=1, num_sweeps=0, camera=CameraConfig(32, 18)))
    scene.frames[0].map_masks = None
    scene.frames[0].occupancy = scene.frames[0].occupancy_camera_mask = None
    cache.write_scene(tmp_path, scene, {})
    s = cache.read_sample(tmp_path, scene.scene_id, 0)
    assert s.map_masks is None and s.occupancy is None and s == scene.sample(0)


def test_bad_files_name_themselves(tmp_path) -> None:
    scene = render_scene(8, SceneConfig(num_frames=2, num_sweeps=1, camera=CameraConfig(32, 18)))
    folder = cache.write_scene(tmp_path, scene, {})
    (folder / "001_CAM_BACK.png").unlink()
    with pytest.raises(ValueError, match="001_CAM_BACK.png: missing image"):
        cache.read_sample(tmp_path, scene.scene_id, 1)
    (folder / "000.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="000.npz"):
        cache.read_sample(tmp_path, scene.scene_id, 0)
    with pytest.raises(ValueError, match="not in the cache"):
        cache.read_sample(tmp_path, "world-9999999", 0)


def test_dataset_splits_and_cache(tmp_path) -> None:
    train = ProceduralDataset(tmp_path, "train", num_scenes=2, config=CFG)
    val = ProceduralDataset(tmp_path, "val", num_scenes=1, config=CFG)
    assert not set(train.scene_ids) & set(val.scene_ids)
    assert len(train) == 6 and train.locate(4) == (train.scene_ids[1], 1)
    in_memory = ProceduralDataset(None, "train", num_scenes=2, config=CFG)
    assert train[4] == in_memory[4] and train[4].scene_id == train.scene_ids[1]
    assert val[0].scene_id == val.scene_ids[0]
    assert np.array_equal(train.class_labels(4), in_memory[4].labels)
    assert np.array_equal(in_memory.class_labels(4), in_memory[4].labels)
    assert sorted(os.listdir(tmp_path)) == sorted(["index.json", train.scene_ids[1], val.scene_ids[0]])
    with pytest.raises(IndexError):
        train[6]
    other = ProceduralDataset(tmp_path, "train", num_scenes=2, config=SceneConfig(num_frames=3, num_sweeps=2,
                                                                                  camera=CameraConfig(64, 36)))
    with pytest.raises(ValueError, match="different SceneConfig"):
        other[4]
