import pytest
import torch

import unilion.autograd as ua
from unilion.kernels.keys import linear_keys
from voxel_cases import random_coords

SHAPE = (9, 20, 23)


def make_voxels(num, batch_size, seed, channels=4, unique=False, device="cpu", dtype=torch.float32):
    coords = random_coords(num, batch_size, SHAPE, seed, unique=unique, device=device)
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(coords.shape[0], channels, generator=g, dtype=torch.float64).to(dtype).to(device)
    return ua.SparseVoxels(features, coords, SHAPE, batch_size)


@pytest.mark.parametrize("downscale", [(1, 1, 1), (2, 2, 2), (1, 1, 2), (3, 2, 1), (23, 20, 9)])
@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
@pytest.mark.parametrize("num", [0, 1, 300, 4000])
def test_matches_reference(backend, device, downscale, reduce, num):
    voxels = make_voxels(num, 3, seed=num, device=device)
    got = ua.merge(voxels, downscale, reduce, backend=backend)
    want = ua.merge(voxels.to("cpu"), downscale, reduce, backend="reference")
    assert torch.equal(got.voxels.coords.cpu(), want.voxels.coords)
    assert torch.equal(got.inverse.cpu(), want.inverse)
    assert torch.equal(got.counts.cpu(), want.counts)
    torch.testing.assert_close(got.voxels.features.cpu(), want.voxels.features, rtol=1e-5, atol=1e-5)
    assert got.voxels.spatial_shape == want.voxels.spatial_shape


def test_reference_semantics():
    coords = torch.tensor([[0, 1, 2, 3], [0, 1, 3, 2], [1, 1, 2, 3], [0, 1, 2, 3]], dtype=torch.int32)
    features = torch.tensor([[1.0], [2.0], [4.0], [8.0]])
    voxels = ua.SparseVoxels(features, coords, (2, 4, 4), 2)
    same = ua.merge(voxels, backend="reference")
    assert same.voxels.coords.tolist() == [[0, 1, 2, 3], [0, 1, 3, 2], [1, 1, 2, 3]]
    assert same.voxels.features.flatten().tolist() == [9.0, 2.0, 4.0] and same.inverse.tolist() == [0, 1, 2, 0]
    down = ua.merge(voxels, (2, 2, 2), backend="reference")
    assert down.voxels.spatial_shape == (1, 2, 2)
    assert down.voxels.coords.tolist() == [[0, 0, 1, 1], [1, 0, 1, 1]]
    assert down.voxels.features.flatten().tolist() == [11.0, 4.0] and down.counts.tolist() == [3, 1]


def test_sorted_unique_and_samples_never_mix(backend):
    voxels = make_voxels(3000, 4, seed=7)
    merged = ua.merge(voxels, (2, 2, 2), backend=backend)
    keys = linear_keys(merged.voxels.coords, merged.voxels.spatial_shape)
    assert bool((keys[1:] > keys[:-1]).all())
    assert torch.equal(merged.voxels.coords[merged.inverse, 0], voxels.coords[:, 0])


@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
def test_gradcheck_merge_and_expand(backend, reduce):
    voxels = make_voxels(60, 2, seed=3, channels=3, dtype=torch.float64)
    features = (voxels.features + torch.linspace(0, 1e-2, voxels.features.numel(), dtype=torch.float64)
                .view_as(voxels.features)).requires_grad_()

    def merge_then_expand(f):
        merged = ua.merge(voxels.replace(features=f), (2, 2, 2), reduce, backend=backend)
        return merged.voxels.features, ua.expand(merged.voxels.features * 2, merged.inverse, backend=backend)

    assert torch.autograd.gradcheck(merge_then_expand, (features,))


def test_expand_is_gather(backend):
    voxels = make_voxels(500, 2, seed=1)
    merged = ua.merge(voxels, (2, 2, 1), "mean", backend=backend)
    back = ua.expand(merged.voxels.features, merged.inverse, backend=backend)
    assert torch.equal(back, merged.voxels.features[merged.inverse])


@pytest.mark.parametrize("call, error, match", [
    (lambda v: ua.merge(v, (2, 0, 2)), ValueError, "downscale"),
    (lambda v: ua.merge(v, (2, 2)), ValueError, "downscale"),
    (lambda v: ua.merge(v, (2.0, 2, 2)), TypeError, "downscale"),
    (lambda v: ua.merge(v, (2, 2, 2), "prod"), ValueError, "reduce"),
    (lambda v: ua.merge(v.features), TypeError, "voxels"),
    (lambda v: ua.expand(v.features, torch.tensor([0, 99])), ValueError, "index"),
])
def test_bad_input(backend, call, error, match):
    voxels = make_voxels(20, 1, seed=0)
    with ua.use_backend(backend), pytest.raises(error, match=match):
        call(voxels)
