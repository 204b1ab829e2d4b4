"""Procedural world -> DrivingDataset (train augmentation) -> DataLoader with the sequence batch sampler and collate
-> a Batch the model's LiDAR and camera encoders take; and the scene LRU of the in-memory procedural source."""

from __future__ import annotations

import pytest
import torch

import unilion.data.world.source as source_module
from unilion.data.augment import AugmentConfig
from unilion.data.augment_image import ImageAugConfig
from unilion.data.collate import Batch, collate
from unilion.data.dataset import DrivingDataset
from unilion.data.samplers import SequenceBatchSampler
from unilion.data.world import ProceduralDataset, SceneConfig
from unilion.data.world.camera import CameraConfig
from unilion.data.world.lidar import LidarConfig
from unilion.data.world.scene import render_scene
from unilion.kernels import use_backend
from unilion.model.camera_encoder import CameraEncoder
from unilion.model.lidar_encoder import LidarEncoder

IMAGE_SIZE = (32, 88)  # (H, W), multiples of the camera encoder's stride 8
WORLD = SceneConfig(num_frames=3, num_sweeps=2, lidar=LidarConfig(beams=16, azimuth_steps=240),
                    camera=CameraConfig(176, 96))
AUG = AugmentConfig(image=ImageAugConfig(final_size=IMAGE_SIZE))  # train: BEV + image augmentation, shuffle
POINT_RANGE, VOXEL_SIZE = (-25.6, -25.6, -3.0, 25.6, 25.6, 5.0), (0.8, 0.8, 1.0)


@pytest.fixture(scope="module")
def batches() -> list[Batch]:
    ds = DrivingDataset(ProceduralDataset(None, "train", num_scenes=2, config=WORLD), AUG, seed=1)
    sampler = SequenceBatchSampler(ds, batch_size=2, seed=1)
    return list(torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=collate))


def test_batches_stream_the_scenes(batches):
    assert len(batches) == WORLD.num_frames
    slots = [{b.scene_ids[s] for b in batches} for s in range(2)]
    assert all(len(v) == 1 for v in slots) and slots[0] != slots[1]
    assert [b.frame_index.tolist() for b in batches] == [[k, k] for k in range(WORLD.num_frames)]
    assert batches[0].sequence_start.all() and not any(b.sequence_start.any() for b in batches[1:])
    assert all((b.sequence >= 0).all() for b in batches)
    for b in batches[1:]:  # one augmentation draw per sequence, different between the slots
        torch.testing.assert_close(b.bda, batches[0].bda)
        torch.testing.assert_close(b.img_aug_rot, batches[0].img_aug_rot)
    assert not torch.equal(batches[0].bda[0], batches[0].bda[1])
    assert not torch.allclose(batches[0].bda, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))


def test_batch_fields_are_what_the_encoders_take(batches):
    for b in batches:
        p = b.points
        assert p.dtype == torch.float32 and p.ndim == 2 and p.shape[1] == 6 and torch.isfinite(p).all()
        assert set(p[:, 0].unique().tolist()) == {0.0, 1.0} and (p[1:, 0] >= p[:-1, 0]).all()
        assert (p[:, 5] >= 0).all() and (p[:, 5] > 0).any()  # past sweeps have Δt > 0
        assert b.images.dtype == torch.float32 and b.images.shape == (2, 6, 3, *IMAGE_SIZE)
        for name, shape in [("cam2lidar", (2, 6, 4, 4)), ("cam_intrinsics", (2, 6, 3, 3)),
                            ("img_aug_rot", (2, 6, 3, 3)), ("img_aug_trans", (2, 6, 3)), ("bda", (2, 4, 4)),
                            ("lidar2global", (2, 4, 4))]:
            value = getattr(b, name)
            assert value.dtype == torch.float64 and value.shape == shape and torch.isfinite(value).all(), name
        m = b.boxes.shape[1]
        assert m > 0 and b.boxes.dtype == torch.float32 and b.boxes.shape == (2, m, 9)
        assert b.labels.dtype == torch.int64 and ((b.labels >= 0) == b.box_mask).all()
        assert b.agent_future.shape == (2, m, 6, 2) and b.ego_future.shape == (2, 6, 2)
        assert b.map_masks.shape == (2, 6, 200, 200) and b.map_valid.all()
        assert b.occupancy.shape == (2, 200, 200, 16) and b.occupancy.dtype == torch.uint8 and b.occupancy_valid.all()


def test_encoders_run_on_the_batch(batches):
    torch.manual_seed(0)
    lidar = LidarEncoder(POINT_RANGE, VOXEL_SIZE, num_filters=(16,)).eval()
    camera = CameraEncoder(POINT_RANGE, VOXEL_SIZE, out_channels=16, backbone="resnet18", fpn_channels=16,
                           depth_channels=8, depth_bins=(1.0, 40.0, 1.0), top_k=2).eval()
    b = batches[1]
    points, batch_idx = b.points[:, 1:], b.points[:, 0].long()
    with use_backend("reference"), torch.no_grad():
        lv = lidar(points, batch_idx, b.batch_size).voxels
        enc = camera(b.images, b.cam2lidar, b.cam_intrinsics, b.img_aug_rot, b.img_aug_trans, b.bda,
                     points[:, :3], batch_idx)
    assert lv.features.shape[1] == 16 and set(lv.coords[:, 0].tolist()) == {0, 1}
    assert enc.voxels.features.shape[1] == 16 and set(enc.voxels.coords[:, 0].tolist()) == {0, 1}
    assert enc.depth_probs.shape[:3] == (2, 6, 39) and enc.lidar_depth.shape == (2, 6, *IMAGE_SIZE)
    # the augmented points land on the augmented images: every camera of both samples sees LiDAR returns
    seen = (enc.lidar_depth > 0).flatten(2).float().mean(2)
    assert (seen > 0.02).all(), seen


@pytest.fixture(scope="module")
def tiny_scene():
    return render_scene(5, SceneConfig(num_frames=3, num_sweeps=0, camera=CameraConfig(32, 18),
                                       lidar=LidarConfig(beams=4, azimuth_steps=60)))


@pytest.mark.parametrize("cache_size, renders", [(4, 2), (2, 2), (1, 6)])
def test_scene_lru_with_two_interleaved_slots(tiny_scene, monkeypatch, cache_size, renders):
    calls: list[int] = []

    def counting_render(seed, config):
        calls.append(seed)
        return tiny_scene  # the count is what matters here, not the content

    monkeypatch.setattr(source_module, "render_scene", counting_render)
    src = ProceduralDataset(None, "train", num_scenes=2, config=SceneConfig(num_frames=3),
                            scene_cache_size=cache_size)
    ds = DrivingDataset(src)
    for batch in SequenceBatchSampler(ds, batch_size=2, shuffle=False):
        for req in batch:
            assert src[req.index].frame_index == src.locate(req.index)[1]
    # the slots walk scenes 0 and 1 side by side: with room for both, each renders once; with one, every frame
    assert len(calls) == renders and sorted(set(calls)) == src.seeds


def test_scene_lru_default_and_argument_check():
    assert ProceduralDataset().scene_cache_size >= 4
    with pytest.raises(ValueError, match="scene_cache_size"):
        ProceduralDataset(scene_cache_size=0)
