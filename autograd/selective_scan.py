"""Differentiable selective scan (Mamba S6) with mamba-ssm's ``selective_scan_fn`` signature and returns.

float16/bfloat16 inputs are computed in float32 (state and accumulation) and the output is cast back to
u's dtype; float64 inputs are computed in float64. The last state is returned in the compute dtype (float32
for half inputs, as mamba-ssm does). Gradients flow to every tensor input, and through the last state too.
"""

from __future__ import annotations

import torch

from unilion.autograd import checks
from unilion.kernels import current_backend, kernel, kernel_inputs

_OP = "selective_scan"


class SelectiveScanFn(torch.autograd.Function):
    """Inputs already checked, in the compute dtype, B and C 4-D (batch, groups, N, L), contiguous or time-major.
    u, delta, z (and the output gradient) keep their strides: backends take any layout (the Warp CUDA schedule reads
    time-major views, transposed (batch, L, dim) tensors, in place and coalesced). A backend's forward returns what
    its backward takes back as a tuple of tensors (or None), saved with the inputs."""

    @staticmethod
    def forward(ctx, u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
                D: torch.Tensor | None, z: torch.Tensor | None, delta_bias: torch.Tensor | None,
                delta_softplus: bool, return_last_state: bool, backend: str):
        needs_grad = any(ctx.needs_input_grad[:8])
        plain = kernel_inputs(backend, u, delta, A, B, C, D, z, delta_bias)
        out, last, saved = kernel(_OP, "forward", backend)(*plain, delta_softplus, needs_grad)
        ctx.delta_softplus, ctx.backend = delta_softplus, backend
        ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias, *(saved or ()))
        ctx.set_materialize_grads(False)
        return (out, last) if return_last_state else out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor | None, grad_last: torch.Tensor | None = None):
        u, delta, A, B, C, D, z, delta_bias, *saved = kernel_inputs(ctx.backend, *ctx.saved_tensors)
        grad_out, grad_last = kernel_inputs(ctx.backend, grad_out, grad_last)
        grad_out = torch.zeros_like(u) if grad_out is None else grad_out
        grad_last = None if grad_last is None else grad_last.contiguous()
        grads = kernel(_OP, "backward", ctx.backend)(grad_out, grad_last, u, delta, A, B, C, D, z, delta_bias,
                                                     ctx.delta_softplus, saved or None)
        return (*grads, None, None, None)


def _check_bc(name: str, value: object, batch: int, dim: int, n: int, length: int) -> torch.Tensor:
    """B or C: (batch, N, L) or (batch, groups, N, L) with dim % groups == 0; returned 4-D."""
    checks.tensor(name, value, dtypes=checks.FLOAT_DTYPES)
    if value.dim() == 3:
        checks.tensor(name, value, shape=(batch, n, length))
        return value.unsqueeze(1)
    if value.dim() != 4:
        raise ValueError(f"{name}: expected a 3-D (batch, N, L) or 4-D (batch, groups, N, L) tensor, "
                         f"got shape {tuple(value.shape)}")
    checks.tensor(name, value, shape=(batch, None, n, length))
    groups = value.shape[1]
    if groups < 1 or dim % groups != 0:
        raise ValueError(f"{name}: groups ({groups}) must divide dim ({dim})")
    return value


def _as(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``t.to(dtype)``, without the call where it is already of ``dtype`` (a tenth of the host time)."""
    return t if t.dtype == dtype else t.to(dtype)


def _rows_layout(t: torch.Tensor) -> torch.Tensor:
    """B or C (batch, groups, N, L) as given where contiguous, or time-major (a transposed contiguous (batch, groups,
    L, N) tensor: the rows the kernels read, so that their transpose to rows is free); else copied time-major (one copy,
    not a contiguous one and then the kernels' transpose)."""
    if t.is_contiguous() or t.transpose(-1, -2).is_contiguous():
        return t
    return t.transpose(-1, -2).contiguous().transpose(-1, -2)


def _prepared(name: str, t: torch.Tensor, compute: torch.dtype) -> torch.Tensor:
    """Input ``name`` in the compute dtype: u, delta, z with any strides; B, C contiguous or time-major; the rest
    contiguous."""
    t = _as(t, compute)
    if name in ("u", "delta", "z"):
        return t
    return _rows_layout(t) if name in ("B", "C") else t.contiguous()


def _check_flag(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name}: expected a bool, got {type(value).__name__}")
    return value


def selective_scan_fn(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
                      D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                      delta_bias: torch.Tensor | None = None, delta_softplus: bool = False,
                      return_last_state: bool = False, *, backend: str | None = None
                      ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Mamba's selective scan: ``y`` (batch, dim, L) in u's dtype, or ``(y, last_state (batch, dim, N))``.

    u, delta, z: (batch, dim, L); A: (dim, N) real; B, C: (batch, N, L) or (batch, groups, N, L), channel d
    using group d // (dim // groups); D, delta_bias: (dim,). delta <- delta + delta_bias, then softplus if
    ``delta_softplus``; h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t; y_t = C_t . h_t + D u_t;
    y <- y * silu(z) when z is given.
    """
    checks.tensor("u", u, ndim=3, dtypes=checks.FLOAT_DTYPES)
    batch, dim, length = u.shape
    checks.tensor("delta", delta, dtypes=checks.FLOAT_DTYPES, shape=(batch, dim, length))
    checks.tensor("A", A, ndim=2, dtypes=checks.FLOAT_DTYPES, shape=(dim, None))
    n = A.shape[1]
    if n < 1:
        raise ValueError(f"A: expected at least one state (shape (dim, N), N >= 1), got {tuple(A.shape)}")
    B = _check_bc("B", B, batch, dim, n, length)
    C = _check_bc("C", C, batch, dim, n, length)
    if C.shape[1] != B.shape[1]:
        raise ValueError(f"C: expected {B.shape[1]} groups (as B), got {C.shape[1]}")
    if D is not None:
        checks.tensor("D", D, dtypes=checks.FLOAT_DTYPES, shape=(dim,))
    if z is not None:
        checks.tensor("z", z, dtypes=checks.FLOAT_DTYPES, shape=(batch, dim, length))
    if delta_bias is not None:
        checks.tensor("delta_bias", delta_bias, dtypes=checks.FLOAT_DTYPES, shape=(dim,))
    _check_flag("delta_softplus", delta_softplus)
    _check_flag("return_last_state", return_last_state)
    named = [("u", u), ("delta", delta), ("A", A), ("B", B), ("C", C), ("D", D), ("z", z),
             ("delta_bias", delta_bias)]
    present = [(name, t) for name, t in named if t is not None]
    checks.same_device(present)
    name = current_backend(backend)

    compute = torch.float64 if any(t.dtype == torch.float64 for _, t in present) else torch.float32
    args = [None if t is None else _prepared(name, t, compute) for name, t in named]
    result = SelectiveScanFn.apply(*args, delta_softplus, return_last_state, name)
    if return_last_state:
        out, last = result
        return _as(out, u.dtype), last
    return _as(result, u.dtype)
