import pytest
import torch

import unilion.autograd as ua
from unilion.kernels.keys import linear_keys
from voxel_cases import RANGE, SHAPE, VOXEL, random_points


def check_against_reference(points, batch, backend, point_range=RANGE, voxel=VOXEL):
    got = ua.voxelize(points, batch, point_range, voxel, backend=backend)
    want = ua.voxelize(points.cpu(), batch.cpu(), point_range, voxel, backend="reference")
    assert got.coords.dtype == torch.int32 and got.point2voxel.dtype == torch.int64
    assert torch.equal(got.coords.cpu(), want.coords), "coords must be bit-identical across backends"
    assert torch.equal(got.point2voxel.cpu(), want.point2voxel)
    assert torch.equal(got.counts.cpu(), want.counts)
    assert got.spatial_shape == want.spatial_shape
    return got


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_random_matches_reference(backend, device, seed, dtype):
    num = [1, 17, 500, 3000, 20000, 777][seed]
    points, batch = random_points(num, (0, 1, 2), seed, device, dtype)
    got = check_against_reference(points, batch, backend)
    keys = linear_keys(got.coords.cpu(), got.spatial_shape)
    assert bool((keys[1:] > keys[:-1]).all()), "coords sorted by key, unique"
    assert int(got.counts.sum()) == int((got.point2voxel >= 0).sum())


def test_reference_semantics():
    # Independent of every backend: hand-computed voxels of a few points.
    points = torch.tensor([[-4.0, -4.0, -2.0, 0], [3.99, 3.99, 1.99, 0], [0.0, 0.0, 0.0, 0], [0.2, 0.1, 0.1, 0],
                           [4.0, 0.0, 0.0, 0]])
    batch = torch.tensor([0, 0, 1, 1, 0])
    v = ua.voxelize(points, batch, RANGE, VOXEL, backend="reference")
    assert v.coords.tolist() == [[0, 0, 0, 0], [0, 15, 15, 15], [1, 8, 8, 8]]
    assert v.point2voxel.tolist() == [0, 1, 2, 2, -1]  # x == 4.0 is the open upper bound
    assert v.counts.tolist() == [1, 1, 2]


def test_empty_input(backend, device):
    points = torch.zeros(0, 5, device=device)
    v = ua.voxelize(points, torch.zeros(0, dtype=torch.long, device=device), RANGE, VOXEL, backend=backend)
    assert v.coords.shape == (0, 4) and v.point2voxel.shape == (0,) and v.counts.shape == (0,)


def test_all_points_in_one_voxel(backend, device):
    points = torch.full((1000, 4), 0.1, device=device)
    v = check_against_reference(points, torch.zeros(1000, dtype=torch.long, device=device), backend)
    assert v.coords.shape == (1, 4) and v.counts.tolist() == [1000]


def test_empty_sample_and_gapped_batch_ids(backend, device):
    points, batch = random_points(2000, (0, 3, 7), 11, device)
    v = check_against_reference(points, batch, backend)
    assert set(v.coords[:, 0].tolist()) == {0, 3, 7}


def test_boundaries_nan_inf(backend, device):
    lo, hi = RANGE[:3], RANGE[3:]
    rows = [list(lo) + [0], [hi[0], 0, 0, 0], [0, hi[1], 0, 0], [0, 0, hi[2], 0],
            [float("nan"), 0, 0, 0], [0, float("inf"), 0, 0], [0, 0, float("-inf"), 0],
            [lo[0] - 1e-6, 0, 0, 0], [hi[0] - 1e-3, 0, 0, 0],
            # one ulp below the upper bound: (x - lo) / size rounds up to the grid size in float32, so the
            # point is dropped, the same way on every backend
            [float(torch.nextafter(torch.tensor(hi[0]), torch.tensor(0.0))), 0, 0, 0]]
    points = torch.tensor(rows, device=device)
    v = check_against_reference(points, torch.zeros(len(rows), dtype=torch.long, device=device), backend)
    assert v.point2voxel.cpu().tolist()[1:8] == [-1] * 7
    assert v.point2voxel[0] >= 0 and v.point2voxel[8] >= 0 and v.point2voxel[9] == -1
    assert v.num_dropped == 8


def test_range_not_at_origin_float64(backend):
    points, batch = random_points(5000, (0, 1), 3, dtype=torch.float64)
    points[:, :3] += torch.tensor([100.0, -50.0, 7.0], dtype=torch.float64)
    point_range = (96.0, -54.0, 5.0, 104.0, -46.0, 9.0)
    check_against_reference(points, batch, backend, point_range, (0.3, 0.3, 0.25))


@pytest.mark.parametrize("call, error, match", [
    (lambda p, b: ua.voxelize(p[:, :2], b, RANGE, VOXEL), ValueError, "points"),
    (lambda p, b: ua.voxelize(p[0], b, RANGE, VOXEL), ValueError, "points"),
    (lambda p, b: ua.voxelize(p.long(), b, RANGE, VOXEL), TypeError, "points"),
    (lambda p, b: ua.voxelize(p, b.float(), RANGE, VOXEL), TypeError, "batch_idx"),
    (lambda p, b: ua.voxelize(p, b[:-1], RANGE, VOXEL), ValueError, "batch_idx"),
    (lambda p, b: ua.voxelize(p, b - 5, RANGE, VOXEL), ValueError, "batch_idx"),
    (lambda p, b: ua.voxelize(p, b, RANGE[:5], VOXEL), ValueError, "point_range"),
    (lambda p, b: ua.voxelize(p, b, (4, 4, 2, -4, -4, -2), VOXEL), ValueError, "point_range"),
    (lambda p, b: ua.voxelize(p, b, RANGE, (0.5, -0.5, 0.25)), ValueError, "voxel_size"),
    (lambda p, b: ua.voxelize(p, b, RANGE, (0.5, 0.0, 0.25)), ValueError, "voxel_size"),
    (lambda p, b: ua.voxelize(p, b, RANGE, (0.5, float("nan"), 0.25)), ValueError, "voxel_size"),
    (lambda p, b: ua.voxelize(p.numpy(), b, RANGE, VOXEL), TypeError, "points"),
])
def test_bad_input(backend, call, error, match):
    points, batch = random_points(10, (0,), 0)
    with ua.use_backend(backend), pytest.raises(error, match=match):
        call(points, batch)
