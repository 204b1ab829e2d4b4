"""UniLION 3D backbone at the tiny setting on the CPU: forward / backward, output grid, empty samples, kernel-map
sharing, determinism, padding invariance, configuration."""

from __future__ import annotations

import pytest
import torch

import unilion.autograd as ua
import unilion.model.sparse_conv as sparse_conv
from unilion.autograd.subm_conv import kernel_map_builds
from unilion.model.unilion_backbone3d import TINY_CONFIG, UniLIONBackbone3D
from unilion.model.unilion_block import VoxelMerging
from unilion_model_cases import concat, is_sorted_unique, sample

SHAPE = TINY_CONFIG["sparse_shape"]
DIM = TINY_CONFIG["dim"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny(seed: int = 0, **overrides) -> UniLIONBackbone3D:
    torch.manual_seed(seed)
    return UniLIONBackbone3D.from_config({**TINY_CONFIG, **overrides})


def scene(counts: list[int], seed: int) -> ua.SparseVoxels:
    """LiDAR-like clustered voxels: per sample, blobs of neighbouring voxels near the ground; unsorted rows."""
    g = torch.Generator().manual_seed(seed)
    z_size, y_size, x_size = SHAPE
    parts = []
    for b, n in enumerate(counts):
        if n == 0:
            continue
        centres = torch.stack((torch.randint(0, 4, (8,), generator=g), torch.randint(0, y_size, (8,), generator=g),
                               torch.randint(0, x_size, (8,), generator=g)), 1)
        pick = centres[torch.randint(0, 8, (3 * n,), generator=g)]
        spread = torch.tensor((2.0, 6.0, 6.0))
        zyx = (pick + torch.randn(3 * n, 3, generator=g) * spread).round().long()
        zyx = torch.minimum(zyx.clamp(min=0), torch.tensor((z_size - 1, y_size - 1, x_size - 1)))
        zyx = torch.unique(zyx, dim=0)
        zyx = zyx[torch.randperm(zyx.shape[0], generator=g)[:n]]
        parts.append(torch.cat((torch.full((zyx.shape[0], 1), b), zyx), 1))
    coords = torch.cat(parts).to(torch.int32)
    features = torch.randn(coords.shape[0], DIM, generator=g)
    return ua.SparseVoxels(features, coords, SHAPE, len(counts))


def test_tiny_forward_backward_empty_sample_duplicates_and_kernel_map_sharing(monkeypatch):
    model = tiny()
    assert model.num_blocks == 3 and model.out_spatial_shape == (2, 128, 128)
    uses = []
    real = sparse_conv.kernel_map

    def counting(*args, **kwargs):
        uses.append(args[0].num_voxels)
        return real(*args, **kwargs)

    monkeypatch.setattr(sparse_conv, "kernel_map", counting)
    lidar = scene([400, 0, 300], seed=0)  # sample 1 is empty
    camera = lidar.replace(features=torch.randn(lidar.num_voxels, DIM))  # every site again: duplicates to merge
    lidar_features = lidar.features.clone().requires_grad_()
    inputs = concat(lidar.replace(features=lidar_features), camera)
    builds = kernel_map_builds()
    out = model(inputs)
    # one kernel map per coordinate set: the full-resolution sites of each block and its 1/2 level
    assert kernel_map_builds() - builds == 2 * model.num_blocks
    assert len(uses) == 1 + 3 * model.num_blocks

    assert out.spatial_shape == (2, 128, 128) and out.batch_size == 3 and out.num_channels == DIM
    assert is_sorted_unique(out) and (out.coords >= 0).all()
    assert (out.coords[:, 1:] < torch.tensor(out.spatial_shape, dtype=torch.int32)).all()
    per_sample = torch.bincount(out.coords[:, 0].long(), minlength=3)
    assert per_sample[1] == 0 and per_sample[0] > 0 and per_sample[2] > 0
    assert torch.isfinite(out.features).all()

    out.features.square().mean().backward()
    assert torch.isfinite(lidar_features.grad).all() and lidar_features.grad.abs().sum() > 0
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and p.grad.abs().max() > 0, name


def test_same_seed_same_output_in_training_mode():
    voxels = scene([250, 150], seed=1)
    outs = []
    for _ in range(2):
        model = tiny(seed=3).train()
        torch.manual_seed(11)  # drop path
        outs.append(model(voxels))
    assert torch.equal(outs[0].coords, outs[1].coords)
    assert torch.equal(outs[0].features, outs[1].features)
    torch.manual_seed(12)
    other = tiny(seed=4).train()(voxels)
    assert not torch.equal(other.features, outs[0].features)


def test_padding_invariance_a_sample_does_not_depend_on_the_rest_of_the_batch():
    # float64: in float32 GEMMs over different row counts round differently, and deep stacks of LayerNorms
    # amplify that to ~1e-4; in float64 a leak between samples cannot hide under the tolerance.
    model = tiny(seed=5).eval().double()
    both = scene([300, 220], seed=2)
    both = both.replace(features=both.features.double())
    alone = model(sample(both, 1))
    # the same sample as sample 1 of a batch behind another sample
    batched = model(concat(sample(both, 0, batch_size=2, new_index=0), sample(both, 1, batch_size=2, new_index=1)))
    mask = batched.coords[:, 0] == 1
    assert torch.equal(batched.coords[mask][:, 1:], alone.coords[:, 1:])
    torch.testing.assert_close(batched.features[mask], alone.features, atol=1e-10, rtol=1e-10)


def test_configuration():
    section = {  # a YAML section as model/configs writes it
        "operator": "mamba", "num_blocks": 3, "windows": [[8, 8, 16], [8, 8, 8], [8, 8, 4]],
        "group_sizes": [256, 128, 64], "block_down_scale": [2, 2, 2], "z_down_scale": [1, 1, 2],
        "output_window": [8, 8, 2], "output_group_size": 64, "drop_path": 0.1,
        "mamba": {"d_state": 8, "d_conv": 4, "expand": 2},
        "voxel_generation": {"enabled": True, "ratio": 0.3, "offsets": [[-1, -1, 0], [1, 1, 0]]},
    }
    model = UniLIONBackbone3D.from_config(section, sparse_shape=SHAPE, dim=DIM)
    assert model.blocks[0].encoders[0].blocks[0].mixer.d_state == 8
    assert model.out_layer.window_shape == (8, 8, 2) and model.out_layer.group_size == 64
    assert [d.generation_ratio for d in model.downs] == [0.3] * 3
    assert model.downs[0].generation_offsets == ((-1, -1, 0), (1, 1, 0))
    assert model.blocks[1].downs[0].downscale == (2, 2, 2) and model.downs[0].downscale == (1, 1, 2)
    assert all(isinstance(d, VoxelMerging) and d.sfd is not None for d in model.downs)
    off = UniLIONBackbone3D.from_config({**section, "voxel_generation": {"enabled": False}}, sparse_shape=SHAPE,
                                        dim=DIM)
    assert [d.generation_ratio for d in off.downs] == [0.0] * 3
    linear = tiny(drop_path=0.2, drop_path_schedule="linear")
    rates = [b.drop_path.p for m in linear.modules() if hasattr(m, "blocks") and hasattr(m, "orders")
             for b in m.blocks]
    assert len(rates) == 3 * 8 + 2 and rates[0] == 0.0 and rates[-1] == pytest.approx(0.2)
    assert rates == sorted(rates)
    with pytest.raises(ValueError, match="unknown key"):
        UniLIONBackbone3D.from_config({**TINY_CONFIG, "windowz": 3})
    with pytest.raises(ValueError, match="windows"):
        UniLIONBackbone3D.from_config({**TINY_CONFIG, "num_blocks": 2})
    with pytest.raises(ValueError, match="spatial_shape"):
        tiny()(ua.SparseVoxels(torch.zeros(1, DIM), torch.zeros(1, 4, dtype=torch.int32), (8, 128, 128), 1))


def test_paper_setting():
    torch.manual_seed(0)
    model = UniLIONBackbone3D()
    assert model.sparse_shape == (32, 360, 360) and model.dim == 128 and model.num_blocks == 4
    assert model.out_spatial_shape == (2, 360, 360)
    assert [b.window_shape for b in model.blocks] == [(13, 13, 32), (13, 13, 16), (13, 13, 8), (13, 13, 4)]
    assert [b.group_size for b in model.blocks] == [4096, 2048, 1024, 512]
    assert (model.out_layer.window_shape, model.out_layer.group_size) == ((13, 13, 2), 256)
    assert set(model.drop_path_rates) == {0.2}
    assert [d.generation_ratio for d in model.downs] == [0.2] * 4


def test_block_checkpointing_survives_a_recompute_that_changes_feature_values(monkeypatch):
    """The voxel generation after a block picks voxels by feature value; on CUDA, sums by float atomics (the
    reference backend's index_add_) can change those values in the last bits when a checkpointed block is
    recomputed. The generation must therefore run once, outside the recomputed part: here every selection picks
    different voxels, and the checkpointed forward + backward still runs and gives every block gradients."""
    import unilion.model.voxel_generation as generation

    real = generation.select_top_voxels
    calls = []

    def changing(voxels: ua.SparseVoxels, ratio: float) -> torch.Tensor:
        calls.append(1)
        rows = real(voxels, ratio)
        return rows[: max(0, rows.shape[0] - len(calls))]  # one fewer voxel each call

    monkeypatch.setattr(generation, "select_top_voxels", changing)
    model = tiny(drop_path=0.0)
    model.checkpoint_blocks = True
    voxels = scene([400, 300], seed=5)
    out = model(voxels)
    out.features.square().mean().backward()
    assert len(calls) == model.num_blocks  # the selections are not rerun by the backward
    for name, p in model.named_parameters():
        if name.startswith("blocks."):
            assert p.grad is not None, name
