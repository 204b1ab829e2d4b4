"""Reference unique of int64 keys: ``torch.unique`` on the valid (non-negative) keys."""

from __future__ import annotations

import torch


def unique_keys(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """keys int64 [N] (negative = invalid) -> (unique int64 [M] ascending, inverse int64 [N] with -1 for
    invalid keys, counts int32 [M])."""
    valid = keys >= 0
    unique, inverse_valid, counts = torch.unique(keys[valid], sorted=True, return_inverse=True, return_counts=True)
    inverse = torch.full_like(keys, -1)
    inverse[valid] = inverse_valid
    return unique, inverse, counts.to(torch.int32)
