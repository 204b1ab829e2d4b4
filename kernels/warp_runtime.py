"""Warp runtime glue: lazy one-time init, zero-copy torch views, and PyTorch's current CUDA stream."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from typing import Any

import torch


@functools.cache
def warp() -> Any:
    """Import and initialise Warp once; returns the ``warp`` module."""
    import warp as wp

    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):  # module-load timings are printed at INFO level
        wp.config.log_level = wp.LOG_WARNING
    wp.init()
    return wp


def device_of(tensor: torch.Tensor) -> Any:
    """The Warp device that aliases ``tensor``'s torch device."""
    return warp().device_from_torch(tensor.device)


def array(tensor: torch.Tensor, dtype: Any = None) -> Any:
    """A zero-copy Warp array over ``tensor`` (which must be contiguous)."""
    return warp().from_torch(tensor, dtype=dtype, requires_grad=False)


@contextlib.contextmanager
def on_stream(tensor: torch.Tensor) -> Iterator[Any]:
    """Run Warp work on ``tensor``'s device and, on CUDA, on PyTorch's current stream.

    Yields the Warp device to pass to ``wp.launch``.
    """
    wp = warp()
    device = device_of(tensor)
    if tensor.device.type == "cuda":
        stream = wp.stream_from_torch(torch.cuda.current_stream(tensor.device))
        with wp.ScopedStream(stream, sync_enter=False):
            yield device
    else:
        yield device
