"""Reference selective scan (Mamba S6) in plain PyTorch: a loop over the sequence, written to be read.

Semantics are mamba-ssm's ``selective_scan_ref``. Shapes (the autograd layer has already checked them,
made them contiguous and cast them to the compute dtype, float32 or float64):

    u, delta, z: (batch, dim, L)      A: (dim, N)      D, delta_bias: (dim,)
    B, C: (batch, groups, N, L); channel d reads group d // (dim // groups)

    delta <- softplus(delta + delta_bias)            (bias and softplus optional)
    h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * u_t          h: (batch, dim, N), h_{-1} = 0
    y_t = C_t . h_t + D * u_t;  out = y * silu(z)

Every backend exposes the same two functions, ``forward`` and ``backward``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def scan(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
         D: torch.Tensor | None, z: torch.Tensor | None, delta_bias: torch.Tensor | None,
         delta_softplus: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable reference scan: returns (out (batch, dim, L), last state (batch, dim, N))."""
    batch, dim, length = u.shape
    groups, n = B.shape[1], A.shape[1]
    if delta_bias is not None:
        delta = delta + delta_bias[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    # Channels are viewed as (groups, dim // groups) so each group's B_t, C_t broadcast over its channels.
    grouped = (batch, groups, dim // groups)
    A = A.reshape(groups, dim // groups, n)
    h = u.new_zeros(*grouped, n)
    ys = []
    # unbind gives per-step views whose backward is one stack (indexing [..., t] would allocate a full
    # gradient per step).
    steps = zip(delta.reshape(*grouped, length).unbind(-1), u.reshape(*grouped, length).unbind(-1),
                B.unbind(-1), C.unbind(-1))
    for dt, u_t, B_t, C_t in steps:
        dt = dt[..., None]                                        # (batch, groups, dim/groups, 1)
        h = torch.exp(dt * A) * h + dt * u_t[..., None] * B_t[:, :, None, :]
        ys.append((h * C_t[:, :, None, :]).sum(-1))
    y = torch.stack(ys, dim=-1).reshape(batch, dim, length) if ys else u.new_zeros(u.shape)
    if D is not None:
        y = y + D[:, None] * u
    if z is not None:
        y = y * F.silu(z)
    return y, h.reshape(batch, dim, n)


def forward(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
            D: torch.Tensor | None, z: torch.Tensor | None, delta_bias: torch.Tensor | None,
            delta_softplus: bool, save_for_backward: bool) -> tuple[torch.Tensor, torch.Tensor, None]:
    """-> (out, last_state, saved). The reference keeps nothing (``saved`` is None): backward recomputes."""
    with torch.no_grad():
        out, last = scan(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    return out, last, None


def backward(grad_out: torch.Tensor, grad_last: torch.Tensor | None, u: torch.Tensor, delta: torch.Tensor,
             A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor | None, z: torch.Tensor | None,
             delta_bias: torch.Tensor | None, delta_softplus: bool, saved: None
             ) -> tuple[torch.Tensor | None, ...]:
    """Gradients by autograd through ``scan``: (du, ddelta, dA, dB, dC, dD, dz, ddelta_bias) in the input shapes
    (None for inputs that are None)."""
    inputs = [u, delta, A, B, C, D, z, delta_bias]
    leaves = [None if x is None else x.detach().requires_grad_(True) for x in inputs]
    with torch.enable_grad():
        out, last = scan(*leaves, delta_softplus=delta_softplus)
        outputs, grads = [out], [grad_out]
        if grad_last is not None:
            outputs.append(last)
            grads.append(grad_last)
        wanted = [x for x in leaves if x is not None]
        found = torch.autograd.grad(outputs, wanted, grads, allow_unused=True)
    found_iter = iter(found)
    result = []
    for x in leaves:
        if x is None:
            result.append(None)
            continue
        g = next(found_iter)
        result.append(torch.zeros_like(x) if g is None else g)
    return tuple(result)
