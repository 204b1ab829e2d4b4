"""Warp runtime glue: lazy one-time init, zero-copy torch views, and PyTorch's current CUDA stream."""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import os
import struct
import threading
from collections.abc import Iterator, Sequence
from typing import Any

import torch

from unilion.kernels import cuda_graphs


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


@functools.cache
def _descriptor_type() -> Any:
    """Warp's array descriptor struct (what ``from_torch(return_ctype=True)`` builds; not exported by name)."""
    import warp._src.types as warp_types

    return warp_types.array_t


@functools.cache
def _element_layout(torch_dtype: torch.dtype, dtype: Any) -> tuple[int, tuple[int, ...], Any]:
    """(bytes of one scalar, trailing shape an element consumes, the Warp dtype) of Warp ``dtype`` (None:
    torch_dtype's own) over a tensor of ``torch_dtype``; TypeError where the scalar sizes differ."""
    wp = warp()
    dtype = wp.dtype_from_torch(torch_dtype) if dtype is None else dtype
    size = wp.types.type_size_in_bytes(getattr(dtype, "_wp_scalar_type_", dtype))
    if size != torch.empty(0, dtype=torch_dtype).element_size():
        raise TypeError(f"tensor: a {torch_dtype} tensor cannot be viewed as Warp {dtype}")
    return size, tuple(getattr(dtype, "_shape_", ())), dtype


def kernel_array(tensor: torch.Tensor, dtype: Any = None) -> Any:
    """A zero-copy Warp array descriptor over ``tensor`` for a launch (of a generic kernel too, through
    ``concrete``): 2-3x cheaper to build and to pass than ``array``'s ``wp.array`` (the launch skips its checks;
    ``CHECK_DESCRIPTORS`` restores them).
    Built here rather than by ``from_torch(return_ctype=True)`` (the same descriptor, a third of the host time:
    every op builds several per launch). It holds a reference to ``tensor``, as a ``wp.array`` does."""
    size, inner, warp_dtype = _element_layout(tensor.dtype, dtype)
    shape, strides = tuple(tensor.shape), tensor.stride()
    if inner:
        k = len(inner)
        if shape[-k:] != inner or strides[-1] != 1 or (k > 1 and strides[-2] != inner[-1]):
            raise ValueError(f"tensor: shape {shape} / strides {strides} do not end in a contiguous {inner} element")
        shape, strides = shape[:-k] or (1,), strides[:-k] or (1,)
    if len(shape) > 4:
        raise ValueError(f"tensor: Warp arrays have at most 4 dimensions, got shape {shape}")
    return _descriptor(tensor, shape, [s * size for s in strides], warp_dtype)


def _descriptor_ctype(tensor: torch.Tensor, shape: tuple[int, ...], byte_strides: Sequence[int],
                      warp_dtype: Any) -> Any:
    """Warp's array descriptor (a ctypes ``array_t``) of ``shape`` / ``byte_strides`` from ``tensor``'s first element,
    built field by field, holding ``tensor`` (kept alive as long as the descriptor)."""
    kind = _descriptor_type()
    descriptor = kind.__new__(kind)  # zero-filled (grad 0, flags 0); set field by field (0.4 us less than __init__)
    descriptor.data = tensor.data_ptr()
    descriptor.ndim = ndim = len(shape)
    extents, steps = descriptor.shape, descriptor.strides
    for i in range(ndim):
        extents[i], steps[i] = shape[i], byte_strides[i]
    descriptor._tensor = tensor
    # the (Warp dtype, rank) it stands for: what ``concrete`` resolves a generic kernel by
    descriptor._wp_type = (warp_dtype, ndim)
    return descriptor


# Warp's ``array_t`` as bytes (56): data, grad, shape[4], strides[4] (int32, unused ones zero), ndim, flags, padding.
_ARRAY = struct.Struct("<QQ4i4iHH4x")


