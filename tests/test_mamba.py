"""BidirectionalMamba mixer and MambaBlock: shapes, init, gradients, group independence, drop path."""

from __future__ import annotations

import math

import pytest
import torch

from unilion.model.drop_path import DropPath, drop_path
from unilion.model.mamba import BidirectionalMamba, MambaBlock

D_MODEL = 16


def mixer(backend: str, seed: int = 0, **kwargs) -> BidirectionalMamba:
    torch.manual_seed(seed)
    return BidirectionalMamba(D_MODEL, backend=backend, **kwargs)


def groups(n: int, length: int, seed: int) -> torch.Tensor:
    return torch.randn(n, length, D_MODEL, generator=torch.Generator().manual_seed(seed))


def test_parameters_follow_mamba_init():
    m = mixer("reference", d_state=16)
    d_inner = 2 * D_MODEL
    assert m.dt_rank == math.ceil(D_MODEL / 16) == 1
    assert m.in_proj.weight.shape == (2 * d_inner, D_MODEL) and m.in_proj.bias is None
    assert m.out_proj.weight.shape == (D_MODEL, d_inner) and m.out_proj.bias is None
    assert m.forward_scan is not m.backward_scan
    for direction in (m.forward_scan, m.backward_scan):
        conv = direction.conv1d
        assert conv.kernel_size == (4,) and conv.groups == d_inner and conv.padding == (3,) and conv.bias is not None
        assert direction.x_proj.weight.shape == (1 + 2 * 16, d_inner) and direction.x_proj.bias is None
        assert direction.dt_proj.weight.abs().max() <= m.dt_rank ** -0.5
        dt = torch.nn.functional.softplus(direction.dt_proj.bias)
        assert dt.min() >= 1e-4 * (1 - 1e-5) and dt.max() <= 1e-1 * (1 + 1e-5)
        torch.testing.assert_close(direction.A_log, torch.log(torch.arange(1.0, 17.0)).repeat(d_inner, 1))
        torch.testing.assert_close(direction.D, torch.ones(d_inner))
    assert mixer("reference", d_state=4, dt_rank=3).forward_scan.x_proj.weight.shape == (3 + 8, d_inner)
    assert BidirectionalMamba(40).dt_rank == 3


def test_forward_backward_gives_every_parameter_a_gradient(backend):
    m = mixer(backend)
    x = groups(3, 20, seed=1).requires_grad_()
    out = m(x)
    assert out.shape == x.shape and torch.isfinite(out).all()
    out.square().mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name


def test_backends_agree():
    x = groups(2, 70, seed=2)
    ref = mixer("reference")(x)
    for name in ("warp", "taichi"):
        out = mixer(name)(x)
        assert (out - ref).abs().max() <= 1e-5 * ref.abs().max(), name


def written_out_mixer(m: BidirectionalMamba, x: torch.Tensor) -> torch.Tensor:
    """SPEC 4.3 spelled out channel-major (as mamba-ssm lays it out), on a plain-PyTorch loop over the steps."""
    import torch.nn.functional as F

    def scan(direction, x_in: torch.Tensor, z: torch.Tensor) -> torch.Tensor:  # (b, d_inner, L) each
        length = x_in.shape[-1]
        u = F.silu(F.conv1d(x_in, direction.conv1d.weight, direction.conv1d.bias, padding=3,
                            groups=direction.conv1d.groups)[..., :length])
        dt, B, C = (u.transpose(1, 2) @ direction.x_proj.weight.t()).split(
            [direction.dt_rank, direction.d_state, direction.d_state], dim=-1)
        delta = F.softplus(dt @ direction.dt_proj.weight.t() + direction.dt_proj.bias).transpose(1, 2)
        A = -torch.exp(direction.A_log)
        h = u.new_zeros(*u.shape[:2], A.shape[1])
        ys = []
        for t in range(length):
            h = torch.exp(delta[..., t, None] * A) * h + (delta[..., t] * u[..., t])[..., None] * B[:, None, t]
            ys.append((h * C[:, None, t]).sum(-1) + direction.D * u[..., t])
        return torch.stack(ys, -1) * F.silu(z)

    x_in, z = (x @ m.in_proj.weight.t()).transpose(1, 2).chunk(2, dim=1)
    y = scan(m.forward_scan, x_in, z) + scan(m.backward_scan, x_in.flip(-1), z.flip(-1)).flip(-1)
    return y.transpose(1, 2) @ m.out_proj.weight.t()


@pytest.mark.parametrize("backend_name", ["warp", "taichi", "reference"])
def test_mixer_matches_the_written_out_formula(backend_name):
    m = mixer(backend_name, seed=4)
    x = groups(3, 37, seed=6)
    with torch.no_grad():
        expected = written_out_mixer(m, x)
        got = m(x)
    assert (got - expected).abs().max() <= 1e-5 * expected.abs().max()


@pytest.mark.parametrize("backend_name", ["warp", "taichi", "reference"])
def test_groups_are_independent(backend_name):
    m = mixer(backend_name)
    real = groups(1, 33, seed=3)
    alone = m(real)
    others = groups(4, 33, seed=4)
    batched = m(torch.cat([others[:2], real, others[2:]]))
    # the real group's output is the same computed alone or among other groups ...
    torch.testing.assert_close(batched[2:3], alone, rtol=1e-5, atol=1e-6)
    # ... and the other groups do not change it whatever they hold
    batched2 = m(torch.cat([others[:2] * 5, real, -others[2:]]))
    torch.testing.assert_close(batched2[2:3], alone, rtol=1e-5, atol=1e-6)


def test_both_directions_see_the_whole_sequence():
    m = mixer("warp")
    x = groups(1, 12, seed=5).requires_grad_()
    out = m(x)
    first = torch.autograd.grad(out[0, 0].sum(), x, retain_graph=True)[0]
    last = torch.autograd.grad(out[0, -1].sum(), x)[0]
    assert first[0, -1].abs().max() > 0  # position 0 reads the end (backward direction)
    assert last[0, 0].abs().max() > 0    # the last position reads the start (forward direction)


def test_mixer_rejects_bad_input():
    with pytest.raises(ValueError, match="x"):
        mixer("reference")(torch.zeros(2, 5, D_MODEL + 1))


def test_block_is_post_norm_residual():
    torch.manual_seed(0)
    block = MambaBlock(D_MODEL, backend="warp").eval()
    assert block.drop_path.p == 0.2
    x = groups(2, 9, seed=6)
    expected = x + block.norm(block.mixer(x))
    torch.testing.assert_close(block(x), expected)


def test_drop_path_drops_whole_samples():
    x = torch.ones(4000, 3, 2)
    torch.manual_seed(0)
    y = drop_path(x, 0.25, training=True)
    per_sample = y.reshape(4000, -1)
    kept = per_sample[:, 0] > 0
    assert torch.all(per_sample[kept] == 1 / 0.75) and torch.all(per_sample[~kept] == 0)
    assert abs(kept.float().mean().item() - 0.75) < 0.03
    assert drop_path(x, 0.25, training=False) is x
    layer = DropPath(0.5).eval()
    assert layer(x) is x
    with pytest.raises(ValueError, match="p"):
        DropPath(1.5)


def test_block_trains_with_drop_path():
    torch.manual_seed(1)
    block = MambaBlock(D_MODEL, drop_path=0.5, backend="warp").train()
    x = groups(16, 8, seed=7)
    out = block(x)
    unchanged = (out - x).flatten(1).abs().max(dim=1).values == 0
    assert 0 < unchanged.sum() < 16  # some groups dropped, some kept
    out.sum().backward()
    assert all(p.grad is not None for p in block.parameters())
