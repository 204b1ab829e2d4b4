"""Backend registry: which implementation of a kernel op runs.

Precedence, highest first: a per-call ``backend=`` argument, the innermost ``use_backend(...)``
context, the ``UNILION_BACKEND`` environment variable, then the default ``"warp"``.
Backend modules are imported lazily, so importing ``unilion`` never imports Warp or Taichi.
"""

from __future__ import annotations

import contextlib
import contextvars
import importlib
import os
from collections.abc import Callable, Iterator
from typing import Any

BACKENDS: tuple[str, ...] = ("warp", "taichi", "reference")
DEFAULT_BACKEND = "warp"
ENV_VAR = "UNILION_BACKEND"

_context_backend: contextvars.ContextVar[str | None] = contextvars.ContextVar("unilion_backend", default=None)


def validate_backend(name: str) -> str:
    """Return ``name`` if it is a known backend, else raise ``ValueError`` listing the valid ones."""
    if not isinstance(name, str) or name not in BACKENDS:
        raise ValueError(f"backend: unknown backend {name!r}; expected one of {', '.join(BACKENDS)}")
    return name


def current_backend(backend: str | None = None) -> str:
    """Resolve the backend for one call (see the module docstring for the precedence)."""
    if backend is not None:
        return validate_backend(backend)
    scoped = _context_backend.get()
    if scoped is not None:
        return scoped
    from_env = os.environ.get(ENV_VAR)
    if from_env:
        return validate_backend(from_env)
    return DEFAULT_BACKEND


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[str]:
    """Context manager selecting the backend for every op called inside it."""
    token = _context_backend.set(validate_backend(name))
    try:
        yield name
    finally:
        _context_backend.reset(token)


def kernel(op: str, function: str, backend: str | None = None) -> Callable[..., Any]:
    """The ``function`` of op ``op`` (a folder of ``unilion.kernels``) in the resolved backend."""
    module = importlib.import_module(f"unilion.kernels.{op}.{current_backend(backend)}")
    return getattr(module, function)


# Backends that are handed detached tensors: Taichi probes the ``.grad`` of the torch tensors it is given (a warning
# on non-leaf tensors); Warp and the reference read them as they are (a detach costs ~0.7 us of host time a tensor).
_DETACHED = frozenset({"taichi"})


def kernel_inputs(backend: str, *tensors: Any) -> list[Any]:
    """``tensors`` as ``backend``'s kernels take them inside an autograd Function: detached where the backend needs
    it (``None`` entries pass through)."""
    if backend in _DETACHED:
        return [None if t is None else t.detach() for t in tensors]
    return list(tensors)

