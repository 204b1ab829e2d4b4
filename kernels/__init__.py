"""Compute kernels: one folder per op, each with ``warp.py``, ``taichi.py`` and ``reference.py``.

Torch tensors in and out, on the input's device; no modules, no autograd (that is ``unilion.autograd``).
"""

from unilion.kernels.registry import BACKENDS, DEFAULT_BACKEND, current_backend, kernel, kernel_inputs, use_backend

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "current_backend", "kernel", "kernel_inputs", "use_backend"]
