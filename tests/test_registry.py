import os
import subprocess
import sys

import pytest
import torch

import unilion.autograd as ua
from unilion.kernels import BACKENDS, current_backend, use_backend


def test_default_is_warp(monkeypatch):
    monkeypatch.delenv("UNILION_BACKEND", raising=False)
    assert current_backend() == "warp"


def test_precedence_call_over_context_over_env(monkeypatch):
    monkeypatch.setenv("UNILION_BACKEND", "reference")
    assert current_backend() == "reference"
    with use_backend("taichi"):
        assert current_backend() == "taichi"
        with use_backend("warp"):
            assert current_backend() == "warp"
        assert current_backend() == "taichi"
        assert current_backend("reference") == "reference"
    assert current_backend() == "reference"


@pytest.mark.parametrize("name", ["cuda", "Warp", "", "triton"])
def test_unknown_backend_lists_valid(name):
    with pytest.raises(ValueError, match="warp, taichi, reference"):
        with use_backend(name):
            pass
    with pytest.raises(ValueError, match="backend"):
        ua.scatter_reduce(torch.zeros(2, 1), torch.zeros(2, dtype=torch.long), 1, backend=name or "x")


def test_unknown_env_backend(monkeypatch):
    monkeypatch.setenv("UNILION_BACKEND", "gpu")
    with pytest.raises(ValueError, match="UNILION_BACKEND|backend"):
        current_backend()


def test_backends_are_imported_lazily():
    code = "import sys, unilion, unilion.autograd, unilion.kernels; print('warp' in sys.modules, 'taichi' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=os.path.dirname(os.path.abspath(__file__)) + "/..")
    assert out.stdout.split() == ["False", "False"]


def test_each_backend_is_used(backend):
    # The chosen backend's module really runs: the result matches, and the module is now imported.
    src = torch.arange(6.0).view(3, 2)
    out = ua.scatter_reduce(src, torch.tensor([1, 0, 1]), 2, "sum", backend=backend)
    assert torch.equal(out, torch.tensor([[2.0, 3.0], [4.0, 6.0]]))
    assert f"unilion.kernels.scatter_reduce.{backend}" in sys.modules
    assert backend in BACKENDS


def test_kernel_inputs_detach_for_taichi_only():
    from unilion.kernels import kernel_inputs

    leaf = torch.ones(3, requires_grad=True)
    non_leaf = leaf * 2
    for backend in ("warp", "reference"):
        same = kernel_inputs(backend, leaf, None, non_leaf)
        assert same[0] is leaf and same[1] is None and same[2] is non_leaf
    detached = kernel_inputs("taichi", leaf, None, non_leaf)
    assert detached[1] is None
    assert not detached[0].requires_grad and not detached[2].requires_grad
    assert detached[2].data_ptr() == non_leaf.data_ptr()
