"""Augmentation: every modality moves with the points, the matrices follow the camera geometry's conventions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from data_synthetic import IMAGE_H, IMAGE_W, MAP_RECTS, OCC_BLOCKS, make_sample

import unilion.autograd as ua
from unilion.data.augment import AugmentConfig, Augmenter, AugParams
from unilion.data.augment_bev import BevAugConfig, BevAugParams, augment_sample_bev, transform_boxes_affine
from unilion.data.augment_filters import filter_range, points_in_range, shuffle_points
from unilion.data.augment_gt_sampling import PASTED_ID_BASE, GtDatabase, GtSamplingConfig, bev_overlaps
from unilion.data.augment_image import ImageAugConfig, ImageAugParams, augment_images
from unilion.data.boxes import points_in_boxes
from unilion.data.classes import COMMAND_LEFT, COMMAND_RIGHT, OCC_FREE
from unilion.data.grids import MAP_GRID, OCC_GRID

NO_FILTER = dict(point_range=None, box_range=None)


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, np.float64)[:, :3] @ m[:3, :3].T + m[:3, 3]


def _random_bev(seed: int) -> list[BevAugParams]:
    rng = np.random.default_rng(seed)
    cfg = BevAugConfig()
    return [cfg.draw(rng) for _ in range(6)] + [BevAugParams(0.4, 1.05, (0.3, -0.2, 0.1), True, False),
                                                BevAugParams(-1.0, 0.95, (0.0, 0.0, 0.0), False, True),
                                                BevAugParams(2.0, 1.0, (0.0, 0.0, 0.0), True, True)]


def test_bev_matrix_composition():
    m = BevAugParams(math.pi / 2, 2.0, (1.0, 0.0, 0.0), flip_x=True).matrix()
    # (1, 0, 0): rotate CCW -> (0, 1, 0), scale -> (0, 2, 0), translate -> (1, 2, 0), flip x -> (-1, 2, 0)
    np.testing.assert_allclose(_apply(m, np.array([[1.0, 0.0, 0.0]])), [[-1.0, 2.0, 0.0]], atol=1e-12)
    np.testing.assert_array_equal(BevAugParams().matrix(), np.eye(4))
    assert BevAugParams(flip_y=True).matrix()[1, 1] == -1


@pytest.mark.parametrize("params", _random_bev(0))
def test_points_stay_in_their_boxes(params):
    sample = make_sample(1)
    inside = points_in_boxes(sample.points, sample.boxes)
    assert inside.sum() == 20 * len(sample.boxes)
    out = augment_sample_bev(sample, params.matrix())
    np.testing.assert_array_equal(points_in_boxes(out.points, out.boxes, margin=1e-4), inside)


@pytest.mark.parametrize("params", _random_bev(1))
def test_box_heading_and_velocity_follow_the_map(params):
    sample = make_sample(2)
    bda = params.matrix()
    out = transform_boxes_affine(sample.boxes, bda).astype(np.float64)
    b = sample.boxes.astype(np.float64)
    nose = b[:, :3] + np.c_[np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))] * b[:, 4:5] / 2
    nose_out = out[:, :3] + np.c_[np.cos(out[:, 6]), np.sin(out[:, 6]), np.zeros(len(b))] * out[:, 4:5] / 2
    np.testing.assert_allclose(_apply(bda, nose), nose_out, atol=1e-4)
    dt = 0.5
    moved = b[:, :3] + np.c_[b[:, 7:9] * dt, np.zeros(len(b))]
    np.testing.assert_allclose((_apply(bda, moved) - _apply(bda, b[:, :3]))[:, :2] / dt, out[:, 7:9], atol=1e-4)
    np.testing.assert_allclose(out[:, 3:6], b[:, 3:6] * params.scale, rtol=1e-5)


def test_flipping_twice_is_identity():
    sample = make_sample(3)
    for flip in (dict(flip_x=True), dict(flip_y=True)):
        once = augment_sample_bev(sample, BevAugParams(**flip).matrix())
        twice = augment_sample_bev(once, BevAugParams(**flip).matrix())
        assert not np.array_equal(once.points, sample.points)
        np.testing.assert_array_equal(twice.points, sample.points)
        np.testing.assert_allclose(twice.boxes, sample.boxes, atol=1e-5)
        np.testing.assert_array_equal(twice.agent_future, sample.agent_future)
        np.testing.assert_array_equal(twice.ego_future, sample.ego_future)
        np.testing.assert_array_equal(twice.map_masks, sample.map_masks)
        assert twice.command == sample.command != once.command
        # a LiDAR x-flip mirrors the ego y axis about 0: exact on the centred grid; a LiDAR y-flip mirrors the
        # ego x axis about the LiDAR's x = 0.94 m, which pushes the outer 4 columns out on the way
        if "flip_x" in flip:
            np.testing.assert_array_equal(twice.occupancy, sample.occupancy)
            np.testing.assert_array_equal(twice.occupancy_camera_mask, sample.occupancy_camera_mask)
        else:
            np.testing.assert_array_equal(twice.occupancy[5:-5], sample.occupancy[5:-5])
            np.testing.assert_array_equal(twice.occupancy_camera_mask[5:-5], sample.occupancy_camera_mask[5:-5])


def _rect_margin(p: np.ndarray, rect) -> tuple[np.ndarray, np.ndarray]:
    """(inside, distance to the rectangle's boundary) of 2-D points p [N, 2]."""
    x0, y0, x1, y1 = rect
    inside = (p[:, 0] >= x0) & (p[:, 0] < x1) & (p[:, 1] >= y0) & (p[:, 1] < y1)
    dist = np.minimum.reduce([np.abs(p[:, 0] - x0), np.abs(p[:, 0] - x1), np.abs(p[:, 1] - y0), np.abs(p[:, 1] - y1)])
    return inside, dist


@pytest.mark.parametrize("params", _random_bev(2))
def test_map_masks_move_with_the_points(params):
    sample = make_sample(4)
    bda = params.matrix()
    out = augment_sample_bev(sample, bda)
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-40, 40, (4000, 2)), np.zeros(4000)]
    q = _apply(bda, p)
    idx, ok = MAP_GRID.index(q[:, :2])
    ix, iy = idx.T
    for c, rect in MAP_RECTS.items():
        inside, dist = _rect_margin(p[:, :2], rect)
        # away from the block's edge by more than one cell diagonal (scaled), nearest resampling is exact
        sure = ok & (dist > 0.5 * math.sqrt(2) * 1.2)
        assert sure.sum() > 1000
        np.testing.assert_array_equal(out.map_masks[c][iy[sure], ix[sure]], inside[sure])


