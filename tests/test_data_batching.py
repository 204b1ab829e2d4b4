"""Dataset, collate and samplers."""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest
import torch

from data_synthetic import make_sample

from unilion.data.augment import AugmentConfig
from unilion.data.augment_image import ImageAugConfig
from unilion.data.collate import IMAGENET_MEAN, IMAGENET_STD, collate
from unilion.data.dataset import DrivingDataset, FrameRequest
from unilion.data.samplers import ClassBalancedSampler, SequenceBatchSampler, build_sequences

SMALL = AugmentConfig(image=ImageAugConfig(final_size=(24, 40)))


class ListSource:
    """Samples in a list (no metadata methods: the dataset falls back to loading)."""

    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


class MetaSource:
    """Metadata only: samplers must not load a sample."""

    def __init__(self, scenes: dict[str, list[int]], labels: dict[int, list[int]] | None = None):
        self.keys = [(scene, frame) for scene, frames in scenes.items() for frame in frames]
        self.labels = labels or {}

    def __len__(self):
        return len(self.keys)

    def locate(self, i):
        return self.keys[i]

    def class_labels(self, i):
        return np.asarray(self.labels.get(i, []), np.int64)

    def __getitem__(self, i):
        raise AssertionError("the sampler loaded a sample")


@pytest.fixture(scope="module")
def frames():
    out = [make_sample(s, scene_id=f"scene-{s // 3}", frame_index=s % 3, timestamp=1_000_000 + 500_000 * (s % 3))
           for s in range(6)]
    out[4] = dataclasses.replace(out[4], map_masks=None, occupancy=None, occupancy_camera_mask=None)
    out[5] = make_sample(5, num_boxes=0, scene_id="scene-1", frame_index=2)
    return out


def test_dataset_is_deterministic_per_epoch_and_index(frames):
    ds = DrivingDataset(ListSource(frames), SMALL, seed=3)
    a, b = ds[1], ds[1]
    np.testing.assert_array_equal(a.frame.bda, b.frame.bda)
    np.testing.assert_array_equal(a.frame.sample.points, b.frame.sample.points)
    assert (a.index, a.sequence, a.sequence_start) == (1, -1, True)
    assert not np.array_equal(ds[2].frame.bda, a.frame.bda)
    ds.set_epoch(1)
    assert not np.array_equal(ds[1].frame.bda, a.frame.bda)
    assert DrivingDataset(ListSource(frames), SMALL, seed=4)[1].frame.params != a.frame.params


def test_sequence_frames_share_one_draw(frames):
    ds = DrivingDataset(ListSource(frames), SMALL)
    first, second = ds[FrameRequest(0, 7, True)], ds[FrameRequest(1, 7, False)]
    assert first.frame.params == second.frame.params
    np.testing.assert_array_equal(first.frame.bda, second.frame.bda)
    assert (second.sequence, second.sequence_start) == (7, False)
    assert ds[FrameRequest(0, 8, True)].frame.params != first.frame.params
    # per-frame randomness still differs (point order)
    assert not np.array_equal(first.frame.sample.points[:5], ds[FrameRequest(0, 9, True)].frame.sample.points[:5])


def test_eval_dataset_is_unaugmented(frames):
    ds = DrivingDataset(ListSource(frames))
    item = ds[0]
    np.testing.assert_array_equal(item.frame.bda, np.eye(4))
    assert item.frame.sample.images.shape == (6, 256, 704, 3)


