import math

import pytest
import torch

import unilion.autograd as ua
from unilion.autograd.camera_lift import (MISALIGNMENT_LEVELS, camera_lift, perturb_extrinsics,
                                          project_points_to_cameras)

STRIDE = 8
BINS = (1.0, 21.0, 0.5)  # 40 bins, 1.0 .. 20.5 m
RANGE = (-20.0, -20.0, -3.0, 20.0, 20.0, 5.0)
VOXEL = (0.3, 0.3, 0.25)
FOCAL = 30.0


def rotation_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)), dtype=torch.float64)


def surround_cameras(batch: int, cams: int, height: int, width: int, seed: int = 0, focal: float = FOCAL):
    """Horizontal cameras spread around the ego car, different per sample: (cam2ego, intrinsics)."""
    g = torch.Generator().manual_seed(seed)
    cam2ego = torch.zeros(batch, cams, 4, 4, dtype=torch.float64)
    # camera axes (x right, y down, z forward) for a camera looking along ego +x
    front = torch.tensor(((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)), dtype=torch.float64)
    for b in range(batch):
        for n in range(cams):
            yaw = 2 * math.pi * n / cams + 0.3 * b + 0.05 * float(torch.randn(1, generator=g))
            cam2ego[b, n, :3, :3] = rotation_z(yaw) @ front
            cam2ego[b, n, :3, 3] = torch.tensor((0.5 * math.cos(yaw), 0.5 * math.sin(yaw), 1.5 + 0.1 * b))
            cam2ego[b, n, 3, 3] = 1.0
    intrinsics = torch.zeros(batch, cams, 3, 3, dtype=torch.float64)
    intrinsics[..., 0, 0] = focal
    intrinsics[..., 1, 1] = focal * 1.1
    intrinsics[..., 0, 2] = width * STRIDE / 2 + 0.3
    intrinsics[..., 1, 2] = height * STRIDE / 2 - 0.2
    intrinsics[..., 2, 2] = 1.0
    return cam2ego, intrinsics


def image_augmentation(batch: int, cams: int, scale: float, crop: tuple[float, float], flip_width: float | None):
    """Resize by ``scale``, crop (subtract ``crop``), optionally flip over an image of ``flip_width``."""
    rot = torch.diag(torch.tensor((scale, scale, 1.0), dtype=torch.float64))
    trans = torch.tensor((-crop[0], -crop[1], 0.0), dtype=torch.float64)
    if flip_width is not None:
        flip = torch.tensor(((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), dtype=torch.float64)
        rot, trans = flip @ rot, flip @ trans + torch.tensor((flip_width - 1.0, 0.0, 0.0), dtype=torch.float64)
    return rot.expand(batch, cams, 3, 3).clone(), trans.expand(batch, cams, 3).clone()


def bev_augmentation(batch: int) -> torch.Tensor:
    """Per sample: rotation about z, a flip of y on odd samples, scaling."""
    out = torch.zeros(batch, 4, 4, dtype=torch.float64)
    for b in range(batch):
        flip = torch.diag(torch.tensor((1.0, -1.0 if b % 2 else 1.0, 1.0), dtype=torch.float64))
        out[b, :3, :3] = 1.05 * flip @ rotation_z(0.4 + 0.3 * b)
        out[b, :3, 3] = torch.tensor((0.2, -0.1, 0.05))
        out[b, 3, 3] = 1.0
    return out


def random_inputs(batch, cams, bins, channels, height, width, seed, dtype=torch.float32, ties=False):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(batch, cams, bins, height, width, generator=g, dtype=torch.float64)
    if ties:
        logits = logits.round()  # many exactly equal probabilities
    probs = logits.softmax(dim=2).to(dtype)
    features = torch.randn(batch, cams, channels, height, width, generator=g, dtype=torch.float64).to(dtype)
    return probs, features


def lift(probs, features, cam2ego, intrinsics, rot=None, trans=None, bev=None, backend="reference", **kw):
    kw = {"depth_bins": BINS, "feature_stride": STRIDE, "point_range": RANGE, "voxel_size": VOXEL, **kw}
    return camera_lift(probs, features, cam2ego, intrinsics, rot, trans, bev, backend=backend, **kw)


def keys_of(voxels):
    return voxels.keys()


# -- backends agree with the reference ------------------------------------------------------------------------

CASES = {
    "one-camera": dict(batch=2, cams=1, k=4, aug=False),  # per-sample geometry differs
    "two-samples": dict(batch=2, cams=3, k=4, aug=True),
    "k1-ties": dict(batch=2, cams=2, k=1, aug=False, ties=True),
    "ties-unweighted": dict(batch=1, cams=2, k=4, aug=True, ties=True, weight_by_prob=False),
    # enough pixels and voxels that the Warp CPU launches run in concurrent shards
    "sharded": dict(batch=1, cams=2, k=4, aug=True, size=(24, 48), focal=200.0),
}


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_reference(backend, device, case, dtype):
    cfg = CASES[case]
    (height, width), channels = cfg.get("size", (10, 16)), 8
    batch, cams = cfg["batch"], cfg["cams"]
    probs, features = random_inputs(batch, cams, 40, channels, height, width, seed=len(case), dtype=dtype,
                                    ties=cfg.get("ties", False))
    cam2ego, intrinsics = surround_cameras(batch, cams, height, width, seed=batch, focal=cfg.get("focal", FOCAL))
    rot = trans = bev = None
    if cfg["aug"]:
        rot, trans = image_augmentation(batch, cams, 0.9, (3.0, 5.0), flip_width=width * STRIDE)
        bev = bev_augmentation(batch)
    extra = dict(k=cfg["k"], weight_by_prob=cfg.get("weight_by_prob", True))
    grad = None
    results = []
    for name, dev in ((backend, device), ("reference", "cpu")):
        p = probs.to(dev).requires_grad_()
        f = features.to(dev).requires_grad_()
        cams_dev = [None if t is None else t.to(dev) for t in (cam2ego, intrinsics, rot, trans, bev)]
        out = lift(p, f, *cams_dev, backend=name, **extra)
        if grad is None:
            grad = torch.randn(out.features.shape, generator=torch.Generator().manual_seed(7), dtype=dtype)
        out.features.backward(grad.to(dev))
        p_grad = torch.zeros_like(probs) if p.grad is None else p.grad.cpu()
        results.append((out, p_grad, f.grad.cpu()))
    (got, got_dp, got_df), (want, want_dp, want_df) = results
    assert got.num_voxels > (2048 if case == "sharded" else 10)
    assert torch.equal(got.coords.cpu(), want.coords), "coords must be bit-identical across backends"
    assert got.spatial_shape == want.spatial_shape == ua.grid_shape(RANGE, VOXEL)
    assert got.batch_size == batch and got.features.dtype == dtype
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got.features.detach().cpu(), want.features.detach(), **tol)
    torch.testing.assert_close(got_df, want_df, **tol)
    torch.testing.assert_close(got_dp, want_dp, **tol)
    keys = keys_of(got).cpu()
    assert bool((keys[1:] > keys[:-1]).all()), "coords sorted by key, unique"
    if not extra["weight_by_prob"]:
        assert not got_dp.any()