@pytest.mark.parametrize("params", _random_bev(3))
def test_occupancy_moves_with_the_points(params):
    sample = make_sample(5)
    bda = params.matrix()
    out = augment_sample_bev(sample, bda)
    rng = np.random.default_rng(1)
    # 0.8 m inside the grid, so the cells read are on the grid (outside it the fill would be read)
    ego = np.c_[rng.uniform(-35, 35, (20000, 2)), rng.uniform(-0.2, 4.6, 20000)]
    lidar = _apply(np.linalg.inv(sample.lidar2ego), ego)
    ego_aug = _apply(sample.lidar2ego @ bda, lidar)  # the same physical point in the augmented ego frame
    idx, ok = OCC_GRID.index(ego_aug)
    want = np.full(len(ego), OCC_FREE)
    far = np.ones(len(ego), bool)
    for (x0, y0, z0, x1, y1, z1), cls in OCC_BLOCKS.items():
        lo, hi = np.array([x0, y0, z0]), np.array([x1, y1, z1])
        inside = np.all((ego >= lo) & (ego < hi), axis=1)
        want[inside] = cls
        # distance to the block's surface, from inside or outside
        outside_dist = np.linalg.norm(np.maximum(np.maximum(lo - ego, ego - hi), 0.0), axis=1)
        inside_dist = np.min(np.minimum(ego - lo, hi - ego), axis=1)
        # nearest resampling reads a cell whose centre is within two half-diagonals (the second scaled by
        # 1 / s) of the point: 0.35 + 0.39 m
        far &= np.where(inside, inside_dist, outside_dist) > 0.8
    # the camera mask follows too (its boundary: |y| = 30, x = -30, x = 35)
    cam = (ego[:, 0] > -30) & (ego[:, 0] < 35) & (np.abs(ego[:, 1]) < 30)
    cam_far = np.min(np.abs(np.c_[ego[:, 0] + 30, ego[:, 0] - 35, np.abs(ego[:, 1]) - 30]), axis=1) > 0.9
    sure = ok & far & cam_far
    assert sure.sum() > 3000 and (want[sure] != OCC_FREE).sum() > 50
    got = out.occupancy[tuple(idx[sure].T)]
    np.testing.assert_array_equal(got, want[sure])
    np.testing.assert_array_equal(out.occupancy_camera_mask[tuple(idx[sure].T)], cam[sure])