@functools.cache
def _packs_arrays() -> bool:
    """Whether this Warp's ``array_t`` has the layout ``_ARRAY`` packs (checked once against descriptors built field
    by field; launch arrays are built field by field otherwise)."""
    probe = torch.zeros(3, 2)
    return (bytes(_descriptor_ctype(probe, (3,), [4], None)) == _ARRAY.pack(probe.data_ptr(), 0, 3, 0, 0, 0, 4, 0, 0,
                                                                              0, 1, 0)
            and bytes(_descriptor_ctype(probe, (3, 2), [8, 4], None)) == _ARRAY.pack(probe.data_ptr(), 0, 3, 2, 0, 0, 8,
                                                                                     4, 0, 0, 2, 0))


class PackedArray(tuple):
    """A launch array as the bytes of Warp's ``array_t``: (tensor, its 56 bytes, (Warp dtype, rank)). A replayed
    launch copies the bytes into its own descriptor, without the ctypes object a descriptor costs to build (about
    1.5 us of host time an argument); ``ctype()`` builds that descriptor where one is needed (``wp.launch``). Holds
    the tensor, as a descriptor does."""

    __slots__ = ()

    @property
    def _tensor(self) -> torch.Tensor:
        return self[0]

    @property
    def _wp_type(self) -> tuple[Any, int]:  # what ``concrete`` resolves a generic kernel by, as a descriptor's
        return self[2]

    def ctype(self) -> Any:
        """Warp's array descriptor of these bytes (holding the tensor)."""
        tensor, packed, wp_type = self
        descriptor = _descriptor_type().from_buffer_copy(packed)
        descriptor._tensor = tensor
        descriptor._wp_type = wp_type
        return descriptor


_new_tuple = tuple.__new__
_ZEROS = (0, 0, 0, 0)


def _descriptor(tensor: torch.Tensor, shape: tuple[int, ...], byte_strides: Sequence[int], warp_dtype: Any) -> Any:
    """The launch array of ``shape`` / ``byte_strides`` from ``tensor``'s first element: a ``PackedArray`` (a
    descriptor built field by field where this Warp's layout differs). ValueError where an extent or a byte stride
    does not fit Warp's int32 fields (a ctypes field would wrap silently)."""
    ndim = len(shape)
    if not _packs_arrays():
        return _descriptor_ctype(tensor, shape, byte_strides, warp_dtype)
    try:
        packed = _ARRAY.pack(tensor.data_ptr(), 0, *shape, *_ZEROS[ndim:], *byte_strides, *_ZEROS[ndim:], ndim, 0)
    except struct.error:
        raise ValueError(f"tensor: shape {tuple(shape)} / byte strides {tuple(byte_strides)} do not fit a Warp "
                         f"array's int32 fields") from None
    return _new_tuple(PackedArray, (tensor, packed, (warp_dtype, ndim)))


def _flat_descriptor(tensor: torch.Tensor, count: int, byte_stride: int, warp_dtype: Any) -> Any:
    """``_descriptor(tensor, (count,), [byte_stride], warp_dtype)``, its packing spelled out: the launch arrays most
    ops pass, where a shared helper's argument tuple costs 0.3 us an array. ValueError as ``_descriptor``."""
    if not _packs_arrays():
        return _descriptor_ctype(tensor, (count,), [byte_stride], warp_dtype)
    try:
        packed = _ARRAY.pack(tensor.data_ptr(), 0, count, 0, 0, 0, byte_stride, 0, 0, 0, 1, 0)
    except struct.error:
        raise ValueError(f"tensor: {count} elements of {byte_stride} bytes do not fit a Warp array's int32 shape and "
                         f"byte strides") from None
    return _new_tuple(PackedArray, (tensor, packed, (warp_dtype, 1)))


def as_ctype(arg: Any) -> Any:
    """A launch argument as ``wp.launch`` takes it: a ``PackedArray`` as its descriptor, anything else as it is."""
    return arg.ctype() if type(arg) is PackedArray else arg


