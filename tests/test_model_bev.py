"""Height compression and the BEV backbone (ResSECOND + SECONDFPN): dense layout, shapes at the tiny and paper
configs, structure, gradients, empty samples, determinism, and the LiDAR -> BEV chain."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import unilion.autograd as ua
from unilion.model.bev_backbone import BasicBlock, BEVBackbone
from unilion.model.config import load_config
from unilion.model.height_compression import HeightCompression
from unilion.model.lidar_encoder import LidarEncoder

TINY = load_config("tiny")


def random_voxels(batch: int, shape: tuple[int, int, int], count: int, channels: int, seed: int,
                  skip_sample: int | None = None) -> ua.SparseVoxels:
    g = torch.Generator().manual_seed(seed)
    cells = batch * shape[0] * shape[1] * shape[2]
    keys = torch.randperm(cells, generator=g)[:count].sort().values
    z_size, y_size, x_size = shape
    coords = torch.stack([keys // (z_size * y_size * x_size), keys // (y_size * x_size) % z_size,
                          keys // x_size % y_size, keys % x_size], 1).int()
    if skip_sample is not None:
        coords = coords[coords[:, 0] != skip_sample]
    feats = torch.randn(coords.shape[0], channels, generator=g, requires_grad=True)
    return ua.SparseVoxels(feats, coords, shape, batch)


def test_height_compression_layout():
    voxels = random_voxels(2, (2, 6, 5), 20, 3, seed=0)
    dense = HeightCompression(3, 2)(voxels)
    assert dense.shape == (2, 3 * 2, 6, 5)
    # reference: dense (B, C, Z, Y, X) volume viewed as (B, C * Z, Y, X)
    volume = torch.zeros(2, 3, 2, 6, 5)
    b, z, y, x = voxels.coords.long().unbind(1)
    volume[b, :, z, y, x] = voxels.features.detach()
    assert torch.equal(dense.detach(), volume.reshape(2, 6, 6, 5))
    i = 7
    bi, zi, yi, xi = voxels.coords[i].tolist()
    assert torch.equal(dense[bi, torch.arange(3) * 2 + zi, yi, xi].detach(), voxels.features[i].detach())
    # gradient: each feature gets the upstream gradient of its own cell
    weight = torch.randn_like(dense)
    (dense * weight).sum().backward()
    expected = weight.reshape(2, 3, 2, 6, 5)[b, :, z, y, x]
    assert torch.equal(voxels.features.grad, expected)


def test_height_compression_empty_and_checks():
    empty = ua.SparseVoxels(torch.zeros(0, 4), torch.zeros(0, 4, dtype=torch.int32), (2, 8, 8), 3)
    assert torch.equal(HeightCompression()(empty), torch.zeros(3, 8, 8, 8))
    voxels = random_voxels(3, (2, 8, 8), 30, 4, seed=1, skip_sample=1)
    dense = HeightCompression(4, 2)(voxels)
    assert dense[1].abs().sum() == 0 and dense[0].abs().sum() > 0
    with pytest.raises(ValueError, match="channels"):
        HeightCompression(5, 2)(voxels)
    with pytest.raises(ValueError, match="Z = 3"):
        HeightCompression(4, 3)(voxels)


def test_paper_bev_structure():
    model = BEVBackbone.from_config(load_config("paper_lc"))
    assert model.in_channels == 256 and model.out_channels == 384
    levels = model.backbone.blocks
    assert [len(level) for level in levels] == [2, 3, 3]  # projection block + layer_nums
    assert [level[0].conv1.stride[0] for level in levels] == [1, 2, 2]
    assert [level[0].conv1.in_channels for level in levels] == [256, 128, 128]
    assert [level[-1].conv2.out_channels for level in levels] == [128, 128, 256]
    assert all(level[0].downsample is not None for level in levels)
    assert all(block.downsample is None for level in levels for block in level[1:])
    ups = [deblock[0] for deblock in model.neck.deblocks]
    assert type(ups[0]) is nn.Conv2d and ups[0].kernel_size == (2, 2) and ups[0].stride == (2, 2)
    assert type(ups[1]) is nn.ConvTranspose2d and ups[1].kernel_size == (1, 1)
    assert type(ups[2]) is nn.ConvTranspose2d and ups[2].kernel_size == (2, 2) and ups[2].stride == (2, 2)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    assert bns and all((m.eps, m.momentum) == (1e-3, 0.01) for m in bns)


def test_paper_bev_output_shape():
    # shape inference on the meta device: the real (2, 256, 360, 360) forward takes ~15 s per sample on 2 cores
    with torch.device("meta"):
        config = load_config("paper_lc")
        model = BEVBackbone.from_config(config)
        out = model(torch.empty(2, config.bev_in_channels, 360, 360))
    assert out.shape == (2, 384, 180, 180) == (2, config.bev.out_channels, *config.bev_shape)


def test_tiny_bev_forward_backward():
    torch.manual_seed(0)
    model = BEVBackbone.from_config(TINY)
    x = torch.randn(2, TINY.bev_in_channels, 128, 128, requires_grad=True)
    out = model(x)
    assert out.shape == (2, 96, 64, 64)
    (out * torch.randn_like(out)).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="expected"):
        model(torch.randn(1, 32, 128, 128))


def test_basic_block_needs_projection_when_shape_changes():
    with pytest.raises(ValueError, match="projection"):
        BasicBlock(64, 32)
    block = BasicBlock(32, 32).eval()
    x = torch.randn(1, 32, 8, 8)
    with torch.no_grad():  # zeroed residual branch -> relu(identity)
        block.bn2.weight.zero_()
        block.bn2.bias.zero_()
        assert torch.equal(block(x), torch.relu(x))


def test_lidar_to_bev_chain_deterministic():
    """LiDAR encoder -> (z merged down to the output Z, standing in for the 3D backbone) -> height compression
    -> BEV; one empty sample; same seed, same output and gradients."""
    g = torch.Generator().manual_seed(0)
    points = torch.cat([torch.rand(3000, 2, generator=g) * 50 - 25, torch.rand(3000, 1, generator=g) * 7 - 3,
                        torch.rand(3000, 2, generator=g)], 1)
    batch_idx = torch.randint(0, 2, (3000,), generator=g) * 2  # sample 1 empty

    def run(seed: int):
        torch.manual_seed(seed)
        lidar, height, bev = LidarEncoder.from_config(TINY), HeightCompression(TINY.dim, TINY.output_z), \
            BEVBackbone.from_config(TINY)
        voxels = lidar(points, batch_idx, 3).voxels
        z_scale = TINY.grid.spatial_shape[0] // TINY.output_z
        low = ua.merge(voxels, downscale=(1, 1, z_scale), reduce="sum").voxels
        assert low.spatial_shape == (TINY.output_z, 128, 128)
        out = bev(height(low))
        out.square().mean().backward()
        return out, [p.grad.clone() for p in (*lidar.parameters(), *bev.parameters())]

    out_a, grads_a = run(1)
    out_b, grads_b = run(1)
    assert out_a.shape == (3, 96, 64, 64)
    assert torch.equal(out_a, out_b)
    assert all(torch.equal(a, b) for a, b in zip(grads_a, grads_b))
    assert all(g.abs().sum() > 0 for g in grads_a)
