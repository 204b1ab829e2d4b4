"""Reference segment reductions in plain PyTorch.

Conventions shared by every backend: rows whose index is negative are skipped; an empty segment reduces
to 0 (for max too); max's ``argmax`` is the lowest source row attaining the maximum (-1 if empty), so the
gradient is deterministic and flows to exactly one row per (segment, channel).
"""

from __future__ import annotations

import torch


def segment_reduce(src: torch.Tensor, index: torch.Tensor, num_segments: int, reduce: str
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """src float [P, C], index int64 [P] in [-1, num_segments) -> (out [M, C], aux).

    aux: None for sum; counts (src dtype) [M] for mean; argmax int64 [M, C] for max.
    """
    channels = src.shape[1]
    valid = index >= 0
    rows = src[valid]
    seg = index[valid]
    out = src.new_zeros((num_segments, channels))
    if reduce == "sum":
        return out.index_add_(0, seg, rows), None
    if reduce == "mean":
        counts = torch.bincount(seg, minlength=num_segments).to(src.dtype)
        out.index_add_(0, seg, rows)
        return out / counts.clamp(min=1)[:, None], counts
    if reduce == "max":
        seg2d = seg[:, None].expand(-1, channels)
        out.scatter_reduce_(0, seg2d, rows, reduce="amax", include_self=False)
        row_ids = torch.nonzero(valid).squeeze(1)[:, None].expand(-1, channels)
        no_row = src.shape[0]
        is_max = rows == out.gather(0, seg2d)
        candidate = torch.where(is_max, row_ids, torch.full_like(row_ids, no_row))
        argmax = torch.full((num_segments, channels), no_row, dtype=torch.int64, device=src.device)
        argmax.scatter_reduce_(0, seg2d, candidate, reduce="amin", include_self=True)
        argmax[argmax == no_row] = -1
        return out, argmax
    raise ValueError(f"reduce: expected one of sum, mean, max, got {reduce!r}")


def gather_rows(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """out[n] = src[index[n]] (a zero row where index[n] < 0). src [M, C], index int64 [N] -> [N, C]."""
    valid = index >= 0
    out = src.new_zeros((index.shape[0], src.shape[1]))
    out[valid] = src[index[valid]]
    return out


def scatter_to_argmax(grad_out: torch.Tensor, argmax: torch.Tensor, num_rows: int) -> torch.Tensor:
    """Gradient of max: grad_src[argmax[m, c], c] = grad_out[m, c]. -> [num_rows, C]."""
    grad_src = grad_out.new_zeros((num_rows, grad_out.shape[1]))
    seg, channel = torch.nonzero(argmax >= 0, as_tuple=True)
    grad_src[argmax[seg, channel], channel] = grad_out[seg, channel]  # each (row, channel) at most once
    return grad_src
