import pytest
import torch

import unilion.autograd as ua
from unilion.kernels.window_partition.layout import window_layout
from unilion.kernels.window_partition.reference import order_keys
from voxel_cases import random_coords

SHAPE = (8, 30, 27)


def make_voxels(num, batch_size, seed, channels=3, unique=True, device="cpu", dtype=torch.float32, shape=SHAPE):
    coords = random_coords(num, batch_size, shape, seed, unique=unique, device=device)
    features = torch.randn(coords.shape[0], channels, dtype=dtype, device=device)
    return ua.SparseVoxels(features, coords, shape, batch_size)


CASES = [  # (num, batch_size, window, group_size, shifted, unique coords)
    (0, 2, (5, 5, 8), 16, False, True),
    (1, 1, (5, 5, 8), 16, True, True),
    (500, 2, (5, 5, 8), 64, False, True),
    (500, 2, (5, 5, 8), 64, True, True),
    (3000, 3, (7, 3, 2), 1, True, True),
    (3000, 3, (13, 13, 8), 4096, False, True),  # G larger than every sample
    (2000, 2, (4, 6, 3), 37, True, False),  # duplicate coords: ties keep input order
    (6000, 4, (1, 1, 1), 100, False, True),
]


@pytest.mark.parametrize("case", CASES)
def test_matches_reference(backend, device, case):
    num, batch_size, window, group_size, shifted, unique = case
    voxels = make_voxels(num, batch_size, seed=num + group_size, unique=unique, device=device)
    got = ua.window_partition(voxels, window, group_size, shifted, backend=backend)
    want = ua.window_partition(voxels.to("cpu"), window, group_size, shifted, backend="reference")
    for name in ("gather_x", "scatter_x", "gather_y", "scatter_y"):
        assert torch.equal(getattr(got, name).cpu(), getattr(want, name)), name


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("order", ["x", "y"])
def test_partition_properties(backend, case, order):
    num, batch_size, window, group_size, shifted, unique = case
    voxels = make_voxels(num, batch_size, seed=num + 1, unique=unique)
    part = ua.window_partition(voxels, window, group_size, shifted, backend=backend)
    gather, scatter = part._maps(order)
    n = voxels.num_voxels
    batch = voxels.coords[:, 0].long()
    counts = torch.bincount(batch, minlength=batch_size)
    assert gather.shape[0] == int(((counts + group_size - 1) // group_size * group_size).sum())
    assert gather.shape[0] % group_size == 0
    # every real voxel sits in exactly one slot, and that slot holds it
    assert torch.equal(torch.sort(scatter).values, torch.unique(scatter)) and scatter.shape[0] == n
    assert torch.equal(gather[scatter], torch.arange(n))
    # each group holds voxels of one sample only, and every gathered voxel is real
    groups = batch[gather].view(-1, group_size)
    assert bool((groups == groups[:, :1]).all())
    assert set(gather.tolist()) == set(range(n))
    # real slots are in sort order
    keys = order_keys(voxels.coords, window_layout(SHAPE, window, shifted), y_major=order == "y")
    real = torch.zeros(gather.shape[0], dtype=torch.bool)
    real[scatter] = True
    assert bool((keys[gather[real]].diff() >= 0).all())


def test_reference_order_and_padding():
    # One sample, 2x1x1 windows over x: X order walks window by window, x-major inside a window.
    coords = torch.tensor([[0, 0, 0, 3], [0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 1, 1]], dtype=torch.int32)
    voxels = ua.SparseVoxels(torch.zeros(5, 1), coords, (1, 2, 4), 1)
    part = ua.window_partition(voxels, (2, 2, 1), 4, backend="reference")
    # window 0 (x in 0..1): (x0,y0) (x0,y1) (x1,y0) (x1,y1); window 1: (x3, y0)
    assert part.gather_x.tolist()[:5] == [1, 2, 3, 4, 0]
    assert part.gather_x.tolist()[5:] == [2, 3, 4]  # padding: the same slots one group earlier
    assert part.gather_y.tolist()[:5] == [1, 3, 2, 4, 0]  # Y order: y-major inside the window


def test_shift_moves_window_borders():
    coords = torch.tensor([[0, 0, 0, x] for x in range(6)], dtype=torch.int32)
    voxels = ua.SparseVoxels(torch.zeros(6, 1), coords, (1, 1, 6), 1)
    layout = window_layout((1, 1, 6), (4, 1, 1), shifted=True)
    assert layout.shift == (2, 0, 0) and layout.num_windows == (2, 1, 1)
    keys = order_keys(voxels.coords, layout, y_major=False)
    assert (keys // 4).tolist() == [0, 0, 1, 1, 1, 1]  # x + 2 crosses the border at x = 2


def test_group_ungroup_round_trip_and_gradcheck(backend):
    voxels = make_voxels(200, 2, seed=4, dtype=torch.float64)
    part = ua.window_partition(voxels, (5, 5, 8), 32, True, backend=backend)
    for order in ("x", "y"):
        grouped = part.group(voxels.features, order)
        assert grouped.shape == (part.num_groups(order), 32, 3)
        assert torch.equal(part.ungroup(grouped, order), voxels.features)
    f = voxels.features.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: part.ungroup(part.group(x, "x") * 3.0, "y"), (f,))
    assert torch.autograd.gradcheck(lambda x: part.group(x, "y"), (f,))
    # padded copies get no gradient: the scatter takes each voxel's own slot only
    grouped = part.group(voxels.features, "x").detach().requires_grad_()
    part.ungroup(grouped, "x").sum().backward()
    assert int(grouped.grad.sum()) == voxels.num_voxels * voxels.num_channels


@pytest.mark.parametrize("call, error, match", [
    (lambda v: ua.window_partition(v, (5, 0, 8), 16), ValueError, "window_shape"),
    (lambda v: ua.window_partition(v, (5, 5), 16), ValueError, "window_shape"),
    (lambda v: ua.window_partition(v, (5, 5, 8), 0), ValueError, "group_size"),
    (lambda v: ua.window_partition(v, (5, 5, 8), -4), ValueError, "group_size"),
    (lambda v: ua.window_partition(v, (5, 5, 8), 2.5), TypeError, "group_size"),
    (lambda v: ua.window_partition(v.coords, (5, 5, 8), 16), TypeError, "voxels"),
    (lambda v: ua.window_partition(v, (5, 5, 8), 16).group(v.features, "z"), ValueError, "order"),
    (lambda v: ua.window_partition(v, (5, 5, 8), 16).group(v.features[1:]), ValueError, "features"),
])
def test_bad_input(backend, call, error, match):
    voxels = make_voxels(50, 1, seed=0)
    with ua.use_backend(backend), pytest.raises(error, match=match):
        call(voxels)