def test_futures_and_command():
    sample = make_sample(6)
    params = BevAugParams(0.7, 1.1, (2.0, -1.0, 0.0), flip_x=True)
    out = augment_sample_bev(sample, params.matrix())
    a = params.matrix()[:2, :2]
    np.testing.assert_allclose(out.agent_future, sample.agent_future @ a.T, atol=1e-5)
    np.testing.assert_allclose(out.ego_future, sample.ego_future @ a.T, atol=1e-5)  # displacements: no shift
    assert (out.agent_future[~sample.agent_future_mask] == 0).all()
    assert sample.command == COMMAND_RIGHT and out.command == COMMAND_LEFT
    assert augment_sample_bev(sample, BevAugParams(1.0, 1.0).matrix()).command == COMMAND_RIGHT


def _blob_image(u: float, v: float, sigma: float = 2.0) -> np.ndarray:
    vv, uu = np.mgrid[0:IMAGE_H, 0:IMAGE_W]
    g = np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma ** 2))
    return np.repeat((255 * g).round().astype(np.uint8)[..., None], 3, axis=2)


def _centroid(image: np.ndarray) -> np.ndarray:
    w = image[..., 0].astype(np.float64)
    w = np.where(w > 0.3 * w.max(), w, 0.0)
    vv, uu = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    return np.array([(uu * w).sum() / w.sum(), (vv * w).sum() / w.sum()])


