"""One Mamba direction fused for memory: causal depthwise conv + SiLU, x_proj, dt_proj and the selective scan,
with only the input kept for the backward (mamba-ssm's ``mamba_inner_fn`` idea, without its out_proj).

The forward runs conv -> SiLU -> x_proj -> dt_proj -> scan and keeps xz, the weights and the scan's chunk
states; the backward recomputes the cheap steps before the scan from xz, runs the scan's backward kernel on
the kept chunk states (the scan itself is not rerun) and backpropagates through the recomputed steps. What
the composition of separate ops would keep per token and direction (the conv output, u = silu(conv), delta:
3 x d_inner values; a reversed copy of xz for the reversed direction) is not kept.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from unilion.autograd import checks
from unilion.kernels import current_backend, kernel

_OP = "selective_scan"


def _causal_conv_silu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """silu(depthwise causal conv1d over L) of x (batch, L, d) with weight (d, 1, width), bias (d,), without
    transposing x: a channels-last conv2d over a (batch, d, 1, L) view."""
    length, width = x.shape[1], weight.shape[-1]
    out = F.conv2d(x.transpose(1, 2).unsqueeze(2), weight.unsqueeze(2), bias, padding=(0, width - 1),
                   groups=weight.shape[0])
    return F.silu(out[..., :length].squeeze(2).transpose(1, 2))


def _scan_inputs(xz: torch.Tensor, conv_weight: torch.Tensor, conv_bias: torch.Tensor | None,
                 x_proj_weight: torch.Tensor, dt_proj_weight: torch.Tensor, d_state: int
                 ) -> tuple[torch.Tensor, ...]:
    """xz (batch, L, 2 d) -> the scan's per-step inputs as (batch, ·, L) views: u, delta, B, C (4-D, time-major), z."""
    x, z = xz.chunk(2, dim=-1)
    u = _causal_conv_silu(x, conv_weight, conv_bias)
    dt, B, C = (u @ x_proj_weight.t()).split([dt_proj_weight.shape[1], d_state, d_state], dim=-1)
    delta = dt @ dt_proj_weight.t()  # the dt_proj bias is the scan's delta_bias
    # B, C as (batch, 1, N, L) views of contiguous (batch, 1, L, N) rows: the layout the kernels read them in (the
    # Warp and Taichi backends transpose B and C to rows; this way that transpose is free, one copy a call fewer)
    B, C = (t.unsqueeze(1).contiguous().transpose(2, 3) for t in (B, C))
    return u.transpose(1, 2), delta.transpose(1, 2), B, C, z.transpose(1, 2)


class MambaInnerFn(torch.autograd.Function):
    """Inputs checked and in the compute dtype; ``reverse``: the direction runs on the sequence reversed along L
    (its output is returned in the original order), so both directions of a mixer keep the same xz."""

    @staticmethod
    def forward(ctx, xz: torch.Tensor, conv_weight: torch.Tensor, conv_bias: torch.Tensor | None,
                x_proj_weight: torch.Tensor, dt_proj_weight: torch.Tensor, A: torch.Tensor, D: torch.Tensor | None,
                delta_bias: torch.Tensor | None, delta_softplus: bool, reverse: bool, backend: str):
        ordered = xz.flip(1) if reverse else xz
        with torch.autocast(xz.device.type, enabled=False):  # the compute dtype, also under autocast
            u, delta, B, C, z = _scan_inputs(ordered, conv_weight, conv_bias, x_proj_weight, dt_proj_weight,
                                             A.shape[1])
        needs_grad = any(ctx.needs_input_grad[:8])
        # detached: kernels get plain tensors (Taichi would otherwise probe .grad of a non-leaf)
        A, D, delta_bias = (None if t is None else t.detach() for t in (A, D, delta_bias))
        out, _, saved = kernel(_OP, "forward", backend)(u, delta, A, B, C, D, z, delta_bias, delta_softplus,
                                                        needs_grad)
        ctx.flags = (delta_softplus, reverse, backend)
        # the chunk states alone (the backward recomputes B and C, time-major, from xz: their rows cost no copy)
        states = saved[0] if saved else None
        ctx.save_for_backward(xz, conv_weight, conv_bias, x_proj_weight, dt_proj_weight, A, D, delta_bias, states)
        y = out.transpose(1, 2)  # (batch, L, d)
        return y.flip(1) if reverse else y

    @staticmethod
    def backward(ctx, grad_y: torch.Tensor):
        delta_softplus, reverse, backend = ctx.flags
        xz, conv_weight, conv_bias, x_proj_weight, dt_proj_weight, A, D, delta_bias, states = (
            None if t is None else t.detach() for t in ctx.saved_tensors)
        leaves = [None if t is None else t.detach().requires_grad_(need)
                  for t, need in zip((xz, conv_weight, conv_bias, x_proj_weight, dt_proj_weight),
                                     ctx.needs_input_grad[:5])]
        with torch.enable_grad(), torch.autocast(xz.device.type, enabled=False):
            ordered = leaves[0].flip(1) if reverse else leaves[0]
            u, delta, B, C, z = _scan_inputs(ordered, *leaves[1:], A.shape[1])
        grad_y = grad_y.flip(1) if reverse else grad_y
        du, ddelta, dA, dB, dC, dD, dz, dbias = kernel(_OP, "backward", backend)(
            grad_y.detach().transpose(1, 2), None, *(t.detach() for t in (u, delta)), A,
            *(t.detach() for t in (B, C)), D, z.detach(), delta_bias, delta_softplus,
            None if states is None else (states,))
        pairs = [(t, g) for t, g in zip((u, delta, B, C, z), (du, ddelta, dB, dC, dz)) if t.requires_grad]
        if pairs:
            torch.autograd.backward([t for t, _ in pairs], [g for _, g in pairs])
        grads = [None if t is None or not need else t.grad for t, need in zip(leaves, ctx.needs_input_grad[:5])]
        return (*grads, dA, dD, dbias, None, None, None)