def test_collate_shapes_padding_and_values(frames):
    ds = DrivingDataset(ListSource(frames), SMALL)
    items = [ds[i] for i in (3, 4, 5)]
    batch = collate(items)
    samples = [it.frame.sample for it in items]
    counts = [len(s.points) for s in samples]
    assert batch.points.shape == (sum(counts), 6) and batch.points.dtype == torch.float32
    np.testing.assert_array_equal(batch.points[:, 0].numpy(), np.repeat([0, 1, 2], counts))
    np.testing.assert_array_equal(batch.points[counts[0]:counts[0] + counts[1], 1:].numpy(), samples[1].points)
    assert batch.images.shape == (3, 6, 3, 24, 40) and batch.images.dtype == torch.float32
    raw = samples[1].images[2, 5, 7]  # camera 2, row 5, column 7, RGB
    want = (raw - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    np.testing.assert_allclose(batch.images[1, 2, :, 5, 7].numpy(), want, rtol=1e-5)
    m = max(len(s.boxes) for s in samples)
    assert batch.boxes.shape == (3, m, 9) and batch.labels.shape == (3, m)
    assert batch.box_mask.sum(1).tolist() == [len(s.boxes) for s in samples]
    assert (batch.labels[2] == -1).all() and (batch.instance_ids[2] == -1).all() and not batch.box_mask[2].any()
    np.testing.assert_array_equal(batch.boxes[0, :len(samples[0].boxes)].numpy(), samples[0].boxes)
    assert batch.agent_future.shape == (3, m, 6, 2) and batch.agent_future_mask.shape == (3, m, 6)
    assert batch.map_valid.tolist() == [True, False, True] and not batch.map_masks[1].any()
    assert batch.occupancy_valid.tolist() == [True, False, True] and (batch.occupancy[1] == 17).all()
    np.testing.assert_array_equal(batch.occupancy[0].numpy(), samples[0].occupancy)
    for name in ("cam_intrinsics", "cam2lidar", "img_aug_rot", "img_aug_trans", "bda", "lidar2global"):
        assert getattr(batch, name).dtype == torch.float64
    np.testing.assert_allclose(batch.cam2lidar[0].numpy(), np.linalg.inv(samples[0].lidar2cam()))
    np.testing.assert_allclose(batch.lidar2global[2].numpy(), samples[2].lidar2global @ np.linalg.inv(items[2].frame.bda))
    assert batch.scene_ids == ["scene-1", "scene-1", "scene-1"] and batch.frame_index.tolist() == [0, 1, 2]
    assert batch.command.tolist() == [s.command for s in samples]
    moved = batch.to("cpu")
    assert moved.points.dtype == torch.float32 and moved.scene_ids == batch.scene_ids


def test_collate_without_images(frames):
    blank = [dataclasses.replace(f, images=np.zeros((6, 0, 0, 3), np.uint8)) for f in frames[:2]]
    batch = collate([DrivingDataset(ListSource(blank), SMALL)[i] for i in range(2)])
    assert batch.images is None
    np.testing.assert_array_equal(batch.img_aug_rot.numpy(), np.tile(np.eye(3), (2, 6, 1, 1)))


def test_dataloader_end_to_end(frames):
    ds = DrivingDataset(ListSource(frames), SMALL)
    sampler = SequenceBatchSampler(ds, batch_size=2, shuffle=False)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=collate)
    batches = list(loader)
    assert len(batches) == len(sampler) == 3
    assert [b.scene_ids for b in batches] == [["scene-0", "scene-1"]] * 3
    assert [b.frame_index.tolist() for b in batches] == [[0, 0], [1, 1], [2, 2]]
    assert batches[0].sequence_start.all() and not batches[1].sequence_start.any()
    for b in batches[1:]:
        torch.testing.assert_close(b.bda, batches[0].bda)  # one draw per sequence
    assert not torch.equal(batches[0].bda[0], batches[0].bda[1])


def test_class_balanced_sampler():
    # class 0 in 60 frames, class 1 in 10, class 8 in 5; 25 frames empty
    labels = {i: [0, 0] for i in range(60)}
    labels.update({60 + i: [1] for i in range(10)})
    labels.update({70 + i: [8, 0] for i in range(5)})
    src = MetaSource({"s": list(range(100))}, labels)
    ds = DrivingDataset(src)
    sampler = ClassBalancedSampler(ds, seed=1)
    idx = list(sampler)
    # N = 65 + 10 + 5 = 80 listings over K = 3 classes -> int(80 / 3) = 26 each
    assert len(idx) == len(sampler) == 3 * 26
    assert not set(idx) & set(range(75, 100))
    drawn = Counter(c for i in idx for c in set(labels.get(i, [])))
    assert drawn[1] == 26 and drawn[8] >= 26 and drawn[0] >= 26
    assert list(sampler) == idx
    sampler.set_epoch(1)
    assert list(sampler) != idx
    halves = [list(ClassBalancedSampler(ds, seed=1, num_replicas=2, rank=r)) for r in range(2)]
    assert len(halves[0]) == len(halves[1]) == 39 and sorted(halves[0] + halves[1]) == sorted(idx)


