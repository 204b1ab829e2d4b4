"""Argument checks shared by the functional API: they run before any kernel launch and raise
``TypeError`` (wrong type or dtype) or ``ValueError`` (wrong shape, device or value), naming the argument."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
INDEX_DTYPES = (torch.int32, torch.int64)


def tensor(name: str, value: object, *, ndim: int | None = None, dtypes: Sequence[torch.dtype] | None = None,
           shape: Sequence[int | None] | None = None) -> torch.Tensor:
    """Check that ``value`` is a tensor of the given rank, dtype family and shape (``None`` = any size)."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    actual = value.shape
    if ndim is not None and len(actual) != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D tensor, got shape {tuple(actual)}")
    if dtypes is not None and value.dtype not in dtypes:
        names = ", ".join(str(d).replace("torch.", "") for d in dtypes)
        raise TypeError(f"{name}: expected dtype in ({names}), got {str(value.dtype).replace('torch.', '')}")
    if shape is not None and not _shape_matches(actual, shape):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(actual)}")
    return value


def _shape_matches(actual: torch.Size, shape: Sequence[int | None]) -> bool:
    if len(actual) != len(shape):
        return False
    for want, got in zip(shape, actual):  # a loop, not any(): these checks run on every call of every op
        if want is not None and want != got:
            return False
    return True


def same_device(names_and_tensors: Sequence[tuple[str, torch.Tensor]]) -> torch.device:
    """All tensors on one device; returns it."""
    first_name, first = names_and_tensors[0]
    for name, t in names_and_tensors[1:]:
        if t.device != first.device:
            raise ValueError(f"{name}: expected device {first.device} (the device of {first_name}), got {t.device}")
    return first.device


def int_tuple(name: str, value: object, length: int, *, minimum: int = 1) -> tuple[int, ...]:
    """A tuple of ``length`` Python ints, each ``>= minimum``."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if not _is_sequence(value) or len(value) != length:
        raise ValueError(f"{name}: expected a sequence of {length} integers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"{name}: expected integers, got {value!r}")
        if v < minimum:
            raise ValueError(f"{name}: every entry must be >= {minimum}, got {value!r}")
        out.append(int(v))
    return tuple(out)


def _is_sequence(value: object) -> bool:
    """A sequence, not a string: tuples and lists first (the ABC check costs a microsecond on every op's call)."""
    return isinstance(value, (tuple, list)) or (isinstance(value, Sequence) and not isinstance(value, (str, bytes)))


def float_tuple(name: str, value: object, length: int, *, positive: bool = False) -> tuple[float, ...]:
    """A tuple of ``length`` finite Python floats (strictly positive if asked)."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if not _is_sequence(value) or len(value) != length:
        raise ValueError(f"{name}: expected a sequence of {length} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(f"{name}: expected numbers, got {value!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"{name}: entries must be finite, got {value!r}")
        if positive and v <= 0:
            raise ValueError(f"{name}: entries must be > 0, got {value!r}")
        out.append(v)
    return tuple(out)


def positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    if value <= 0:
        raise ValueError(f"{name}: expected a positive int, got {value}")
    return value


def choice(name: str, value: object, options: Sequence[str]) -> str:
    if value not in options:
        raise ValueError(f"{name}: expected one of {', '.join(options)}, got {value!r}")
    return str(value)
