"""Taichi runtime glue: lazy init on the arch of the tensors at hand, and CUDA stream ordering.

Taichi runs on one arch at a time; a call on the other device re-initialises it (kernels recompile).
Taichi has no notion of PyTorch's streams, so on CUDA we synchronise PyTorch's current stream before
a Taichi launch and Taichi's after it: the order of work is then the one PyTorch would see.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch

_state: dict[str, Any] = {"arch": None}


def taichi() -> Any:
    import taichi as ti

    return ti


def ensure(device: torch.device) -> Any:
    """Initialise Taichi for ``device`` (once per arch switch); returns the ``taichi`` module."""
    ti = taichi()
    wanted = "cuda" if device.type == "cuda" else "cpu"
    if _state["arch"] != wanted:
        if _state["arch"] is not None:
            ti.reset()
        ti.init(
            arch=ti.cuda if wanted == "cuda" else ti.cpu,
            default_fp=ti.f32,
            default_ip=ti.i32,
            fast_math=False,  # bit-identical voxel coords need IEEE division
            log_level=ti.WARN,
            offline_cache=True,
        )
        _state["arch"] = wanted
    return ti


@contextlib.contextmanager
def on_device(tensor: torch.Tensor) -> Iterator[Any]:
    """Run Taichi kernels on ``tensor``'s device, ordered after PyTorch's pending work on it."""
    ti = ensure(tensor.device)
    if tensor.device.type == "cuda":
        torch.cuda.current_stream(tensor.device).synchronize()
        try:
            yield ti
        finally:
            ti.sync()
    else:
        yield ti
