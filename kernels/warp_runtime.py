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


@functools.cache
def _device(torch_device: torch.device) -> Any:
    return warp().device_from_torch(torch_device)


def device_of(tensor: torch.Tensor) -> Any:
    """The Warp device that aliases ``tensor``'s torch device."""
    return _device(tensor.device)


_streams: dict[int, Any] = {}


def stream_of(tensor: torch.Tensor) -> Any:
    """Warp's view of PyTorch's current stream on ``tensor``'s CUDA device (None on the CPU).

    Cached per torch stream: building a ``wp.Stream`` per launch costs more than many small kernels.
    The cached Warp stream holds a reference to its torch stream, so the handle is never reused.
    """
    if tensor.device.type != "cuda":
        return None
    torch_stream = torch.cuda.current_stream(tensor.device)
    stream = _streams.get(torch_stream.cuda_stream)
    if stream is None:
        stream = _streams[torch_stream.cuda_stream] = warp().stream_from_torch(torch_stream)
    return stream


def array(tensor: torch.Tensor, dtype: Any = None) -> Any:
    """A zero-copy Warp array over ``tensor`` (which must be contiguous)."""
    return warp().from_torch(tensor, dtype=dtype, requires_grad=False)


def kernel_array(tensor: torch.Tensor, dtype: Any = None) -> Any:
    """A zero-copy Warp array descriptor over ``tensor`` for a launch of a kernel with concrete (not ``Any``)
    array types: 2-3x cheaper to build and to pass than ``array``'s ``wp.array`` (the launch skips its checks).
    It holds a reference to ``tensor``, as a ``wp.array`` from ``from_torch`` does."""
    descriptor = warp().from_torch(tensor, dtype=dtype, requires_grad=False, return_ctype=True)
    descriptor._tensor = tensor
    return descriptor


def launch(kernel: Any, dim: Any, inputs: list[Any], like: torch.Tensor, block_dim: int | None = None) -> None:
    """Launch ``kernel`` on ``like``'s device and, on CUDA, on PyTorch's current stream (``block_dim``: threads
    per block on CUDA, Warp's default when None)."""
    warp().launch(kernel, dim=dim, inputs=inputs, device=device_of(like), stream=stream_of(like),
                  block_dim=block_dim or 256)


@contextlib.contextmanager
def on_stream(tensor: torch.Tensor) -> Iterator[Any]:
    """Make PyTorch's current stream Warp's current stream for library calls (sort, scan) inside.

    Yields the Warp device."""
    wp = warp()
    device = device_of(tensor)
    stream = stream_of(tensor)
    if stream is None:
        yield device
    else:
        with wp.ScopedStream(stream, sync_enter=False):
            yield device
