"""mamba_inner_fn (one fused Mamba direction): equals the composition of separate ops in values and gradients
on every backend, gradcheck in float64, keeps only xz (and the scan's chunk states) for the backward, and checks
its input."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from unilion.autograd.mamba_inner import mamba_inner_fn
from unilion.bench import saved_activations
from unilion.autograd.selective_scan import selective_scan_fn

D_INNER, N, RANK, WIDTH = 8, 4, 2, 4


def params(dtype: torch.dtype = torch.float32, seed: int = 0, bias: bool = True) -> dict[str, torch.Tensor | None]:
    g = torch.Generator().manual_seed(seed)

    def rand(*shape: int, scale: float = 0.5) -> torch.Tensor:
        return (torch.randn(*shape, generator=g, dtype=torch.float64) * scale).to(dtype).requires_grad_()

    return dict(conv1d_weight=rand(D_INNER, 1, WIDTH), conv1d_bias=rand(D_INNER) if bias else None,
                x_proj_weight=rand(RANK + 2 * N, D_INNER), delta_proj_weight=rand(D_INNER, RANK),
                A=(-torch.rand(D_INNER, N, generator=g, dtype=torch.float64) - 0.5).to(dtype).requires_grad_(),
                D=rand(D_INNER), delta_bias=rand(D_INNER, scale=0.1))


def composed(xz: torch.Tensor, p: dict, reverse: bool, backend: str) -> torch.Tensor:
    """The same direction from separate differentiable ops (channel-major conv1d, selective_scan_fn)."""
    if reverse:
        xz = xz.flip(1)
    x, z = xz.transpose(1, 2).chunk(2, dim=1)  # (batch, d, L)
    length = x.shape[-1]
    u = F.silu(F.conv1d(x, p["conv1d_weight"], p["conv1d_bias"], padding=WIDTH - 1, groups=D_INNER)[..., :length])
    dt, B, C = (u.transpose(1, 2) @ p["x_proj_weight"].t()).split([RANK, N, N], dim=-1)
    delta = (dt @ p["delta_proj_weight"].t()).transpose(1, 2)
    y = selective_scan_fn(u, delta, p["A"], B.transpose(1, 2), C.transpose(1, 2), p["D"], z=z,
                          delta_bias=p["delta_bias"], delta_softplus=True, backend=backend).transpose(1, 2)
    return y.flip(1) if reverse else y


def make_xz(batch: int, length: int, dtype: torch.dtype = torch.float32, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, length, 2 * D_INNER, generator=g, dtype=torch.float64).to(dtype).requires_grad_()


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("length", [1, 7, 70])
def test_matches_the_composed_ops(backend, reverse, length, device):
    p = {k: None if t is None else t.detach().to(device).requires_grad_() for k, t in params(seed=length).items()}
    xz = make_xz(2, length).detach().to(device).requires_grad_()
    got = mamba_inner_fn(xz, **p, reverse=reverse, backend=backend)
    expected = composed(xz, p, reverse, backend)
    assert got.shape == (2, length, D_INNER) and got.dtype == torch.float32
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    grad = torch.randn(got.shape, generator=torch.Generator().manual_seed(3)).to(device)
    inputs = [xz, *(t for t in p.values() if t is not None)]
    got_grads = torch.autograd.grad(got, inputs, grad)
    expected_grads = torch.autograd.grad(expected, inputs, grad)
    for name, a, b in zip(["xz", *(k for k, t in p.items() if t is not None)], got_grads, expected_grads):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.parametrize("backend_name", ["reference", "warp", "taichi"])
@pytest.mark.parametrize("reverse,bias", [(False, True), (True, False)])
def test_gradcheck_float64(backend_name, reverse, bias):
    p = params(torch.float64, seed=2, bias=bias)
    xz = make_xz(1, 9, torch.float64)
    names = [k for k, t in p.items() if t is not None]

    def f(xz: torch.Tensor, *tensors: torch.Tensor) -> torch.Tensor:
        return mamba_inner_fn(xz, **{**p, **dict(zip(names, tensors))}, reverse=reverse, backend=backend_name)

    assert torch.autograd.gradcheck(f, (xz, *(p[k] for k in names)), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_keeps_only_xz_and_chunk_states_for_the_backward():
    """Per token the backward keeps xz (2 d values); the composition keeps 3 more per token (conv output, u,
    delta), more than xz."""
    p = params()
    xz = make_xz(2, 300)
    tokens = xz.shape[0] * xz.shape[1]

    def saved_bytes(fn) -> int:
        with saved_activations.saved_bytes() as counts:
            fn()
        return sum(counts.values())

    fused = saved_bytes(lambda: mamba_inner_fn(xz, **p, backend="warp"))
    separate = saved_bytes(lambda: composed(xz, p, False, "warp"))
    per_token = 2 * D_INNER * 4
    assert fused - xz.untyped_storage().nbytes() < 0.25 * per_token * tokens  # chunk states and weights only
    assert separate - fused > 1.4 * per_token * tokens


def test_half_inputs_compute_in_float32():
    p = params()
    xz = make_xz(1, 20)
    expected = mamba_inner_fn(xz, **p, backend="reference")
    got = mamba_inner_fn(xz.to(torch.bfloat16), **p, backend="reference")
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), expected, rtol=2e-2, atol=2e-2)


def test_autocast_computes_in_float32():
    """Under autocast the steps before the scan still run in float32 (the scan kernels take float32)."""
    p = params()
    xz = make_xz(2, 30)
    expected = mamba_inner_fn(xz, **p, backend="warp")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = mamba_inner_fn(xz, **p, backend="warp")
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, expected)
    got.square().sum().backward()
    assert torch.isfinite(xz.grad).all() and torch.isfinite(p["x_proj_weight"].grad).all()


def test_rejects_bad_input():
    p = params()
    xz = make_xz(1, 5)
    with pytest.raises(ValueError, match="xz"):
        mamba_inner_fn(xz[..., :-1], **p)
    with pytest.raises(ValueError, match="xz"):
        mamba_inner_fn(xz[0], **p)
    with pytest.raises(ValueError, match="x_proj_weight"):
        mamba_inner_fn(xz, **{**p, "x_proj_weight": p["x_proj_weight"][1:]})
    with pytest.raises(ValueError, match="conv1d_weight"):
        mamba_inner_fn(xz, **{**p, "conv1d_weight": p["conv1d_weight"][:, :, 0]})
    with pytest.raises(ValueError, match="delta_bias"):
        mamba_inner_fn(xz, **{**p, "delta_bias": p["delta_bias"][1:]})
    with pytest.raises(TypeError, match="xz"):
        mamba_inner_fn(xz.long(), **p)
    with pytest.raises(TypeError, match="reverse"):
        mamba_inner_fn(xz, **p, reverse=1)
