"""Temporal memory bank: ego-motion alignment under a known motion (with and without BEV augmentation), range
dropping, slot resets (new scene, time gap, sequence start, repeated frame), no gradient into the stored frame,
and alignment on frames of the procedural world."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import unilion.autograd as ua
from unilion.data.augment import AugmentConfig
from unilion.data.augment_bev import BevAugConfig
from unilion.data.collate import collate
from unilion.data.dataset import DrivingDataset, FrameRequest
from unilion.data.world import ProceduralDataset, SceneConfig
from unilion.data.world.camera import CameraConfig
from unilion.data.world.lidar import LidarConfig
from unilion.model.temporal_memory import TemporalMemory

TINY_RANGE = (-25.6, -25.6, -3.0, 25.6, 25.6, 5.0)
T0 = 1_600_000_000_000_000  # µs


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def pose(yaw: float, t: tuple[float, float, float]) -> torch.Tensor:
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    m[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return m


def translation(x: float, y: float = 0.0, z: float = 0.0) -> torch.Tensor:
    m = torch.eye(4, dtype=torch.float64)
    m[:3, 3] = torch.tensor((x, y, z), dtype=torch.float64)
    return m


def voxels_at(coords: list[tuple[int, int, int, int]], shape: tuple[int, int, int], channels: int,
              batch_size: int = 1, seed: int = 0) -> ua.SparseVoxels:
    g = torch.Generator().manual_seed(seed)
    c = torch.tensor(coords, dtype=torch.int32)
    return ua.SparseVoxels(torch.randn(len(coords), channels, generator=g), c, shape, batch_size)


def by_key(v: ua.SparseVoxels) -> tuple[torch.Tensor, torch.Tensor]:
    order = torch.argsort(v.keys())
    return v.coords[order], v.features[order]


# bda: LiDAR frame -> augmented LiDAR frame; the augmented frame's lidar2global is lidar2global @ inv(bda)
ROT90 = pose(math.pi / 2, (0.0, 0.0, 0.0))
FLIP_Y = torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0], dtype=torch.float64))


@pytest.mark.parametrize("voxel, step, shift", [(0.5, 1.0, 2), (0.4, 1.2, 3)])
@pytest.mark.parametrize("bda_name", ["none", "rot90", "flip_y"])
def test_stored_voxels_move_with_known_ego_motion(voxel, step, shift, bda_name):
    """Ego drives ``step`` m along its x between frames: a static voxel keeps its world position, so its LiDAR
    index moves by -shift along the (augmented) axis the ego's x maps to; voxels pushed off the grid drop."""
    point_range = (-25.0, -25.0, -3.0, 25.0, 25.0, 5.0) if voxel == 0.5 else TINY_RANGE
    memory = TemporalMemory(point_range, (voxel, voxel, 0.5), dim=4)
    shape = memory.spatial_shape
    bda = {"none": torch.eye(4, dtype=torch.float64), "rot90": ROT90, "flip_y": FLIP_Y}[bda_name]
    # the ego's +x in the augmented frame: (axis of coords (b, z, y, x), sign)
    axis, sign = {"none": (3, 1), "rot90": (2, 1), "flip_y": (3, 1)}[bda_name]
    g = torch.Generator().manual_seed(1)
    coords = {(0, int(z), int(y), int(x)) for z, y, x in zip(torch.randint(0, shape[0], (60,), generator=g),
                                                             torch.randint(10, shape[1] - 10, (60,), generator=g),
                                                             torch.randint(10, shape[2] - 10, (60,), generator=g))}
    edge = [0, 3, shape[1] // 2, shape[2] // 2]
    edge[axis] = shift - 1  # moves to index -1: out of range
    coords = sorted(coords | {tuple(edge)})
    stored = voxels_at(coords, shape, 4)
    lidar2global0 = pose(0.7, (1234.5, -987.25, 10.0))
    lidar2global1 = lidar2global0 @ translation(step)
    aug = torch.linalg.inv(bda)
    memory.store(stored, ["scene"], torch.tensor([T0]), (lidar2global0 @ aug)[None])
    out = memory.fetch(["scene"], torch.tensor([T0 + 500_000]), (lidar2global1 @ aug)[None])
    assert out.used.tolist() == [True]

    expected = stored.coords.clone()
    expected[:, axis] -= sign * shift
    keep = (expected[:, 1:] >= 0).all(1) & (expected[:, 1:] < torch.tensor(shape, dtype=torch.int32)).all(1)
    assert int((~keep).sum()) == 1  # the edge voxel
    want = ua.SparseVoxels(stored.features[keep], expected[keep], shape, 1)
    got_coords, got_features = by_key(out.voxels)
    want_coords, want_features = by_key(want)
    assert torch.equal(got_coords, want_coords)
    with torch.no_grad():
        torch.testing.assert_close(got_features, memory.proj(want_features))


def test_identity_motion_round_trip_and_rotation():
    """No motion: the voxels come back where they were; a 90° ego yaw turns (x, y) into (y, -x) indices."""
    memory = TemporalMemory(TINY_RANGE, (0.4, 0.4, 0.5), dim=3)
    shape = memory.spatial_shape
    stored = voxels_at([(0, 2, 70, 90), (0, 5, 64, 64), (0, 0, 10, 100)], shape, 3)
    l2g = pose(-1.1, (500.0, 20.0, 0.0))
    memory.store(stored, ["s"], torch.tensor([T0]), l2g[None])
    out = memory.fetch(["s"], torch.tensor([T0 + 1]), l2g[None])
    assert torch.equal(by_key(out.voxels)[0], by_key(stored)[0])

    memory.store(stored, ["s"], torch.tensor([T0]), l2g[None])
    turned = memory.fetch(["s"], torch.tensor([T0 + 1]), (l2g @ pose(math.pi / 2, (0.0, 0.0, 0.0)))[None])
    # LiDAR frame turned +90°: a point (x, y) is seen at (y, -x); with the grid centred, index i -> 127 - i
    c = stored.coords.long()
    want = torch.stack((c[:, 0], c[:, 1], shape[2] - 1 - c[:, 3], c[:, 2]), 1).int()
    assert torch.equal(by_key(turned.voxels)[0], by_key(ua.SparseVoxels(stored.features, want, shape, 1))[0])


def test_slot_resets_scene_gap_sequence_start_and_repeat():
    memory = TemporalMemory(TINY_RANGE, (0.4, 0.4, 0.5), dim=2, max_gap=2.0)
    shape = memory.spatial_shape
    l2g = torch.stack([pose(0.0, (0.0, 0.0, 0.0)), pose(0.3, (10.0, 5.0, 0.0))])

    def frame(seed: int) -> ua.SparseVoxels:
        return voxels_at([(0, 1, 60, 60), (0, 1, 61, 60), (1, 2, 50, 40)], shape, 2, batch_size=2, seed=seed)

    def fetch(scenes, dt, starts=None):
        t = torch.tensor([T0 + dt[0], T0 + dt[1]])
        return memory.fetch(scenes, t, l2g, None if starts is None else torch.tensor(starts))

    out = fetch(["a", "b"], (0, 0))  # nothing stored yet
    assert out.used.tolist() == [False, False] and out.voxels.num_voxels == 0
    memory.store(frame(0), ["a", "b"], torch.tensor([T0, T0]), l2g)
    assert memory.slot(0).world_xyz.shape == (2, 3) and memory.slot(1).world_xyz.shape == (1, 3)

    out = fetch(["a", "c"], (500_000, 500_000))  # slot 1 changed scene
    assert out.used.tolist() == [True, False]
    assert out.voxels.num_voxels == 2 and (out.voxels.coords[:, 0] == 0).all()
    assert memory.slot(1) is None and memory.slot(0) is not None

    memory.store(frame(1), ["a", "b"], torch.tensor([T0, T0]), l2g)
    out = fetch(["a", "b"], (3_000_000, 2_000_000))  # gaps 3 s (reset) and exactly 2 s (kept)
    assert out.used.tolist() == [False, True]
    assert (out.voxels.coords[:, 0] == 1).all() and out.voxels.num_voxels == 1

    memory.store(frame(2), ["a", "b"], torch.tensor([T0, T0]), l2g)
    out = fetch(["a", "b"], (500_000, 500_000), starts=[False, True])  # sampler sequence starts in slot 1
    assert out.used.tolist() == [True, False]
    memory.store(frame(3), ["a", "b"], torch.tensor([T0, T0]), l2g)
    out = fetch(["a", "b"], (0, -500_000))  # the same frame again / back in time: not a successor
    assert out.used.tolist() == [False, False]

    memory.store(frame(4), ["a", "b"], torch.tensor([T0, T0]), l2g)
    memory.reset()
    assert fetch(["a", "b"], (500_000, 500_000)).used.tolist() == [False, False]


def test_no_gradient_into_the_stored_frame():
    memory = TemporalMemory(TINY_RANGE, (0.4, 0.4, 0.5), dim=4)
    shape = memory.spatial_shape
    prev = voxels_at([(0, 1, 60, 60), (0, 3, 70, 80)], shape, 4)
    source = prev.features.clone().requires_grad_(True)
    encoder = torch.nn.Linear(4, 4)  # stands in for the previous frame's network
    identity = torch.eye(4, dtype=torch.float64)[None]
    memory.store(prev.replace(features=encoder(source)), ["s"], torch.tensor([T0]), identity)
    assert not memory.slot(0).features.requires_grad
    out = memory.fetch(["s"], torch.tensor([T0 + 500_000]), identity)
    out.voxels.features.square().sum().backward()
    assert memory.proj.weight.grad is not None and memory.proj.weight.grad.abs().sum() > 0
    assert source.grad is None and encoder.weight.grad is None

    memory.reset()
    empty = memory.fetch(["s"], torch.tensor([T0]), identity)
    assert empty.voxels.num_voxels == 0 and empty.voxels.features.requires_grad  # proj stays in the graph


@pytest.fixture(scope="module")
def world_frames():
    """Frames 1 and 2 of a procedural scene (no sweeps), BEV-augmented with one draw for both."""
    src = ProceduralDataset(None, "train", num_scenes=1, first_seed=1,
                            config=SceneConfig(num_frames=3, num_sweeps=0, lidar=LidarConfig(azimuth_steps=1084),
                                               camera=CameraConfig(32, 18)))
    aug = AugmentConfig(bev=BevAugConfig(), image=None, train=True, shuffle=False)
    ds = DrivingDataset(src, aug, seed=3)
    return collate([ds[FrameRequest(1, 0, True)]]), collate([ds[FrameRequest(2, 0, False)]])


def test_alignment_on_procedural_world_frames(world_frames):
    """Above-ground structure of the previous frame lands on the current frame's LiDAR voxels more often with the
    right alignment than unaligned, than with the motion reversed, or than with the augmentation ignored (the frames
    are BEV-augmented: rotation, scale, flip). Ground is left out: its LiDAR rings move with the sensor."""
    prev, cur = world_frames
    assert not torch.allclose(prev.bda[0], torch.eye(4, dtype=torch.float64))
    assert torch.equal(prev.bda, cur.bda)  # one draw per sequence
    motion = torch.linalg.inv(prev.lidar2global[0]) @ cur.lidar2global[0]  # current frame in the previous one
    assert torch.linalg.norm(motion[:3, 3]) > 1.0

    def above_ground_voxels(batch) -> ua.SparseVoxels:
        p = batch.points
        pose = batch.lidar2global[0]
        world_z = (p[:, 1:4].double() @ pose[:3, :3].T + pose[:3, 3])[:, 2]
        p = p[world_z > 0.3]
        vox = ua.voxelize(p[:, 1:4], p[:, 0].long(), TINY_RANGE, (0.4, 0.4, 0.5))
        return ua.SparseVoxels(torch.ones(vox.coords.shape[0], 1), vox.coords, vox.spatial_shape, 1)

    before, now = above_ground_voxels(prev), above_ground_voxels(cur)

    def hit_rate(v: ua.SparseVoxels) -> float:
        return float(np.isin(v.keys().numpy(), now.keys().numpy()).mean())

    def aligned(prev_pose: torch.Tensor, cur_pose: torch.Tensor) -> ua.SparseVoxels:
        memory = TemporalMemory(TINY_RANGE, (0.4, 0.4, 0.5), dim=1)
        memory.store(before, prev.scene_ids, prev.timestamp, prev_pose)
        return memory.fetch(cur.scene_ids, cur.timestamp, cur_pose).voxels

    right = aligned(prev.lidar2global, cur.lidar2global)
    reversed_motion = aligned(prev.lidar2global, (prev.lidar2global[0] @ torch.linalg.inv(motion))[None])
    no_bda = aligned(prev.lidar2global @ prev.bda, cur.lidar2global @ cur.bda)
    assert right.num_voxels > 0.8 * before.num_voxels
    assert hit_rate(right) > 0.4
    assert hit_rate(right) > hit_rate(before)
    assert hit_rate(right) > 2 * hit_rate(reversed_motion)
    assert hit_rate(right) > 3 * hit_rate(no_bda)