@pytest.mark.parametrize("seed", range(4))
def test_projected_point_lands_where_the_augmentation_says(seed):
    """A 3-D point drawn as a blob in each camera image: after BEV + image augmentation the blob sits at
    ``lidar2img`` of the augmented point, and the matrices give the same pixel through the camera op."""
    sample = make_sample(7)
    lidar2img = sample.lidar2img()
    rng = np.random.default_rng(seed)
    target = np.zeros((6, 3))
    images = np.zeros_like(sample.images)
    for c in range(6):
        # a point 9 m in front of camera c, off-centre
        cam = np.array([rng.uniform(-2.5, 2.5), rng.uniform(-1.5, 1.5), 9.0])
        lidar = _apply(np.linalg.inv(sample.lidar2cam()[c]), cam[None])[0]
        pix = lidar2img[c] @ np.r_[lidar, 1.0]
        images[c] = _blob_image(pix[0] / pix[2], pix[1] / pix[2])
        target[c] = lidar
    sample = dataclasses.replace(sample, images=images)
    image_cfg = ImageAugConfig(final_size=(24, 40), resize_range=(0.9, 1.4), rotation_range_deg=(-8.0, 8.0))
    aug = Augmenter(AugmentConfig(image=image_cfg, **NO_FILTER))
    out = aug(sample, np.random.default_rng(seed))
    assert out.sample.images.shape == (6, 24, 40, 3)
    assert any(p.flip for p in out.params.images) or seed != 0
    pts_aug = _apply(out.bda, target)
    proj = np.einsum("cij,cj->ci", out.lidar2img(), np.c_[pts_aug, np.ones(6)])
    want = proj[:, :2] / proj[:, 2:3]
    for c in range(6):
        inside = (want[c] > 2) & (want[c] < [37, 21])
        if inside.all():
            np.testing.assert_allclose(_centroid(out.sample.images[c]), want[c], atol=0.35)
    # the same numbers through the camera op: augmented-frame points, camera -> augmented LiDAR poses
    cam2aug = torch.from_numpy(out.bda @ out.cam2lidar())[None]
    depth = ua.project_points_to_cameras(
        torch.from_numpy(pts_aug), torch.zeros(6, dtype=torch.long), cam2aug,
        torch.from_numpy(out.sample.cam_intrinsics)[None], torch.from_numpy(out.img_aug_rot)[None],
        torch.from_numpy(out.img_aug_trans)[None], (24, 40), backend="reference")
    for c in range(6):
        u, v = np.floor(want[c]).astype(int)
        if 0 <= u < 40 and 0 <= v < 24:
            assert depth[0, c, v, u] > 0, c


def test_camera_lift_puts_the_pixel_at_the_augmented_point():
    """camera_lift with (cam2lidar, intrinsics, img_aug, bda) lifts the pixel of a point, at its depth, into
    the voxel of the augmented point."""
    sample = make_sample(8)
    aug = Augmenter(AugmentConfig(image=ImageAugConfig(final_size=(24, 40)), **NO_FILTER))
    out = aug(sample, np.random.default_rng(3))
    c = 0
    cam = np.array([0.6, -0.3, 10.25])
    lidar = _apply(np.linalg.inv(sample.lidar2cam()[c]), cam[None])[0]
    p_aug = _apply(out.bda, lidar[None])[0]
    proj = out.lidar2img()[c] @ np.r_[p_aug, 1.0]
    u, v = proj[0] / proj[2], proj[1] / proj[2]
    ui, vi = int(round(u)), int(round(v))
    assert 0 <= ui < 40 and 0 <= vi < 24
    bins = (1.0, 60.0, 0.5)
    depth_bins = len(np.arange(*bins))
    probs = torch.zeros(1, 6, depth_bins, 24, 40, dtype=torch.float64)
    probs[0, c, int(round((cam[2] - 1.0) / 0.5)), vi, ui] = 1.0
    feats = torch.zeros(1, 6, 1, 24, 40, dtype=torch.float64)
    feats[0, c, 0, vi, ui] = 1.0
    vox = ua.camera_lift(probs, feats, torch.from_numpy(out.cam2lidar())[None],
                         torch.from_numpy(out.sample.cam_intrinsics)[None], torch.from_numpy(out.img_aug_rot)[None],
                         torch.from_numpy(out.img_aug_trans)[None], torch.from_numpy(out.bda)[None],
                         depth_bins=bins, feature_stride=1, k=1, voxel_size=(1.0, 1.0, 1.0), backend="reference")
    hit = vox.coords[vox.features[:, 0] > 0.5]
    assert len(hit) == 1
    # the pixel is at most half a pixel from the point's projection: about 0.15 m at 10 m and focal 40 * r
    centre = np.array([hit[0, 3] + 0.5 - 54.0, hit[0, 2] + 0.5 - 54.0, hit[0, 1] + 0.5 - 3.0])
    assert np.abs(centre - p_aug).max() <= 0.5 + 0.3


