"""Shared fixtures: every op test runs on every backend, and on CUDA too where a GPU is present."""

from __future__ import annotations

import pytest
import torch

from unilion.bench.workloads import one_thread
from unilion.kernels import BACKENDS, warp_runtime

warp_runtime.CHECK_DESCRIPTORS = True  # every launch's descriptors against its kernel's declared types

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture(params=DEVICES)
def device(request: pytest.FixtureRequest) -> torch.device:
    return torch.device(request.param)


@pytest.fixture
def one_torch_thread():
    """Small-tensor model tests run on one torch thread (see ``unilion.bench.workloads.one_thread``)."""
    with one_thread():
        yield
