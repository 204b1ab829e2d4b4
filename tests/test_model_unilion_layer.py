"""UniLION layer: X / Y window grouping, operator order and plumbing, the operator registry, gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import unilion.autograd as ua
from unilion.model.mamba import MambaBlock
from unilion.model.unilion_layer import UniLIONLayer, build_operator, operator_names, register_operator
from unilion_model_cases import random_voxels

SHAPE = (8, 30, 27)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class CumSum(nn.Module):
    """A sequence-mixing stand-in operator: cumulative sum along each group, recording its inputs."""

    def __init__(self, dim: int, drop_path: float) -> None:
        super().__init__()
        self.seen: list[torch.Tensor] = []
        self.drop_path = drop_path

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.seen.append(x.detach().clone())
        return x.cumsum(1)


def expected_cumsum(features: torch.Tensor, part: ua.WindowPartition, order: str) -> torch.Tensor:
    """What ``ungroup(cumsum(group(features)))`` must give, computed slot by slot."""
    gather, scatter = part._maps(order)
    g = part.group_size
    out = torch.empty_like(features)
    for i in range(features.shape[0]):
        slot = int(scatter[i])
        rows = gather[slot // g * g: slot + 1]
        out[i] = features[rows].sum(0)
    return out


@pytest.mark.parametrize("shifted", [False, True])
@pytest.mark.parametrize("order", ["x", "y"])
def test_grouping_covers_every_voxel_exactly_once(order, shifted):
    voxels = random_voxels([300, 0, 170], SHAPE, 4, seed=1)  # one empty sample
    layer = UniLIONLayer(4, (5, 5, 4), 32, shifted, operator=CumSum)
    part = layer.partition(voxels)
    gather, scatter = part._maps(order)
    n = voxels.num_voxels
    # each voxel owns exactly one slot, and that slot holds it
    assert scatter.unique().numel() == n
    assert torch.equal(gather[scatter], torch.arange(n))
    # every voxel is grouped; padding only repeats voxels of the same sample
    assert torch.equal(gather.unique(), torch.arange(n))
    batch = voxels.coords[:, 0].long()
    group_batch = batch[gather].view(-1, 32)
    assert (group_batch == group_batch[:, :1]).all()
    counts = torch.bincount(batch, minlength=3)
    assert torch.equal(torch.bincount(group_batch[:, 0], minlength=3), (counts + 31) // 32)
    assert torch.equal(part.ungroup(part.group(voxels.features, order), order), voxels.features)


def test_x_and_y_orders_differ_and_shift_changes_windows():
    voxels = random_voxels([400], SHAPE, 4, seed=2)
    plain = UniLIONLayer(4, (5, 5, 4), 64, False, operator=CumSum).partition(voxels)
    shifted = UniLIONLayer(4, (5, 5, 4), 64, True, operator=CumSum).partition(voxels)
    assert not torch.equal(plain.gather_x, plain.gather_y)
    assert not torch.equal(plain.gather_x, shifted.gather_x)


def test_layer_runs_x_block_then_y_block_on_its_output():
    voxels = random_voxels([150, 90], SHAPE, 3, seed=3)
    layer = UniLIONLayer(3, (5, 5, 4), 16, True, operator=CumSum, drop_path=(0.1, 0.3))
    assert [b.drop_path for b in layer.blocks] == [0.1, 0.3]
    out = layer(voxels)
    part = layer.partition(voxels)
    after_x = expected_cumsum(voxels.features, part, "x")
    want = expected_cumsum(after_x, part, "y")
    torch.testing.assert_close(out.features, want)
    x_block, y_block = layer.blocks
    assert torch.equal(x_block.seen[0], part.group(voxels.features, "x"))
    torch.testing.assert_close(y_block.seen[0], part.group(after_x, "y"))
    assert out.coords is voxels.coords and out.spatial_shape == voxels.spatial_shape


def test_partition_reuse_is_checked():
    a = random_voxels([50], SHAPE, 3, seed=4)
    b = random_voxels([60], SHAPE, 3, seed=5)
    layer = UniLIONLayer(3, (5, 5, 4), 16, operator=CumSum)
    torch.testing.assert_close(layer(a, layer.partition(a)).features, layer(a).features)
    with pytest.raises(ValueError, match="partition"):
        layer(a, layer.partition(b))


def test_mamba_layer_forward_backward_and_empty_input():
    torch.manual_seed(0)
    layer = UniLIONLayer(16, (5, 5, 4), 32, True, operator="mamba", drop_path=0.2)
    assert all(isinstance(b, MambaBlock) and b.drop_path.p == 0.2 for b in layer.blocks)
    voxels = random_voxels([120, 0, 45], SHAPE, 16, seed=6)
    features = voxels.features.clone().requires_grad_()
    out = layer(voxels.replace(features=features))
    assert out.features.shape == features.shape and torch.isfinite(out.features).all()
    out.features.square().mean().backward()
    assert torch.isfinite(features.grad).all() and features.grad.abs().sum() > 0
    for name, p in layer.named_parameters():
        assert p.grad is not None and p.grad.abs().max() > 0, name
    empty = random_voxels([0, 0], SHAPE, 16, seed=7)
    assert layer(empty).num_voxels == 0


def test_operator_registry():
    assert "mamba" in operator_names()
    assert isinstance(build_operator("Mamba", 8, 0.0, {"d_state": 4}), MambaBlock)
    with pytest.raises(ValueError, match="unknown operator"):
        UniLIONLayer(8, (5, 5, 4), 16, operator="no-such-operator")
    register_operator("test-cumsum", CumSum)
    layer = UniLIONLayer(8, (5, 5, 4), 16, operator="test-cumsum", drop_path=0.05)
    assert all(isinstance(b, CumSum) and b.drop_path == 0.05 for b in layer.blocks)
    with pytest.raises(ValueError, match="channels"):
        layer(random_voxels([5], SHAPE, 3, seed=8))