def test_image_flip_twice_and_identity():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (6, IMAGE_H, IMAGE_W, 3), dtype=np.uint8)
    flip = ImageAugParams((IMAGE_H, IMAGE_W), (0, 0), (IMAGE_H, IMAGE_W), flip=True)
    once, rot, trans = augment_images(images, [flip] * 6)
    np.testing.assert_array_equal(once, images[:, :, ::-1])
    twice, _, _ = augment_images(once, [flip] * 6)
    np.testing.assert_array_equal(twice, images)
    np.testing.assert_allclose(rot[0] @ rot[0], np.eye(3))
    np.testing.assert_allclose(rot[0] @ trans[0] + trans[0], 0.0)
    crop = ImageAugParams((IMAGE_H, IMAGE_W), (5, 3), (20, 30))
    cropped, rot, trans = augment_images(images, [crop] * 6)
    np.testing.assert_array_equal(cropped, images[:, 3:23, 5:35])
    np.testing.assert_allclose(trans[0], [-5, -3, 0])


def test_shared_draw_for_a_sequence():
    aug = Augmenter(AugmentConfig(image=ImageAugConfig(final_size=(24, 40))))
    p1 = aug.draw(np.random.default_rng([7, 3]), (IMAGE_H, IMAGE_W))
    p2 = aug.draw(np.random.default_rng([7, 3]), (IMAGE_H, IMAGE_W))
    assert p1 == p2 and p1 != aug.draw(np.random.default_rng([7, 4]), (IMAGE_H, IMAGE_W))
    frames = [make_sample(9, frame_index=k) for k in range(3)]
    outs = [aug(f, np.random.default_rng(k), params=p1) for k, f in enumerate(frames)]
    for o in outs[1:]:
        np.testing.assert_array_equal(o.bda, outs[0].bda)
        np.testing.assert_array_equal(o.img_aug_rot, outs[0].img_aug_rot)
        np.testing.assert_array_equal(o.img_aug_trans, outs[0].img_aug_trans)
    # the augmented frames still line up in the world: a static world point is one place in every frame
    world = np.array([[120.0, 60.0, 1.0]])
    seen = [_apply(np.linalg.inv(o.lidar2global), world) for o in outs]
    for k, o in enumerate(outs):
        raw = _apply(np.linalg.inv(frames[k].lidar2global), world)
        np.testing.assert_allclose(seen[k], _apply(o.bda, raw), atol=1e-9)


def test_eval_mode_is_deterministic_and_unaugmented():
    sample = make_sample(10)
    aug = Augmenter(AugmentConfig(image=ImageAugConfig(final_size=(24, 40)), train=False))
    a = aug(sample, np.random.default_rng(0))
    b = aug(sample, np.random.default_rng(1))
    np.testing.assert_array_equal(a.bda, np.eye(4))
    np.testing.assert_array_equal(a.sample.points, b.sample.points)
    assert a.params == b.params and not any(p.flip or p.rotation_deg for p in a.params.images)
    kept = points_in_range(sample.points, AugmentConfig().point_range)
    np.testing.assert_array_equal(a.sample.points, sample.points[kept])


def test_range_filters():
    sample = make_sample(11)
    out = filter_range(sample, (-10.0, -10.0, -3.0, 10.0, 10.0, 5.0), (-12.0, -12.0, 12.0, 12.0))
    assert ((out.points[:, :3] >= [-10, -10, -3]) & (out.points[:, :3] < [10, 10, 5])).all()
    assert len(out.points) < len(sample.points)
    keep = (np.abs(sample.boxes[:, 0]) < 12) & (np.abs(sample.boxes[:, 1]) < 12)
    np.testing.assert_array_equal(out.instance_ids, sample.instance_ids[keep])
    np.testing.assert_array_equal(out.agent_future, sample.agent_future[keep])
    np.testing.assert_array_equal(out.agent_future_mask, sample.agent_future_mask[keep])
    edge = dataclasses.replace(sample, points=np.array([[-10, 0, 0, 1, 0], [10, 0, 0, 1, 0]], np.float32))
    assert filter_range(edge, (-10.0, -10.0, -3.0, 10.0, 10.0, 5.0), None).points[:, 0].tolist() == [-10]
    out.validate()


