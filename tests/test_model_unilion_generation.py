"""Voxel generation: top-ratio selection by mean feature (ties by key), diagonal diffusion clamped to the grid,
zero features, merge of originals and copies."""

from __future__ import annotations

import pytest
import torch

import unilion.autograd as ua
from unilion.model.voxel_generation import (DIFFUSION_OFFSETS, VoxelGeneration, diffuse_coords, generate_voxels,
                                            select_top_voxels)
from unilion_model_cases import is_sorted_unique, random_voxels

SHAPE = (4, 6, 6)  # (Z, Y, X)


def hand_made() -> tuple[ua.SparseVoxels, list[int]]:
    """Two samples (rows deliberately not sorted by key). Sample 0: 10 voxels, quota 2 -> the corner voxel
    (x, y, z) = (0, 0, 1) and the border voxel (5, 3, 2). Sample 1: 5 voxels, quota 1; two tie for the top
    mean and the smaller key, (2, 1, 0), must win over (4, 4, 3), which comes first in the rows."""
    rows = [  # (b, z, y, x), mean feature
        ((0, 3, 5, 5), 0.1), ((0, 1, 0, 0), 5.0), ((0, 0, 2, 2), 0.3), ((0, 2, 3, 5), 4.0), ((0, 1, 1, 1), -1.0),
        ((0, 3, 0, 4), 0.2), ((0, 0, 0, 3), 3.9), ((0, 2, 4, 1), -2.0), ((0, 1, 1, 0), 0.0), ((0, 0, 5, 0), 1.0),
        ((1, 3, 4, 4), 7.0), ((1, 0, 1, 2), 7.0), ((1, 2, 2, 2), 1.0), ((1, 1, 3, 3), -7.0), ((1, 0, 0, 0), 6.9),
    ]
    coords = torch.tensor([r[0] for r in rows], dtype=torch.int32)
    mean = torch.tensor([r[1] for r in rows])
    features = torch.stack((mean + 0.5, mean - 0.5), 1)  # channel mean = ``mean``, channels differ
    return ua.SparseVoxels(features, coords, SHAPE, 2), [1, 3, 11]


def xyz_set_list(coords: torch.Tensor) -> list[tuple[int, ...]]:
    return [tuple(int(v) for v in c) for c in coords]


def xyz_set(coords: torch.Tensor) -> set[tuple[int, ...]]:
    return set(xyz_set_list(coords))


def test_selects_top_ratio_by_mean_feature_ties_by_key():
    voxels, want = hand_made()
    assert select_top_voxels(voxels, 0.2).tolist() == want
    assert select_top_voxels(voxels, 0.0).numel() == 0
    assert sorted(select_top_voxels(voxels, 1.0).tolist()) == list(range(15))


def test_quota_is_floor_of_ratio_per_sample_with_an_empty_sample():
    voxels = random_voxels([5, 0, 15, 4, 50], SHAPE, 3, seed=0)
    rows = select_top_voxels(voxels, 0.2)
    assert torch.bincount(voxels.coords[rows, 0].long(), minlength=5).tolist() == [1, 0, 3, 0, 10]
    score = voxels.features.mean(1)
    for b in range(5):
        mask = voxels.coords[:, 0] == b
        chosen = rows[voxels.coords[rows, 0] == b]
        if chosen.numel():  # every chosen voxel beats every unchosen one of its sample
            rest = mask.clone()
            rest[chosen] = False
            assert score[chosen].min() >= score[rest].max()


def test_diffusion_offsets_and_clamping_at_the_border():
    assert DIFFUSION_OFFSETS == ((-1, -1, 0), (1, 1, 0), (1, -1, 0), (-1, 1, 0))
    sel = torch.tensor([[0, 1, 0, 0], [0, 2, 3, 5]], dtype=torch.int32)  # (x, y, z) = (0, 0, 1) and (5, 3, 2)
    got = diffuse_coords(sel, SHAPE).tolist()
    assert got == [  # offset-major: (-1,-1), (1,1), (1,-1), (-1,1) in (x, y); z unchanged; (b, z, y, x)
        [0, 1, 0, 0], [0, 2, 2, 4],
        [0, 1, 1, 1], [0, 2, 4, 5],
        [0, 1, 0, 1], [0, 2, 2, 5],
        [0, 1, 1, 0], [0, 2, 4, 4],
    ]


def test_generated_voxels_on_the_hand_made_example():
    voxels, chosen = hand_made()
    features = voxels.features.clone().requires_grad_()
    merged = generate_voxels(voxels.replace(features=features), ratio=0.2)
    out = merged.voxels
    diffused = {(0, 1, 0, 0), (0, 1, 1, 1), (0, 1, 0, 1), (0, 1, 1, 0),  # around (x, y, z) = (0, 0, 1)
                (0, 2, 2, 4), (0, 2, 4, 5), (0, 2, 2, 5), (0, 2, 4, 4),  # around (5, 3, 2), clamped at x = 5
                (1, 0, 0, 1), (1, 0, 2, 3), (1, 0, 0, 3), (1, 0, 2, 1)}  # around (2, 1, 0) of sample 1
    originals = xyz_set(voxels.coords)
    assert xyz_set(out.coords) == originals | diffused
    assert out.num_voxels == len(originals | diffused) and is_sorted_unique(out)
    assert out.spatial_shape == SHAPE and out.batch_size == 2
    index = {c: i for i, c in enumerate(xyz_set_list(out.coords))}
    for row, c in enumerate(xyz_set_list(voxels.coords)):  # originals keep their features (copies add zeros)
        torch.testing.assert_close(out.features[index[c]], voxels.features[row])
    for c in diffused - originals:
        assert out.features[index[c]].abs().max() == 0
    assert merged.inverse.shape[0] == voxels.num_voxels + 4 * len(chosen)
    out.features.sum().backward()
    torch.testing.assert_close(features.grad, torch.ones_like(features))


def test_generation_with_downscale_equals_generate_then_merge():
    voxels = random_voxels([40, 0, 25], SHAPE, 5, seed=3)
    gen = VoxelGeneration(0.2)
    down = gen(voxels, downscale=(1, 1, 2))
    full = gen(voxels)
    want = ua.merge(full.voxels, (1, 1, 2), "sum").voxels
    assert down.voxels.spatial_shape == (2, 6, 6)
    assert torch.equal(down.voxels.coords, want.coords)
    torch.testing.assert_close(down.voxels.features, want.features)
    assert (down.voxels.coords[:, 0] == 1).sum() == 0  # the empty sample stays empty


def test_deterministic_and_argument_checks():
    voxels = random_voxels([60, 30], SHAPE, 4, seed=4)
    a, b = generate_voxels(voxels), generate_voxels(voxels)
    assert torch.equal(a.voxels.coords, b.voxels.coords) and torch.equal(a.voxels.features, b.voxels.features)
    with pytest.raises(ValueError, match="ratio"):
        VoxelGeneration(1.5)
    with pytest.raises(ValueError, match="ratio"):
        select_top_voxels(voxels, -0.1)
    empty = random_voxels([0, 0], SHAPE, 4, seed=5)
    assert generate_voxels(empty).voxels.num_voxels == 0
