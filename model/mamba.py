"""The linear group RNN operator: a bidirectional Mamba mixer over voxel groups, and its post-norm block.

Input and output are (groups, G, C): each group is an independent sequence of G voxels (the batch of the
selective scan). See SPEC 4.3.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from unilion.autograd.mamba_inner import mamba_inner_fn
from unilion.model.drop_path import DropPath


class MambaDirection(nn.Module):
    """One scan direction of the mixer: causal depthwise conv + SiLU, input-dependent (dt, B, C), S6 scan.

    Parameters as mamba-ssm's ``Mamba``: conv1d (kernel ``d_conv``, depthwise, bias, left padding
    d_conv - 1), x_proj (d_inner -> dt_rank + 2 d_state, no bias), dt_proj (dt_rank -> d_inner, mamba's dt
    init), A_log = log(1..d_state) per channel (S4D-real, A = -exp(A_log)), D = 1.
    """

    def __init__(self, d_inner: int, d_state: int, d_conv: int, dt_rank: int, dt_min: float = 1e-3,
                 dt_max: float = 1e-1, dt_init_floor: float = 1e-4) -> None:
        super().__init__()
        self.d_state, self.dt_rank = d_state, dt_rank
        self.conv1d = nn.Conv1d(d_inner, d_inner, kernel_size=d_conv, groups=d_inner, padding=d_conv - 1, bias=True)
        self.x_proj = nn.Linear(d_inner, dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(dt_rank, d_inner, bias=True)
        bound = dt_rank ** -0.5
        nn.init.uniform_(self.dt_proj.weight, -bound, bound)
        # bias = softplus^-1(dt) with dt log-uniform in [dt_min, dt_max], floored at dt_init_floor
        dt = torch.exp(torch.rand(d_inner) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        A = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(d_inner, 1)
        self.A_log = nn.Parameter(torch.log(A))
        self.D = nn.Parameter(torch.ones(d_inner))
        self.A_log._no_weight_decay = True
        self.D._no_weight_decay = True

    def forward(self, xz: torch.Tensor, backend: str | None = None, reverse: bool = False) -> torch.Tensor:
        """xz: (batch, L, 2 d_inner), x | z as in_proj gives them -> y * silu(z): (batch, L, d_inner); ``reverse``:
        on the sequence reversed along L, the output reversed back.

        One fused op (``mamba_inner_fn``): its backward recomputes the conv, x_proj and dt_proj from xz and keeps
        only xz and the scan's chunk states, not the conv output, u or delta (3 d_inner values a token). The
        scan gets time-major (batch, d_inner, L) views, which the Warp CUDA kernels read in place, coalesced."""
        A = -torch.exp(self.A_log.float())
        return mamba_inner_fn(xz, self.conv1d.weight, self.conv1d.bias, self.x_proj.weight, self.dt_proj.weight, A,
                              self.D.float(), self.dt_proj.bias.float(), delta_softplus=True, reverse=reverse,
                              backend=backend)


class BidirectionalMamba(nn.Module):
    """Bidirectional Mamba mixer: (groups, G, d_model) -> (groups, G, d_model).

    One shared in_proj (d_model -> 2 d_inner, split x | z) and out_proj (d_inner -> d_model); a forward
    and a backward ``MambaDirection``; the backward one runs on the flipped sequence and is flipped back;
    the two gated outputs are summed before out_proj.
    """

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: int | None = None, backend: str | None = None) -> None:
        super().__init__()
        self.d_model, self.d_state, self.d_conv, self.expand = d_model, d_state, d_conv, expand
        self.d_inner = expand * d_model
        self.dt_rank = math.ceil(d_model / 16) if dt_rank is None else dt_rank
        self.backend = backend
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=False)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)
        self.forward_scan = MambaDirection(self.d_inner, d_state, d_conv, self.dt_rank)
        self.backward_scan = MambaDirection(self.d_inner, d_state, d_conv, self.dt_rank)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 3 or x.shape[-1] != self.d_model:
            raise ValueError(f"x: expected (groups, G, {self.d_model}), got {tuple(x.shape)}")
        xz = self.in_proj(x)  # (groups, G, 2 d_inner): x | z
        # both directions keep the same xz for their backward (the reversed one reverses it inside)
        y = self.forward_scan(xz, self.backend) + self.backward_scan(xz, self.backend, reverse=True)
        return self.out_proj(y)


class MambaBlock(nn.Module):
    """Post-norm residual block: x + DropPath(LayerNorm(BidirectionalMamba(x))) on (groups, G, d_model)."""

    def __init__(self, d_model: int, drop_path: float = 0.2, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 backend: str | None = None) -> None:
        super().__init__()
        self.mixer = BidirectionalMamba(d_model, d_state=d_state, d_conv=d_conv, expand=expand, backend=backend)
        self.norm = nn.LayerNorm(d_model)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.drop_path(self.norm(self.mixer(x)))