def test_shuffle_keeps_the_points():
    sample = make_sample(12)
    out = shuffle_points(sample, np.random.default_rng(0))
    assert not np.array_equal(out.points, sample.points)
    np.testing.assert_array_equal(np.sort(out.points, axis=0), np.sort(sample.points, axis=0))


def test_bev_overlaps():
    a = np.array([[0, 0, 0, 2, 4, 1, 0, 0, 0]], np.float32)
    b = np.array([[2.9, 0, 0, 2, 2, 1, 0, 0, 0], [3.1, 0, 0, 2, 2, 1, 0, 0, 0],
                  [2.9, 2.9, 0, 2, 2, 1, math.pi / 4, 0, 0], [0, 1.9, 0, 2, 2, 1, 0, 0, 0]], np.float32)
    assert bev_overlaps(a, b).tolist() == [[True, False, False, True]]


def test_gt_sampling_pastes_without_collisions():
    donors = [make_sample(s) for s in range(20, 26)]
    db = GtDatabase.build(donors)
    assert len(db) == 36 and len(db.entry_points(0)) == 20
    sample = make_sample(13, num_boxes=2)
    cfg = GtSamplingConfig(sample_groups={"car": 4, "truck": 3, "bus": 2}, min_points=5)
    aug = Augmenter(AugmentConfig(bev=None, image=None, shuffle=False, gt_sampling=cfg, **NO_FILTER), db)
    out = aug(sample, np.random.default_rng(0)).sample.validate()
    added = len(out.boxes) - len(sample.boxes)
    assert added > 0
    assert (out.instance_ids[2:] >= PASTED_ID_BASE).all() and not out.agent_future_mask[2:].any()
    overlaps = bev_overlaps(out.boxes, out.boxes)
    np.fill_diagonal(overlaps, False)
    assert not overlaps.any()
    inside = points_in_boxes(out.points, out.boxes[2:])
    assert (inside.sum(axis=0) == 20).all()  # each pasted object brings its 20 points and nothing else
    key_sweep = out.points[:, 4] == 0  # num_lidar_points counts key-sweep returns only
    np.testing.assert_array_equal(out.num_lidar_points[2:], (inside & key_sweep[:, None]).sum(axis=0))
    for label in (0, 1, 3):
        assert (out.labels == label).sum() <= {0: 4, 1: 3, 3: 2}[label]
    assert Augmenter().config.gt_sampling is None  # off by default
    with pytest.raises(ValueError, match="gt_database"):
        Augmenter(AugmentConfig(gt_sampling=cfg))


def test_full_pipeline_output_is_a_valid_sample():
    sample = make_sample(14)
    aug = Augmenter(AugmentConfig(image=ImageAugConfig(final_size=(24, 40))))
    for seed in range(3):
        out = aug(sample, np.random.default_rng(seed))
        out.sample.validate()
        assert isinstance(out.params, AugParams)
        assert out.img_aug_rot.shape == (6, 3, 3) and out.img_aug_trans.shape == (6, 3)
        assert (out.img_aug_rot[:, 2] == [0, 0, 1]).all() and (out.img_aug_trans[:, 2] == 0).all()
        r = out.params.bev.matrix()
        np.testing.assert_array_equal(out.bda, r)


def test_image_rotation_is_counter_clockwise_on_screen():
    image = np.zeros((1, 21, 21, 3), np.uint8)
    image[0, 10, 15] = 255  # 5 px right of the centre (10, 10)
    params = ImageAugParams((21, 21), (0, 0), (21, 21), rotation_deg=90.0)
    out, rot, trans = augment_images(image, [params])
    assert np.unravel_index(out[0, ..., 0].argmax(), (21, 21)) == (5, 10)  # now 5 px above the centre
    np.testing.assert_allclose(rot[0, :2, :2] @ [15, 10] + trans[0, :2], [10, 5], atol=1e-9)