def reinterpreted_array(tensor: torch.Tensor, shape: tuple[int, ...], dtype: Any) -> Any:
    """A launch descriptor (as ``kernel_array``) over a contiguous ``tensor``'s bytes read as a C-contiguous array of
    ``shape`` Warp ``dtype`` elements (e.g. a [R, C] float16 tensor as [R, C / 8] int32 4-vectors), built without
    a torch view (a view costs an op's host time). ValueError where the bytes differ or ``tensor`` is not
    contiguous."""
    size = warp().types.type_size_in_bytes(dtype)
    if not tensor.is_contiguous() or math.prod(shape) * size != tensor.numel() * tensor.element_size():
        raise ValueError(f"tensor: {tuple(tensor.shape)} {tensor.dtype} (contiguous: {tensor.is_contiguous()}) is "
                         f"not {shape} elements of {size} bytes")
    if len(shape) > 4:
        raise ValueError(f"shape: Warp arrays have at most 4 dimensions, got {shape}")
    strides, step = [], size
    for extent in reversed(shape):
        strides.append(step)
        step *= extent
    return _descriptor(tensor, shape, strides[::-1], dtype)


def flat_array(tensor: torch.Tensor, dtype: Any = None) -> Any:
    """A contiguous ``tensor``'s elements as a 1-D launch descriptor of Warp ``dtype`` (the tensor's own scalar type
    where None; a vector type takes its length in scalars an element), built without a torch view: what
    ``kernel_array(tensor.reshape(-1, length), dtype)`` gives, for less host time. ValueError where ``tensor`` is not
    contiguous; TypeError where the scalar sizes differ."""
    element_bytes, scalars, warp_dtype = _flat_layout(tensor.dtype, dtype)
    count, rest = divmod(tensor.numel(), scalars)
    if rest or not tensor.is_contiguous():
        raise ValueError(f"tensor: {tuple(tensor.shape)} {tensor.dtype} (contiguous: {tensor.is_contiguous()}) is "
                         f"not a whole number of {scalars}-scalar elements")
    return _flat_descriptor(tensor, count, element_bytes, warp_dtype)


@functools.cache
def _flat_layout(torch_dtype: torch.dtype, dtype: Any) -> tuple[int, int, Any]:
    """(bytes of one element, scalars an element takes, the Warp dtype) of ``flat_array``'s elements: cached, for
    the host time of every launch's arrays."""
    size, inner, warp_dtype = _element_layout(torch_dtype, dtype)
    scalars = math.prod(inner)
    return size * scalars, scalars, warp_dtype


def span_array(tensor: torch.Tensor) -> Any:
    """A 1-D launch descriptor over the storage ``tensor`` spans (from its first element to its last, any
    strides: torch's are never negative), for kernels that index it with ``tensor.stride()``: what ``kernel_array``
    of the ``as_strided`` flat view gives, built without that view."""
    size, _, warp_dtype = _element_layout(tensor.dtype, None)
    span = 1
    for extent, stride in zip(tensor.shape, tensor.stride()):  # a loop: a generator's sum costs 0.5 us more
        if not extent:
            span = 0
            break
        span += (extent - 1) * stride
    return _flat_descriptor(tensor, span, size, warp_dtype)


def _empty_like_type(dtype: Any, ndim: int) -> Any:
    """An empty CPU ``wp.array`` of ``dtype`` and rank ``ndim`` (for type inference)."""
    return warp().empty((0,) * ndim, dtype=dtype, device="cpu")


_overloads: dict[tuple, Any] = {}
_checked: set[tuple] = set()
# Descriptors skip Warp's launch-time type checks. With this on (the test suite turns it on; UNILION_CHECK_LAUNCHES=1
# elsewhere), every concrete kernel's descriptor arguments are checked against its declared array types, once per
# argument signature; a generic kernel's overload resolution checks them anyway.
CHECK_DESCRIPTORS = os.environ.get("UNILION_CHECK_LAUNCHES") == "1"