def test_build_sequences_groups_scenes_and_breaks_gaps():
    src = MetaSource({"a": [2, 0, 1, 3, 4], "b": [0, 1, 3, 4], "c": [0]})
    ds = DrivingDataset(src)
    seqs = build_sequences(ds)
    keys = [[src.keys[i] for i in s] for s in seqs]
    assert keys == [[("a", f) for f in range(5)], [("b", 0), ("b", 1)], [("b", 3), ("b", 4)], [("c", 0)]]
    chunks = [[src.keys[i][1] for i in s] for s in build_sequences(ds, sequence_length=2)]
    assert chunks == [[0, 1], [2, 3], [4], [0, 1], [3, 4], [0]]


def test_sequence_sampler_streams_consecutive_frames():
    scenes = {f"s{k}": list(range(n)) for k, n in enumerate([5, 3, 7, 2, 4, 6])}
    src = MetaSource(scenes)
    ds = DrivingDataset(src)
    sampler = SequenceBatchSampler(ds, batch_size=3, seed=5)
    batches = list(sampler)
    assert all(len(b) == 3 for b in batches) and len(batches) == len(sampler)
    seen_sequences = set()
    for slot in range(3):
        walk = [b[slot] for b in batches]
        for k, req in enumerate(walk):
            scene, frame = src.keys[req.index]
            if req.start:
                assert frame == 0 and req.sequence not in seen_sequences
                seen_sequences.add(req.sequence)
                if k:  # the slot's previous scene ran to its end
                    prev_scene, prev_frame = src.keys[walk[k - 1].index]
                    assert prev_frame == len(scenes[prev_scene]) - 1
            else:
                prev_scene, prev_frame = src.keys[walk[k - 1].index]
                assert (scene, frame) == (prev_scene, prev_frame + 1) and walk[k - 1].sequence == req.sequence
        assert walk[0].start
    # every sequence that was started is a different scene; at least the first B + some more were used
    assert len(seen_sequences) >= 4
    assert list(sampler) == batches
    sampler.set_epoch(1)
    assert list(sampler) != batches
    ranks = [SequenceBatchSampler(ds, batch_size=1, seed=5, num_replicas=2, rank=r) for r in range(2)]
    used = [{req.sequence for b in r for req in b} for r in ranks]
    assert not used[0] & used[1] and len(used[0] | used[1]) == 6


def test_sequence_sampler_chunks():
    src = MetaSource({"a": list(range(8)), "b": list(range(8))})
    sampler = SequenceBatchSampler(DrivingDataset(src), batch_size=2, sequence_length=4, shuffle=False)
    batches = list(sampler)
    assert len(batches) == 8
    assert [[src.keys[r.index][1] for r in b] for b in batches[:5]] == [[0, 4], [1, 5], [2, 6], [3, 7], [0, 4]]
    assert [b[0].start for b in batches] == [True, False, False, False] * 2


def test_nuscenes_source_through_the_loader(tmp_path):
    pytest.importorskip("nuscenes")
    from nuscenes_fixture import write_tiny_nuscenes

    from unilion.data.nuscenes_loader import NuScenesSource

    tiny = write_tiny_nuscenes(tmp_path / "ns")
    ds = DrivingDataset(NuScenesSource(tiny.root, tiny.version), SMALL)
    sampler = SequenceBatchSampler(ds, batch_size=2, sequence_length=4, shuffle=False)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=collate)
    batch = next(iter(loader))
    assert batch.scene_ids == ["scene-0001", "scene-0001"] and batch.frame_index.tolist() == [0, 4]
    assert batch.images.shape == (2, 6, 3, 24, 40)
    assert batch.occupancy_valid.all() and not batch.map_valid.any()
    labels = ClassBalancedSampler(ds).class_indices
    assert len(labels[0]) == 8  # the car is in every frame of scene 1