@pytest.mark.parametrize("case", ["two-samples", "sharded"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_sorted_grouping_matches_reference(monkeypatch, case, dtype):
    """The CUDA way of grouping candidates by voxel (a stable sort), run on the CPU."""
    from unilion.kernels import warp_common as wc
    monkeypatch.setattr(wc, "SORTED_GROUPING", {"cpu", "cuda"})
    test_matches_reference("warp", torch.device("cpu"), case, dtype)


@pytest.fixture
def bounded_calls(monkeypatch):
    """The Warp lift through ``lift_forward_bounded`` (the function the CUDA path replays as a graph) run eagerly
    on the CPU; the list collects one entry per call, so a test can tell that path was the one taken."""
    import unilion.kernels.camera_lift.warp as warp_lift
    calls = []
    bounded = warp_lift.lift_forward_bounded

    def counted(*args, **kwargs):
        calls.append(args[0].shape)
        return bounded(*args, **kwargs)

    monkeypatch.setattr(warp_lift, "BOUNDED_ON_CPU", True)
    monkeypatch.setattr(warp_lift, "lift_forward_bounded", counted)
    return calls


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_bounded_forward_matches_reference(bounded_calls, case, dtype):
    """The sync-free lift, eagerly on the CPU through the whole API, against the reference."""
    test_matches_reference("warp", torch.device("cpu"), case, dtype)
    assert len(bounded_calls) == 1, "the bounded lift must be the path taken"


def test_warp_bounded_forward_without_grad_keeps_nothing(bounded_calls):
    """Plain inputs: the bounded path copies out only coords and features (``take_forward``), the same bits as
    with inputs that need gradients (which also keep the backward's arrays and get their gradients)."""
    probs, features = random_inputs(1, 2, 40, 8, 12, 20, seed=5)
    cams = surround_cameras(1, 2, 12, 20, seed=2, focal=120.0)
    plain = lift(probs, features, *cams, None, None, None, backend="warp")
    p, f = probs.clone().requires_grad_(), features.clone().requires_grad_()
    tracked = lift(p, f, *cams, None, None, None, backend="warp")
    assert len(bounded_calls) == 2 and plain.features.grad_fn is None
    assert torch.equal(plain.coords, tracked.coords) and torch.equal(plain.features, tracked.features.detach())
    tracked.features.sum().backward()
    assert p.grad is not None and f.grad is not None and f.grad.abs().sum() > 0


def bounded_and_launch_results(monkeypatch, bounded: bool, probs, features, cams, **kw):
    """(coords, features, d probs, d features) of the Warp lift on the CPU, bounded or launch by launch."""
    import unilion.kernels.camera_lift.warp as warp_lift
    monkeypatch.setattr(warp_lift, "BOUNDED_ON_CPU", bounded)
    p, f = probs.clone().requires_grad_(), features.clone().requires_grad_()
    out = lift(p, f, *cams, backend="warp", **kw)
    out.features.backward(torch.linspace(-1.0, 1.0, out.features.numel(), dtype=out.features.dtype)
                          .view(out.features.shape))
    return out.coords, out.features.detach(), p.grad, f.grad


@pytest.mark.parametrize("batch, cams, aug", [(1, 1, False), (2, 3, True)])
def test_warp_bounded_forward_is_bit_identical(monkeypatch, bounded_calls, batch, cams, aug):
    """Bounded and launch-by-launch paths give the same bits (the same kernels and sums), B = 2 with different
    geometry per sample included."""
    height, width = 24, 48  # enough pixels for several CPU shards over the capacity
    probs, features = random_inputs(batch, cams, 40, 8, height, width, seed=11)
    cam2ego, intrinsics = surround_cameras(batch, cams, height, width, seed=3, focal=200.0)
    rot = trans = bev = None
    if aug:
        rot, trans = image_augmentation(batch, cams, 0.9, (3.0, 5.0), flip_width=width * STRIDE)
        bev = bev_augmentation(batch)
    cams_ = (cam2ego, intrinsics, rot, trans, bev)
    got = bounded_and_launch_results(monkeypatch, True, probs, features, cams_)
    assert len(bounded_calls) == 1
    want = bounded_and_launch_results(monkeypatch, False, probs, features, cams_)
    assert len(bounded_calls) == 1 and want[0].shape[0] > 2048
    for a, b in zip(got, want):
        assert a.dtype == b.dtype and torch.equal(a, b)


def test_warp_bounded_forward_no_voxels(bounded_calls):
    """Every candidate outside the range: the bounded lift returns no voxels (every row of its capacity skipped)."""
    test_all_outside_gives_empty_voxels("warp", torch.device("cpu"))
    assert len(bounded_calls) == 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_lift_cuda_graph_equals_launches(monkeypatch, dtype):
    """On CUDA the Warp lift replays one graph per input shape: frames with fresh probabilities, features and
    geometry give the launch-by-launch path's bits (``UNILION_CUDA_GRAPHS=0``), forward and feature gradients;
    the probability gradients (float atomics on CUDA) to rounding."""
    import warnings

    from unilion.kernels import cuda_graphs
    height, width = 24, 48
    frames = []
    for seed, batch in ((0, 2), (1, 2), (2, 1), (3, 2)):  # shapes: 2 graphs; seeds: other inputs and geometry
        probs, features = random_inputs(batch, 3, 40, 8, height, width, seed=seed, dtype=dtype)
        cam2ego, intrinsics = surround_cameras(batch, 3, height, width, seed=seed, focal=200.0)
        rot, trans = image_augmentation(batch, 3, 0.9 + 0.02 * seed, (3.0, 5.0), flip_width=width * STRIDE)
        frames.append((probs, features, (cam2ego, intrinsics, rot, trans, bev_augmentation(batch))))
    results = {}
    for graphs in ("1", "0"):
        monkeypatch.setenv("UNILION_CUDA_GRAPHS", graphs)
        cuda_graphs.clear()
        results[graphs] = []
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # a refused graph fails the test
            for probs, features, cams in frames:
                p = probs.cuda().requires_grad_()
                f = features.cuda().requires_grad_()
                out = lift(p, f, *(t.cuda() for t in cams), backend="warp")
                grad = torch.linspace(-1.0, 1.0, out.features.numel(), dtype=dtype, device="cuda")
                out.features.backward(grad.view(out.features.shape))
                results[graphs].append((out.coords, out.features.detach(), f.grad, p.grad))
        assert cuda_graphs.graph_count() == (2 if graphs == "1" else 0)
    for got, want in zip(results["1"], results["0"]):
        assert want[0].shape[0] > 1000
        for a, b in zip(got[:3], want[:3]):
            assert torch.equal(a, b)
        torch.testing.assert_close(got[3], want[3], rtol=1e-5, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
def test_warp_lift_cuda_bad_input_raises_before_any_capture():
    from unilion.kernels import cuda_graphs
    cuda_graphs.clear()
    probs, features = random_inputs(1, 2, 40, 8, 10, 16, seed=0)
    cam2ego, intrinsics = surround_cameras(1, 2, 10, 16)
    probs, features, cam2ego, intrinsics = (t.cuda() for t in (probs, features, cam2ego, intrinsics))
    with pytest.raises(ValueError, match="features"):
        lift(probs, features[..., :-1], cam2ego, intrinsics, backend="warp")
    with pytest.raises(ValueError, match="k"):
        lift(probs, features, cam2ego, intrinsics, backend="warp", k=41)
    with pytest.raises(TypeError, match="weight_by_prob"):
        lift(probs, features, cam2ego, intrinsics, backend="warp", weight_by_prob=1)
    assert cuda_graphs.graph_count() == 0


def test_top_k_tie_rule():
    # ties go to the lower bin: with every probability equal, K = 2 keeps bins 0 and 1
    cam2ego, intrinsics = surround_cameras(1, 1, 1, 1)
    probs = torch.full((1, 1, 40, 1, 1), 0.025, dtype=torch.float64)
    features = torch.ones(1, 1, 1, 1, 1, dtype=torch.float64)
    from unilion.kernels.camera_lift.reference import top_k_bins
    bins, kept = top_k_bins(probs, 2)
    assert bins.tolist() == [0, 1] and kept.tolist() == [0.025, 0.025]
    probs[0, 0, 7] = 0.5
    probs[0, 0, 3] = 0.5
    assert top_k_bins(probs, 3)[0].tolist() == [3, 7, 0]
    for backend in ("warp", "taichi"):
        ref = lift(probs, features, cam2ego, intrinsics, k=3)
        got = lift(probs, features, cam2ego, intrinsics, k=3, backend=backend)
        assert torch.equal(got.coords, ref.coords)


@pytest.mark.parametrize("lanes", [1, 4])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_top_k_lanes_signs_and_ties(monkeypatch, lanes, dtype):
    """The Warp top-k (packed keys for float32, an insertion list for float64), one pixel a thread (the CUDA
    layout) or several: negative values, signed zeros and ties keep the reference's bins and weights."""
    import unilion.kernels.camera_lift.warp as warp_lift
    monkeypatch.setattr(warp_lift, "pixel_lanes", lambda device, hw: lanes)
    batch, cams, height, width = 1, 2, 10, 16
    g = torch.Generator().manual_seed(3)
    probs = (torch.randint(-3, 4, (batch, cams, 40, height, width), generator=g) / 4.0).to(dtype)
    probs[probs == 0] = -0.0  # every zero negative but one bin's: -0.0 and +0.0 tie
    probs[:, :, 5][probs[:, :, 5] == 0] = 0.0
    probs[0, 0, :, 0, 0] = -0.5  # a pixel of equal negative values keeps its lowest bins
    features = torch.randn(batch, cams, 8, height, width, generator=g, dtype=torch.float64).to(dtype)
    cam2ego, intrinsics = surround_cameras(batch, cams, height, width)
    results = []
    for backend in ("warp", "reference"):
        p, f = probs.clone().requires_grad_(), features.clone().requires_grad_()
        out = lift(p, f, cam2ego, intrinsics, backend=backend, k=3)
        out.features.backward(torch.ones_like(out.features))
        results.append((out, p.grad, f.grad))
    (got, got_dp, got_df), (want, want_dp, want_df) = results
    assert got.num_voxels > 10
    assert torch.equal(got.coords, want.coords)
    for a, b in ((got.features, want.features), (got_dp, want_dp), (got_df, want_df)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


# -- geometry against hand-computed points ---------------------------------------------------------------------

def pixel_grid(height: int, width: int):
    """Image pixel (u, v) of every feature pixel: BEVDet's linspace(0, stride * size - 1, size)."""
    u = torch.linspace(0, STRIDE * width - 1, width, dtype=torch.float64)
    v = torch.linspace(0, STRIDE * height - 1, height, dtype=torch.float64)
    return u[None, :].expand(height, width), v[:, None].expand(height, width)


def expected_voxels(bins, cam2ego, intrinsics, height, width, aug=None, bev=None):
    """Hand-computed ego points of one candidate per pixel (bins [B, N, H, W]) -> (points, batch ids)."""
    batch, cams = bins.shape[:2]
    u, v = pixel_grid(height, width)
    points, batch_ids = [], []
    for b in range(batch):
        for n in range(cams):
            uu, vv = u, v
            if aug is not None:  # undo resize + crop + flip: augmented = s * flip(original) - crop (+ flip offset)
                scale, crop, flip_width = aug
                uu = (flip_width - 1.0 - uu) if flip_width is not None else uu
                uu = (uu + crop[0]) / scale
                vv = (vv + crop[1]) / scale
            k = intrinsics[b, n]
            d = BINS[0] + bins[b, n].double() * BINS[2]
            cam = torch.stack(((uu - k[0, 2]) * d / k[0, 0], (vv - k[1, 2]) * d / k[1, 1], d), dim=-1)
            ego = cam.reshape(-1, 3) @ cam2ego[b, n, :3, :3].T + cam2ego[b, n, :3, 3]
            if bev is not None:
                ego = ego @ bev[b, :3, :3].T + bev[b, :3, 3]
            points.append(ego)
            batch_ids.append(torch.full((ego.shape[0],), b))
    return torch.cat(points), torch.cat(batch_ids)


def assert_clear_of_faces(points):
    """The test's points must not sit within 1e-6 m of a voxel face (else rounding decides the voxel)."""
    low = torch.tensor(RANGE[:3], dtype=torch.float64)
    rel = (points - low) / torch.tensor(VOXEL, dtype=torch.float64)
    frac = rel - rel.floor()
    assert bool(((frac > 1e-5) & (frac < 1 - 1e-5)).all())


@pytest.mark.parametrize("augmented", [False, True])
def test_geometry_recovers_known_voxels(backend, augmented):
    batch, cams, height, width, channels = 2, 2, 4, 6, 3
    cam2ego, intrinsics = surround_cameras(batch, cams, height, width, seed=3)
    g = torch.Generator().manual_seed(5)
    bins = torch.randint(0, 40, (batch, cams, height, width), generator=g)
    probs = torch.nn.functional.one_hot(bins, 40).permute(0, 1, 4, 2, 3).double()
    features = torch.randn(batch, cams, channels, height, width, generator=g, dtype=torch.float64)
    rot = trans = bev = None
    aug = None
    if augmented:
        aug = (0.8, (2.0, 3.0), width * STRIDE)
        rot, trans = image_augmentation(batch, cams, aug[0], aug[1], flip_width=aug[2])
        bev = bev_augmentation(batch)
    points, batch_ids = expected_voxels(bins, cam2ego, intrinsics, height, width, aug, bev)
    assert_clear_of_faces(points)
    want = ua.voxelize(points, batch_ids, RANGE, VOXEL, backend="reference")
    assert want.num_dropped < points.shape[0] // 2  # most candidates are inside, some outside
    got = lift(probs, features, cam2ego, intrinsics, rot, trans, bev, backend=backend, k=1)
    assert torch.equal(got.coords, want.coords)
    rows = features.permute(0, 1, 3, 4, 2).reshape(-1, channels)
    want_features = ua.scatter_reduce(rows, want.point2voxel, want.coords.shape[0], "sum", backend="reference")
    torch.testing.assert_close(got.features, want_features)


# -- LiDAR depth maps and their consistency with the lift ----------------------------------------------------

def test_projection_matches_reference(backend, device):
    batch, cams, height, width = 2, 3, 10, 16
    cam2ego, intrinsics = surround_cameras(batch, cams, height, width, seed=1)
    rot, trans = image_augmentation(batch, cams, 0.9, (3.0, 5.0), flip_width=width * STRIDE)
    g = torch.Generator().manual_seed(2)
    points = torch.randn(5000, 5, generator=g) * torch.tensor((8.0, 8.0, 1.0, 1.0, 1.0))
    points[:5, 0] = float("nan")
    batch_idx = torch.randint(0, batch, (5000,), generator=g)
    size = (height * STRIDE, width * STRIDE)
    want = project_points_to_cameras(points, batch_idx, cam2ego, intrinsics, rot, trans, size, backend="reference")
    on_device = [t.to(device) for t in (points, batch_idx, cam2ego, intrinsics, rot, trans)]
    got = project_points_to_cameras(*on_device, size, backend=backend).cpu()
    assert got.shape == (batch, cams, *size) and got.dtype == torch.float32
    assert int((want > 0).sum()) > 500
    assert torch.equal(got, want)


def test_projection_nearest_and_behind(backend):
    cam2ego, intrinsics = surround_cameras(1, 1, 4, 6)
    cam2ego[0, 0, :3, :3] = torch.tensor(((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)))
    cam2ego[0, 0, :3, 3] = torch.tensor((0.5, 0.0, 1.5))
    # the camera looks along ego +x from (0.5, 0, 1.5): ego (x, 0, 1.5) is on its axis at depth x - 0.5
    points = torch.tensor([[10.5, 0.0, 1.5], [5.5, 0.0, 1.5], [20.5, 0.0, 1.5], [-5.0, 0.0, 1.5]],
                          dtype=torch.float64)
    depth = project_points_to_cameras(points, torch.zeros(4, dtype=torch.long), cam2ego, intrinsics, None, None,
                                      (32, 48), backend=backend)
    # all three in front land on the principal point's pixel: the nearest (5 m) wins, the one behind is gone
    row, col = int(math.floor(32 / 2 - 0.2)), int(math.floor(48 / 2 + 0.3))
    assert depth[0, 0, row, col].item() == 5.0
    assert int((depth > 0).sum()) == 1


def test_projection_and_lift_agree(backend):
    """A point on a feature pixel's ray at a bin depth: project it, read its depth bin back from the depth
    map, put a one-hot distribution there, and the lift lands in the point's own voxel."""
    height, width, channels = 6, 7, 2
    cam2ego, intrinsics = surround_cameras(2, 2, height, width, seed=4)
    u, v = pixel_grid(height, width)
    # (b, n, row, col, bin); these pixels sit >= 0.17 px away from integer image coordinates, so the depth
    # map's floor(u), floor(v) is unambiguous
    chosen = [(0, 0, 2, 3, 17), (0, 1, 4, 5, 30), (1, 0, 1, 4, 12), (1, 1, 3, 2, 24)]
    bins = torch.zeros(2, 2, height, width, dtype=torch.long)
    for b, n, i, j, k in chosen:
        bins[b, n, i, j] = k
    points, batch_ids = expected_voxels(bins, cam2ego, intrinsics, height, width)
    flat = torch.tensor([((b * 2 + n) * height + i) * width + j for b, n, i, j, _ in chosen])
    points, batch_ids = points[flat], batch_ids[flat]
    assert_clear_of_faces(points)
    depth = project_points_to_cameras(points.float(), batch_ids, cam2ego, intrinsics, None, None,
                                      (height * STRIDE, width * STRIDE), backend=backend)
    probs = torch.zeros(2, 2, 40, height, width, dtype=torch.float64)
    probs[:, :, 0] = 1.0  # every other pixel: bin 0, whose voxels are ignored below
    for b, n, i, j, k in chosen:
        d = depth[b, n, int(v[i, j]), int(u[i, j])].item()
        read_bin = round((d - BINS[0]) / BINS[2])
        assert read_bin == k
        probs[b, n, :, i, j] = 0.0
        probs[b, n, read_bin, i, j] = 1.0
    features = torch.zeros(2, 2, channels, height, width, dtype=torch.float64)
    for b, n, i, j, _ in chosen:
        features[b, n, :, i, j] = 1.0
    got = lift(probs, features, cam2ego, intrinsics, backend=backend, k=1)
    lit = got.coords[got.features[:, 0] > 0]
    want = ua.voxelize(points, batch_ids, RANGE, VOXEL, backend="reference")
    assert torch.equal(lit, want.coords)


# -- gradients -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("weight_by_prob", [True, False])
def test_gradcheck_float64(backend, weight_by_prob):
    batch, cams, height, width = 2, 1, 3, 4
    cam2ego, intrinsics = surround_cameras(batch, cams, height, width, seed=6)
    probs, features = random_inputs(batch, cams, 12, 3, height, width, seed=9, dtype=torch.float64)
    # distinct probabilities, far apart compared with gradcheck's eps: the kept set never changes
    probs = torch.randperm(probs.numel(), generator=torch.Generator().manual_seed(1)).double().view_as(probs) * 1e-3
    probs.requires_grad_()
    features.requires_grad_()

    def fn(p, f):
        return lift(p, f, cam2ego, intrinsics, backend=backend, depth_bins=(2.0, 8.0, 0.5), k=4,
                    weight_by_prob=weight_by_prob).features

    assert fn(probs, features).shape[0] > 5
    assert torch.autograd.gradcheck(fn, (probs, features))


def test_grad_flows_only_to_kept_bins(backend):
    cam2ego, intrinsics = surround_cameras(1, 2, 4, 6)
    probs, features = random_inputs(1, 2, 40, 4, 4, 6, seed=3, dtype=torch.float64)
    probs.requires_grad_()
    out = lift(probs, features, cam2ego, intrinsics, backend=backend, k=4)
    out.features.sum().backward()
    kept = torch.zeros_like(probs, dtype=torch.bool)
    kept.scatter_(2, torch.topk(probs.detach(), 4, dim=2).indices, True)
    assert not probs.grad[~kept].any()
    assert int((probs.grad != 0).sum()) > 0


# -- edge cases ----------------------------------------------------------------------------------------------

def test_pixels_outside_the_range_make_no_voxels(backend):
    height, width, channels = 4, 6, 3
    cam2ego, intrinsics = surround_cameras(1, 2, height, width, seed=2)
    bins = torch.full((1, 2, height, width), 10)  # 6 m: inside (-8, 8) in x, y and (-3, 5) in z
    bins[:, :, :, ::2] = 39  # 20.5 m: beyond the +-8 m range whatever the direction
    probs = torch.nn.functional.one_hot(bins, 40).permute(0, 1, 4, 2, 3).double()
    features = torch.randn(1, 2, channels, height, width, dtype=torch.float64)
    small = dict(point_range=(-8.0, -8.0, -3.0, 8.0, 8.0, 5.0), k=1)
    base = lift(probs, features, cam2ego, intrinsics, backend=backend, **small)
    noisy = features.clone()
    noisy[:, :, :, :, ::2] = 1e6
    noisy.requires_grad_()
    out = lift(probs, noisy, cam2ego, intrinsics, backend=backend, **small)
    assert out.num_voxels > 0 and torch.equal(out.coords, base.coords)
    torch.testing.assert_close(out.features.detach(), base.features)
    out.features.sum().backward()
    assert not noisy.grad[:, :, :, :, ::2].any() and noisy.grad[:, :, :, :, 1::2].all()


def test_all_outside_gives_empty_voxels(backend, device):
    cam2ego, intrinsics = surround_cameras(2, 1, 3, 4)
    cam2ego[..., 2, 3] = 100.0  # cameras 100 m up: every candidate is above the range
    cam2ego, intrinsics = cam2ego.to(device), intrinsics.to(device)
    probs, features = random_inputs(2, 1, 40, 5, 3, 4, seed=0)
    probs = probs.to(device).requires_grad_()
    features = features.to(device).requires_grad_()
    out = lift(probs, features, cam2ego, intrinsics, backend=backend)
    assert isinstance(out, ua.SparseVoxels)
    assert out.num_voxels == 0 and out.features.shape == (0, 5) and out.coords.shape == (0, 4)
    assert out.batch_size == 2 and out.spatial_shape == ua.grid_shape(RANGE, VOXEL)
    out.features.sum().backward()
    assert not features.grad.any()
    assert probs.grad is None or not probs.grad.any()


def test_default_grid_and_dtypes():
    cam2ego, intrinsics = surround_cameras(1, 1, 2, 3)
    probs = torch.rand(1, 1, 118, 2, 3).softmax(2)
    features = torch.randn(1, 1, 4, 2, 3, dtype=torch.float16)
    out = camera_lift(probs, features, cam2ego, intrinsics, None, None, None, backend="reference")
    assert out.spatial_shape == (32, 360, 360)
    assert out.features.dtype == torch.float32  # features * probabilities promotes
    out64 = camera_lift(probs.double(), features.float(), cam2ego, intrinsics, None, None, None)
    assert out64.features.dtype == torch.float64


@pytest.mark.parametrize("change, error, match", [
    (dict(k=41), ValueError, "k"),
    (dict(k=0), ValueError, "k"),
    (dict(probs=lambda p: p[0]), ValueError, "depth_probs"),
    (dict(probs=lambda p: p[:, :, :30]), ValueError, "depth_probs"),
    (dict(probs=lambda p: (p * 100).long()), TypeError, "depth_probs"),
    (dict(features=lambda f: f[:, :1]), ValueError, "features"),
    (dict(features=lambda f: f[..., :2]), ValueError, "features"),
    (dict(features=lambda f: f.long()), TypeError, "features"),
    (dict(intrinsics=lambda k: k[:, :1]), ValueError, "intrinsics"),
    (dict(intrinsics=lambda k: k * torch.tensor([1.0, 1.0, 0.0]).view(3, 1)), ValueError, "intrinsics"),
    (dict(intrinsics=lambda k: k[..., :2]), ValueError, "intrinsics"),
    (dict(cam2ego=lambda c: c[:1]), ValueError, "cam2ego"),
    (dict(cam2ego=lambda c: c.long()), TypeError, "cam2ego"),
    (dict(rot=lambda r: r[:, :, :2]), ValueError, "img_aug_rot"),
    (dict(rot=lambda r: r * 0), ValueError, "img_aug_rot"),
    (dict(rot=lambda r: r + torch.tensor([0.0, 0.0, 0.1]).view(3, 1) * torch.tensor([0.0, 0.0, 1.0])),
     ValueError, "img_aug_rot"),
    (dict(trans=lambda t: t[..., :2]), ValueError, "img_aug_trans"),
    (dict(bev=lambda b: b[:, :3]), ValueError, "bev_aug"),
    (dict(depth_bins=(1.0, 21.0, -0.5)), ValueError, "depth_bins"),
    (dict(feature_stride=0), ValueError, "feature_stride"),
    (dict(voxel_size=(0.3, 0.3)), ValueError, "voxel_size"),
    (dict(point_range=(0, 0, 0, -1, 1, 1)), ValueError, "point_range"),
    (dict(weight_by_prob=1), TypeError, "weight_by_prob"),
])
def test_argument_errors(change, error, match):
    height, width = 3, 4
    probs, features = random_inputs(2, 2, 40, 3, height, width, seed=0)
    cam2ego, intrinsics = surround_cameras(2, 2, height, width)
    rot, trans = image_augmentation(2, 2, 1.0, (0.0, 0.0), None)
    tensors = dict(probs=probs, features=features, cam2ego=cam2ego, intrinsics=intrinsics, rot=rot, trans=trans,
                   bev=bev_augmentation(2))
    options = {}
    for key, value in change.items():
        if key in tensors:
            tensors[key] = value(tensors[key])
        else:
            options[key] = value
    with pytest.raises(error, match=match):
        lift(tensors["probs"], tensors["features"], tensors["cam2ego"], tensors["intrinsics"], tensors["rot"],
             tensors["trans"], tensors["bev"], **options)


@pytest.mark.parametrize("change, error, match", [
    (dict(points=lambda p: p[:, :2]), ValueError, "points"),
    (dict(points=lambda p: p.long()), TypeError, "points"),
    (dict(batch_idx=lambda i: i + 5), ValueError, "batch_idx"),
    (dict(batch_idx=lambda i: i[:-1]), ValueError, "batch_idx"),
    (dict(image_size=(32,)), ValueError, "image_size"),
    (dict(intrinsics=lambda k: k[:, :1]), ValueError, "intrinsics"),
    (dict(cam2ego=lambda c: c * 0), ValueError, "cam2ego"),
])
def test_projection_argument_errors(change, error, match):
    cam2ego, intrinsics = surround_cameras(2, 2, 4, 6)
    args = dict(points=torch.randn(10, 3), batch_idx=torch.zeros(10, dtype=torch.long), cam2ego=cam2ego,
                intrinsics=intrinsics, image_size=(32, 48))
    for key, value in change.items():
        args[key] = value(args[key]) if callable(value) else value
    with pytest.raises(error, match=match):
        project_points_to_cameras(args["points"], args["batch_idx"], args["cam2ego"], args["intrinsics"], None, None,
                                  args["image_size"])


# -- misalignment ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("level", ["low", "middle", "high", (2.0, 0.25)])
def test_perturb_extrinsics(level):
    cam2ego, _ = surround_cameras(2, 6, 4, 6)
    yaw_deg, shift = MISALIGNMENT_LEVELS[level] if isinstance(level, str) else level
    out = perturb_extrinsics(cam2ego, level, torch.Generator().manual_seed(3))
    again = perturb_extrinsics(cam2ego, level, torch.Generator().manual_seed(3))
    other = perturb_extrinsics(cam2ego, level, torch.Generator().manual_seed(4))
    assert torch.equal(out, again) and not torch.equal(out, other)
    assert out.shape == cam2ego.shape and out.dtype == cam2ego.dtype
    # the camera's forward axis turned by exactly the yaw about the vertical; height and tilt unchanged
    before, after = cam2ego[..., :3, 2], out[..., :3, 2]
    turn = torch.atan2(after[..., 1], after[..., 0]) - torch.atan2(before[..., 1], before[..., 0])
    turn = torch.remainder(turn + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(turn.abs(), torch.full_like(turn, math.radians(yaw_deg)))
    assert bool((turn > 0).any() and (turn < 0).any())  # random sign per camera
    moved = out[..., :3, 3] - cam2ego[..., :3, 3]
    torch.testing.assert_close(moved[..., :2].norm(dim=-1), torch.full(moved.shape[:-1], shift, dtype=torch.float64))
    assert not moved[..., 2].any()
    torch.testing.assert_close(out[..., 3, :], cam2ego[..., 3, :])


def test_perturb_extrinsics_errors():
    cam2ego, _ = surround_cameras(1, 2, 4, 6)
    with pytest.raises(ValueError, match="level"):
        perturb_extrinsics(cam2ego, "extreme")
    with pytest.raises(ValueError, match="level"):
        perturb_extrinsics(cam2ego, (-1.0, 0.1))
    with pytest.raises(ValueError, match="cam2ego"):
        perturb_extrinsics(cam2ego[..., :3], "low")
    with pytest.raises(TypeError, match="generator"):
        perturb_extrinsics(cam2ego, "low", generator=3)


def test_misaligned_lift_moves_voxels():
    height, width = 4, 6
    cam2ego, intrinsics = surround_cameras(1, 2, height, width)
    probs, features = random_inputs(1, 2, 40, 2, height, width, seed=1)
    aligned = lift(probs, features, cam2ego, intrinsics)
    shifted = lift(probs, features, perturb_extrinsics(cam2ego, "high", torch.Generator().manual_seed(0)),
                   intrinsics)
    assert not torch.equal(aligned.coords, shifted.coords)