def _signature(arg: Any) -> Any:
    """What selects a generic kernel's overload: a descriptor's array type, a ``wp.array``'s dtype and rank, else
    the argument's Python type."""
    found = getattr(arg, "_wp_type", None)
    if found is not None:
        return found
    return type(arg), getattr(arg, "dtype", None), getattr(arg, "ndim", None)


def concrete(kernel: Any, inputs: list[Any]) -> Any:
    """``kernel``, or for a generic (``Any``-typed) kernel its overload for ``inputs`` (``kernel_array``
    descriptors, ``wp.array``s, scalars), cached by their signatures: Warp's own lookup rebuilds the type signature
    on every launch (about 25 us of host time), and takes no descriptors. Not thread-safe on a first call: resolve
    before launching from threads."""
    if not kernel.is_generic:
        if CHECK_DESCRIPTORS:
            _check_descriptors(kernel, inputs)
        return kernel
    key = (kernel, *map(_signature, inputs))
    found = _overloads.get(key)
    if found is None:
        # Warp infers no types from descriptors: an empty array of the same type stands in for each
        stand_ins = [_empty_like_type(*a._wp_type) if hasattr(a, "_wp_type") else a for a in inputs]
        found = _overloads[key] = kernel.add_overload(kernel.infer_argument_types(stand_ins))
    return found


def _check_descriptors(kernel: Any, inputs: list[Any]) -> None:
    """TypeError where a descriptor's (dtype, rank) differs from the kernel's declared array argument."""
    key = (kernel, *map(_signature, inputs))
    if key in _checked:
        return
    wp = warp()
    types = wp.types
    for (name, declared), arg in zip(kernel.adj.arg_types.items(), inputs):
        found = getattr(arg, "_wp_type", None)
        if found is None:
            continue
        dtype, ndim = found
        if not (isinstance(declared, wp.array) and declared.ndim == ndim and types.types_equal(declared.dtype, dtype)):
            raise TypeError(f"{kernel.key}: argument '{name}' expects {declared}, got a descriptor of {ndim}-d "
                            f"{types.type_repr(dtype)}")
    _checked.add(key)


# Launches replay a recorded ``wp.Launch`` per (kernel, device, block size) and thread: Warp's ``launch`` packs every
# argument and rebuilds the launch bounds on each call (about 60 % of a launch's host time on the CPU); a replay
# re-sets the array descriptors, the scalars that changed and the dimensions. Off: every call goes through
# ``wp.launch`` (for A/B timings; both paths run the same kernels with the same arguments).
REPLAY_LAUNCHES = os.environ.get("UNILION_REPLAY_LAUNCHES", "1") != "0"
_replays = threading.local()  # a recorded launch is mutable state: one per thread (the CPU launches from a pool)


class _Replay:
    """A recorded launch and what was last set on it: the dimensions, the positions of the kernel's array
    arguments (fixed by its signature), a descriptor of the replay's own per array argument (``descriptors``, and
    ``slots``: their bytes; a ``PackedArray``'s bytes are copied in, any other array is set in its place for the
    launch and the replay's descriptor put back after it, so no tensor is kept alive) and the other arguments' values
    (``_scalar_key``)."""

    __slots__ = ("command", "dim", "arrays", "descriptors", "slots", "displaced", "scalars")

    def __init__(self, command: Any, dim: Any, arrays: tuple[int, ...], scalars: dict[int, Any]):
        self.command, self.dim, self.arrays, self.scalars = command, dim, arrays, scalars
        self.descriptors, self.slots, self.displaced = {}, {}, []
        for i in arrays:  # the launch's parameter is the slot's descriptor itself: writing its bytes sets the argument
            descriptor = self.descriptors[i] = _descriptor_type()(0, 0, 1, (0,), [0])
            self.slots[i] = memoryview(descriptor).cast("B")
            command.set_param_at_index_from_ctype(i, descriptor)


