"""LiDAR encoder (dynamic VFE in 3D): the 11 point features, agreement with a plain-torch VFE, shapes per config,
gradients, empty samples, dropped points, determinism."""

from __future__ import annotations

import pytest
import torch

from unilion.model.config import load_config
from unilion.model.lidar_encoder import LidarEncoder

TINY = load_config("tiny")


def scene(num_points: int, batch_size: int, seed: int, half: float = 30.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Points (x, y, z, intensity, dt) partly outside the tiny range, random batch ids."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(num_points, 2, generator=g) * 2 * half - half
    z = torch.rand(num_points, 1, generator=g) * 9 - 3.5
    extra = torch.rand(num_points, 2, generator=g)
    return torch.cat([xy, z, extra], 1), torch.randint(0, batch_size, (num_points,), generator=g)


def encoder(config=TINY, seed: int = 0, **kwargs) -> LidarEncoder:
    torch.manual_seed(seed)
    if kwargs:
        return LidarEncoder(config.grid.point_range, config.grid.voxel_size, **kwargs)
    return LidarEncoder.from_config(config)


def reference_vfe(enc: LidarEncoder, points: torch.Tensor, batch_idx: torch.Tensor):
    """The same VFE in plain torch (torch.unique + Tensor.scatter_reduce), sharing ``enc``'s layers."""
    x0, y0, z0 = enc.point_range[:3]
    vx, vy, vz = enc.voxel_size
    zs, ys, xs = enc.spatial_shape
    xyz = points[:, :3].double()
    cell = torch.floor((xyz - torch.tensor([x0, y0, z0], dtype=torch.float64))
                       / torch.tensor([vx, vy, vz], dtype=torch.float64)).long()
    inside = ((cell >= 0) & (cell < torch.tensor([xs, ys, zs]))).all(1)
    cell, pts, b = cell[inside], points[inside], batch_idx[inside].long()
    keys = ((b * zs + cell[:, 2]) * ys + cell[:, 1]) * xs + cell[:, 0]
    unique, inverse = torch.unique(keys, return_inverse=True)
    m = unique.shape[0]
    p = pts[:, :3]
    mean = torch.zeros(m, 3).index_add_(0, inverse, p) / torch.bincount(inverse, minlength=m)[:, None]
    centre = (cell.float() + 0.5) * torch.tensor([vx, vy, vz]) + torch.tensor([x0, y0, z0])
    x = torch.cat([pts[:, :5], p - mean[inverse], p - centre], 1)
    for layer in enc.pfn_layers:
        y = torch.relu(layer.norm(layer.linear(x)))
        pooled = torch.full((m, y.shape[1]), -torch.inf).scatter_reduce(
            0, inverse[:, None].expand_as(y), y, "amax", include_self=True)
        x = pooled if layer.last else torch.cat([y, pooled[inverse]], 1)
    coords = torch.stack([unique // (zs * ys * xs), unique // (ys * xs) % zs, unique // xs % ys, unique % xs], 1)
    return x, coords.int()


def test_point_features_are_the_eleven_values():
    enc = encoder()
    # two points in voxel (x, y, z) = (64, 64, 6) of the tiny grid (0.4, 0.4, 0.5 from (-25.6, -25.6, -3))
    points = torch.tensor([[0.05, 0.10, 0.20, 0.5, 0.1], [0.25, 0.30, 0.40, 0.7, 0.0]])
    out = enc(points, torch.zeros(2, dtype=torch.long), 1)
    assert out.voxels.coords.tolist() == [[0, 6, 64, 64]]
    feats = enc.point_features(points, out.point2voxel, out.voxels.coords)
    mean = points[:, :3].mean(0)
    centre = torch.tensor([0.2, 0.2, 0.25])
    expected = torch.cat([points, points[:, :3] - mean, points[:, :3] - centre], 1)
    assert feats.shape == (2, 11)
    torch.testing.assert_close(feats, expected)


@pytest.mark.parametrize("norm", ["batch", "layer"])
def test_matches_plain_torch_vfe(norm):
    enc = encoder(num_filters=(32, 32), norm=norm)
    points, batch_idx = scene(3000, 2, seed=1)
    out = enc(points, batch_idx, 2)
    enc.eval()  # the reference re-runs the norms; running stats must not move under it
    with torch.no_grad():
        out_eval = enc(points, batch_idx, 2)
        ref, ref_coords = reference_vfe(enc, points, batch_idx)
    assert torch.equal(out.voxels.coords, ref_coords) and torch.equal(out_eval.voxels.coords, ref_coords)
    torch.testing.assert_close(out_eval.voxels.features, ref, rtol=1e-5, atol=1e-5)
    assert out.voxels.features.shape == (ref_coords.shape[0], 32)


def test_output_voxels_follow_the_conventions():
    enc = encoder()
    points, batch_idx = scene(5000, 3, seed=2)
    out = enc(points, batch_idx, 3)
    v = out.voxels
    assert v.spatial_shape == TINY.grid.spatial_shape == (16, 128, 128) and v.batch_size == 3
    assert v.coords.dtype == torch.int32 and v.features.dtype == torch.float32 and v.num_channels == TINY.dim
    keys = v.keys()
    assert bool((keys[1:] > keys[:-1]).all())  # sorted by key, unique
    assert out.point2voxel.shape == (5000,)
    # dropped exactly the points outside the half-open range
    x0, y0, z0, x1, y1, z1 = TINY.grid.point_range
    xyz = points[:, :3]
    inside = ((xyz >= torch.tensor([x0, y0, z0])) & (xyz < torch.tensor([x1, y1, z1]))).all(1)
    assert torch.equal(out.point2voxel >= 0, inside) and 0 < int(inside.sum()) < 5000
    # every kept point's voxel holds its batch id
    kept = out.point2voxel[inside]
    assert torch.equal(v.coords[kept, 0].long(), batch_idx[inside])


def test_paper_grid_shape():
    config = load_config("paper_lc")
    torch.manual_seed(0)
    enc = LidarEncoder.from_config(config)
    points, batch_idx = scene(2000, 1, seed=3, half=60.0)
    v = enc(points, batch_idx, 1).voxels
    assert v.spatial_shape == (32, 360, 360) and v.num_channels == 128
    assert len(enc.pfn_layers) == 2 and enc.pfn_layers[0].linear.in_features == 11
    assert enc.pfn_layers[0].linear.out_features == 64 and enc.pfn_layers[1].linear.in_features == 128
    assert enc.pfn_layers[0].linear.bias is None
    bn = enc.pfn_layers[0].norm
    assert (bn.eps, bn.momentum) == (1e-3, 0.01)


def test_backward_reaches_every_parameter():
    enc = encoder()
    points, batch_idx = scene(4000, 2, seed=4)
    out = enc(points, batch_idx, 2)
    (out.voxels.features * torch.randn_like(out.voxels.features)).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_empty_sample_and_empty_batch():
    enc = encoder()
    points, batch_idx = scene(3000, 2, seed=5)
    batch_idx = batch_idx * 2  # samples 0 and 2; sample 1 has no points
    out = enc(points, batch_idx, 3)
    assert set(out.voxels.coords[:, 0].tolist()) == {0, 2}
    out.voxels.features.sum().backward()
    # a batch without any point, in training mode: no voxels, norms untouched, still differentiable
    stats = [layer.norm.running_mean.clone() for layer in enc.pfn_layers]
    empty = enc(torch.zeros(0, 5), torch.zeros(0, dtype=torch.long), 2)
    assert empty.voxels.num_voxels == 0 and empty.voxels.features.shape == (0, TINY.dim)
    empty.voxels.features.sum().backward()
    for layer, before in zip(enc.pfn_layers, stats):
        assert torch.equal(layer.norm.running_mean, before)
    # every point out of range, and a single point: no NaN
    far = enc(torch.full((4, 5), 100.0), torch.zeros(4, dtype=torch.long), 1)
    assert far.voxels.num_voxels == 0 and bool((far.point2voxel == -1).all())
    one = enc(torch.tensor([[1.0, 1.0, 0.0, 0.5, 0.0]]), torch.zeros(1, dtype=torch.long), 1)
    assert one.voxels.num_voxels == 1 and torch.isfinite(one.voxels.features).all()


def test_bad_inputs_raise():
    enc = encoder()
    points, batch_idx = scene(10, 2, seed=6)
    with pytest.raises(ValueError, match="batch_idx"):
        enc(points, batch_idx, 1)
    with pytest.raises(ValueError, match="columns"):
        enc(points[:, :4], batch_idx, 2)


def test_deterministic_by_seed():
    points, batch_idx = scene(4000, 2, seed=7)
    a, b = encoder(seed=3), encoder(seed=3)
    out_a, out_b = a(points, batch_idx, 2), b(points, batch_idx, 2)
    assert torch.equal(out_a.voxels.coords, out_b.voxels.coords)
    assert torch.equal(out_a.voxels.features, out_b.voxels.features)
    out_a.voxels.features.square().sum().backward()
    out_b.voxels.features.square().sum().backward()
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa.grad, pb.grad)
    assert not torch.equal(encoder(seed=4)(points, batch_idx, 2).voxels.features, out_a.voxels.features)