def mamba_inner_fn(xz: torch.Tensor, conv1d_weight: torch.Tensor, conv1d_bias: torch.Tensor | None,
                   x_proj_weight: torch.Tensor, delta_proj_weight: torch.Tensor, A: torch.Tensor,
                   D: torch.Tensor | None = None, delta_bias: torch.Tensor | None = None,
                   delta_softplus: bool = True, reverse: bool = False, *, backend: str | None = None
                   ) -> torch.Tensor:
    """One Mamba direction on time-major xz (batch, L, 2 d) (in_proj's output, x | z): y * silu(z), (batch, L, d).

    u = silu(causal depthwise conv1d(x)) with conv1d_weight (d, 1, width) and conv1d_bias (d,);
    (dt, B, C) = u @ x_proj_weight.T, x_proj_weight (R + 2 N, d); delta = dt @ delta_proj_weight.T,
    delta_proj_weight (d, R); then ``selective_scan_fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus)``
    with A (d, N), D and delta_bias (d,). ``reverse``: the direction runs on xz reversed along L and its output
    is reversed back. Unlike mamba-ssm's ``mamba_inner_fn`` the layout is time-major and out_proj is left to
    the caller (a bidirectional mixer sums its two directions first). Computed in float64 when xz is float64,
    else in float32 (float16/bfloat16 inputs, e.g. under autocast), the output in xz's dtype.
    """
    checks.tensor("xz", xz, ndim=3, dtypes=checks.FLOAT_DTYPES)
    batch, length, two_d = xz.shape
    if two_d % 2:
        raise ValueError(f"xz: expected an even last dimension (x | z), got {two_d}")
    d = two_d // 2
    checks.tensor("conv1d_weight", conv1d_weight, ndim=3, dtypes=checks.FLOAT_DTYPES, shape=(d, 1, None))
    if conv1d_bias is not None:
        checks.tensor("conv1d_bias", conv1d_bias, dtypes=checks.FLOAT_DTYPES, shape=(d,))
    checks.tensor("A", A, ndim=2, dtypes=checks.FLOAT_DTYPES, shape=(d, None))
    n = A.shape[1]
    checks.tensor("delta_proj_weight", delta_proj_weight, ndim=2, dtypes=checks.FLOAT_DTYPES, shape=(d, None))
    rank = delta_proj_weight.shape[1]
    checks.tensor("x_proj_weight", x_proj_weight, dtypes=checks.FLOAT_DTYPES, shape=(rank + 2 * n, d))
    for name, t in (("D", D), ("delta_bias", delta_bias)):
        if t is not None:
            checks.tensor(name, t, dtypes=checks.FLOAT_DTYPES, shape=(d,))
    for name, flag in (("delta_softplus", delta_softplus), ("reverse", reverse)):
        if not isinstance(flag, bool):
            raise TypeError(f"{name}: expected a bool, got {type(flag).__name__}")
    named = [("xz", xz), ("conv1d_weight", conv1d_weight), ("conv1d_bias", conv1d_bias),
             ("x_proj_weight", x_proj_weight), ("delta_proj_weight", delta_proj_weight), ("A", A), ("D", D),
             ("delta_bias", delta_bias)]
    checks.same_device([(name, t) for name, t in named if t is not None])
    compute = torch.float64 if xz.dtype == torch.float64 else torch.float32
    xz, conv1d_weight, x_proj_weight, delta_proj_weight = (
        t.to(compute) for t in (xz, conv1d_weight, x_proj_weight, delta_proj_weight))
    small = [None if t is None else t.to(compute).contiguous() for t in (conv1d_bias, A, D, delta_bias)]
    y = MambaInnerFn.apply(xz, conv1d_weight, small[0], x_proj_weight, delta_proj_weight, *small[1:],
                           delta_softplus, reverse, current_backend(backend))
    return y.to(named[0][1].dtype)