def _scalar_key(arg: Any) -> Any:
    """What tells a scalar argument's value apart cheaply: the number itself, a Warp vector's (type, bytes) (Warp's
    own ``==`` on vectors costs about 20 us), else a fresh object (never equal: always re-packed)."""
    if isinstance(arg, (int, float)):
        return (type(arg), arg)
    if isinstance(arg, ctypes.Array):
        return (type(arg), bytes(arg))
    return object()


def _total(dim: Any) -> int:
    return dim if isinstance(dim, int) else math.prod(dim)


def _replay(kernel: Any, dim: Any, inputs: list[Any], like: torch.Tensor, block_dim: int) -> _Replay:
    """This thread's recorded launch of ``kernel`` on ``like``'s device, set to ``dim`` and ``inputs``."""
    replays = getattr(_replays, "table", None)
    if replays is None:
        replays = _replays.table = {}
    key = (kernel, like.device, block_dim)
    replay = replays.get(key)
    if replay is None:  # record: Warp packs and checks every argument once
        command = warp().launch(kernel, dim=dim, inputs=[as_ctype(a) for a in inputs], device=device_of(like),
                                block_dim=block_dim, record_cmd=True)
        is_array = warp().types.is_array
        arrays = tuple(i for i, a in enumerate(kernel.adj.args) if is_array(a.type))
        scalars = {i: _scalar_key(a) for i, a in enumerate(inputs) if i not in arrays}
        replay = replays[key] = _Replay(command, dim, arrays, scalars)
    command = replay.command
    if dim != replay.dim:
        command.set_dim(dim)
        replay.dim = dim
    slots, displaced = replay.slots, replay.displaced
    for i in replay.arrays:
        arg = inputs[i]
        if type(arg) is PackedArray:
            slots[i][:] = arg[1]  # the slot's bytes (a memoryview): it is the launch's parameter
            continue
        if isinstance(arg, ctypes.Structure):
            command.set_param_at_index_from_ctype(i, arg)
        else:  # a wp.array: Warp packs and checks it
            command.set_param_at_index(i, arg)
        displaced.append(i)
    scalars = replay.scalars
    for i, previous in scalars.items():
        value = _scalar_key(inputs[i])
        if value != previous:
            command.set_param_at_index(i, inputs[i])  # Warp packs and checks it
            scalars[i] = value
    return replay


def launch(kernel: Any, dim: Any, inputs: list[Any], like: torch.Tensor, block_dim: int | None = None) -> None:
    """Launch ``kernel`` on ``like``'s device and, on CUDA, on PyTorch's current stream (``block_dim``: threads
    per block on CUDA, Warp's default when None). An empty launch does nothing."""
    kernel = concrete(kernel, inputs)
    stream, block_dim = stream_of(like), block_dim or 256
    if not REPLAY_LAUNCHES or len(inputs) != len(kernel.adj.args) or _total(dim) == 0:
        warp().launch(kernel, dim=dim, inputs=[as_ctype(a) for a in inputs], device=device_of(like), stream=stream,
                      block_dim=block_dim)
        if cuda_graphs.capturing():
            cuda_graphs.keep_alive(kernel.module.load(device_of(like), block_dim))
        return
    replay = _replay(kernel, dim, inputs, like, block_dim)
    if cuda_graphs.capturing():  # a CUDA graph calls this module's function: not to be unloaded before it
        cuda_graphs.keep_alive(replay.command.module_exec)
    try:
        replay.command.launch(stream)
    finally:  # the replay's descriptors back where another array stood in (they hold no tensor)
        for i in replay.displaced:
            replay.command.set_param_at_index_from_ctype(i, replay.descriptors[i])
        replay.displaced.clear()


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
