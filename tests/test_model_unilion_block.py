"""Position embedding, voxel merging and the hierarchical UniLION block."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import unilion.autograd as ua
import unilion.model.unilion_layer as unilion_layer
from unilion.model.position_embedding import PositionEmbedding, normalized_positions
from unilion.model.unilion_block import UniLIONBlock, VoxelMerging
from unilion_model_cases import is_sorted_unique, random_voxels

SHAPE = (8, 30, 27)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class Identity(nn.Module):
    def __init__(self, dim: int, drop_path: float) -> None:
        super().__init__()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


def test_normalized_positions_span_minus_pi_to_pi_over_the_grid():
    coords = torch.tensor([[0, 0, 0, 0], [1, 2, 3, 4], [0, 3, 5, 7]], dtype=torch.int32)
    voxels = ua.SparseVoxels(torch.zeros(3, 2), coords, (4, 6, 8), 2)  # (Z, Y, X)
    want = torch.tensor([[-1.0, -1.0, -1.0], [0.0, 0.0, 0.0], [3 / 4, 4 / 6, 2 / 4]]) * math.pi  # (x, y, z)
    torch.testing.assert_close(normalized_positions(voxels), want)


def test_position_embedding_shapes_small_batches_and_independence():
    torch.manual_seed(0)
    pe = PositionEmbedding(16)
    assert isinstance(pe.norm, nn.BatchNorm1d) and pe.fc1.in_features == 3
    voxels = random_voxels([40, 20], SHAPE, 16, seed=0)
    assert pe(voxels).shape == (60, 16)
    for n in (0, 1):  # no batch statistics: running statistics instead of an error
        few = random_voxels([n], SHAPE, 16, seed=1)
        assert pe(few).shape == (n, 16)
    pe.eval()
    full = pe(voxels)
    mask = voxels.coords[:, 0] == 1
    part = ua.SparseVoxels(voxels.features[mask], voxels.coords[mask], SHAPE, 2)
    torch.testing.assert_close(pe(part), full[mask])
    assert isinstance(PositionEmbedding(8, norm="layer").norm, nn.LayerNorm)
    with pytest.raises(ValueError, match="norm"):
        PositionEmbedding(8, norm="group")


@pytest.mark.parametrize("downscale", [(2, 2, 2), (1, 1, 2)])
def test_voxel_merging_sums_then_layer_norms(downscale):
    voxels = random_voxels([300, 0, 100], SHAPE, 6, seed=2)
    merging = VoxelMerging(6, downscale, sfd=False)
    with torch.no_grad():
        merging.norm.weight.uniform_(0.5, 1.5)
        merging.norm.bias.uniform_(-0.5, 0.5)
    got = merging(voxels)
    want = ua.merge(voxels, downscale, "sum", backend="reference")
    assert torch.equal(got.voxels.coords, want.voxels.coords) and torch.equal(got.inverse, want.inverse)
    assert got.voxels.spatial_shape == tuple(-(-s // d) for s, d in zip(SHAPE, downscale[::-1]))
    norm = merging.norm
    torch.testing.assert_close(got.voxels.features,
                               F.layer_norm(want.voxels.features, (6,), norm.weight, norm.bias, norm.eps))
    assert is_sorted_unique(got.voxels)
    with_sfd = VoxelMerging(6, downscale)
    assert with_sfd.sfd is not None and with_sfd(voxels).voxels.num_voxels == got.voxels.num_voxels


def test_block_structure_with_an_identity_operator():
    """With identity operators the block is: pos-embed, merge, pos-embed, merge, then expand + skip + LN twice."""
    torch.manual_seed(1)
    block = UniLIONBlock(8, (5, 5, 4), 32, operator=Identity).eval()
    assert [e.shifted for e in block.encoders] == [False, True]
    assert [d.shifted for d in block.decoders] == [False, True]
    voxels = random_voxels([200, 0, 120], SHAPE, 8, seed=3)
    out = block(voxels)

    x0 = voxels.replace(features=voxels.features + block.pos_embeds[0](voxels))
    m0 = block.downs[0](x0)
    x1 = m0.voxels.replace(features=m0.voxels.features + block.pos_embeds[1](m0.voxels))
    m1 = block.downs[1](x1)
    y1 = block.decoder_norms[0](x1.features + m1.voxels.features[m1.inverse])
    y0 = block.decoder_norms[1](x0.features + y1[m0.inverse])
    torch.testing.assert_close(out.features, y0)
    assert out.coords is voxels.coords and out.spatial_shape == SHAPE


def test_block_forward_backward_and_partition_reuse(monkeypatch):
    calls = []
    real = unilion_layer.window_partition

    def counting(voxels, window, group_size, shifted=False, **kwargs):
        calls.append((voxels.num_voxels, tuple(window), group_size, shifted))
        return real(voxels, window, group_size, shifted, **kwargs)

    monkeypatch.setattr(unilion_layer, "window_partition", counting)
    torch.manual_seed(2)
    block = UniLIONBlock(16, (5, 5, 4), 32, drop_path=[0.1 * i for i in range(8)])
    rates = [b.drop_path.p for layer in (*block.encoders, *block.decoders) for b in layer.blocks]
    assert rates == pytest.approx([0.1 * i for i in range(8)])
    voxels = random_voxels([260, 0, 90], SHAPE, 16, seed=4)
    features = voxels.features.clone().requires_grad_()
    out = block(voxels.replace(features=features))
    # encoder 0 (full), encoder 1 (1/2, shifted), decoder 0 (1/4); decoder 1 reuses encoder 1's partition
    assert len(calls) == 3 and [c[3] for c in calls] == [False, True, False]
    assert out.features.shape == features.shape and torch.isfinite(out.features).all()
    out.features.square().mean().backward()
    assert torch.isfinite(features.grad).all()
    for name, p in block.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().max() > 0, name
    with pytest.raises(ValueError, match="drop_path"):
        UniLIONBlock(16, (5, 5, 4), 32, drop_path=[0.1, 0.2])
