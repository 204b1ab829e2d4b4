import pytest
import torch

import unilion.autograd as ua

REDUCTIONS = ["sum", "mean", "max"]


def make(rows, segments, channels, seed, dtype=torch.float64, device="cpu", skip=True):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(rows, channels, generator=g, dtype=torch.float64)
    src[::5] = src[::5].round()  # exact ties for max
    low = -1 if skip else 0
    index = torch.randint(low, max(segments, 1), (rows,), generator=g) if segments else torch.full((rows,), -1)
    return src.to(dtype).to(device), index.to(device)


@pytest.mark.parametrize("reduce", REDUCTIONS)
@pytest.mark.parametrize("shape", [(0, 4, 3), (1, 1, 1), (200, 13, 5), (3000, 700, 16), (50, 0, 2), (40, 8, 0),
                                   (20000, 3000, 24)])  # the last: Warp's CPU row kernels in concurrent shards
def test_forward_and_backward_match_reference(backend, device, reduce, shape):
    rows, segments, channels = shape
    src, index = make(rows, segments, channels, seed=rows, dtype=torch.float32, device=device)
    grad = torch.randn(segments, channels, device=device)
    results = []
    for name in (backend, "reference"):
        x = src.clone().requires_grad_()
        out = ua.scatter_reduce(x, index, segments, reduce, backend=name)
        out.backward(grad)
        results.append((out.detach().cpu(), x.grad.cpu()))
    (out, dx), (ref_out, ref_dx) = results
    assert out.shape == (segments, channels)
    torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dx, ref_dx, rtol=1e-5, atol=1e-5)


def test_reference_semantics():
    src = torch.tensor([[1.0, 5.0], [3.0, 5.0], [2.0, -1.0], [9.0, 9.0]])
    index = torch.tensor([0, 0, 2, -1])
    assert ua.scatter_reduce(src, index, 3, "sum", backend="reference").tolist() == [[4, 10], [0, 0], [2, -1]]
    assert ua.scatter_reduce(src, index, 3, "mean", backend="reference").tolist() == [[2, 5], [0, 0], [2, -1]]
    x = src.clone().requires_grad_()
    out = ua.scatter_reduce(x, index, 3, "max", backend="reference")
    assert out.tolist() == [[3, 5], [0, 0], [2, -1]]
    out.sum().backward()
    # tie on channel 1 of segment 0: the gradient goes to the lower row only
    assert x.grad.tolist() == [[0, 1], [1, 0], [1, 1], [0, 0]]


@pytest.mark.parametrize("reduce", REDUCTIONS)
def test_gradcheck_float64(backend, reduce):
    src, index = make(30, 7, 3, seed=2)
    src = src + torch.linspace(0, 1e-2, src.numel(), dtype=torch.float64).view_as(src)  # no ties under eps
    src.requires_grad_()
    assert torch.autograd.gradcheck(lambda s: ua.scatter_reduce(s, index, 7, reduce, backend=backend), (src,))


def test_gather_rows_gradcheck_float64(backend):
    src = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    index = torch.tensor([5, 0, -1, 5, 2, 2, 2])
    assert torch.autograd.gradcheck(lambda s: ua.gather_rows(s, index, backend=backend), (src,))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs(backend, dtype):
    src, index = make(500, 20, 4, seed=1, dtype=dtype)
    out = ua.scatter_reduce(src, index, 20, "mean", backend=backend)
    assert out.dtype == dtype
    ref = ua.scatter_reduce(src.float(), index, 20, "mean", backend="reference")
    torch.testing.assert_close(out.float(), ref, rtol=1e-2, atol=1e-2)


@pytest.mark.parametrize("call, error, match", [
    (lambda s, i: ua.scatter_reduce(s[0], i, 4), ValueError, "src"),
    (lambda s, i: ua.scatter_reduce(s.long(), i, 4), TypeError, "src"),
    (lambda s, i: ua.scatter_reduce(s, i.float(), 4), TypeError, "index"),
    (lambda s, i: ua.scatter_reduce(s, i[:-1], 4), ValueError, "index"),
    (lambda s, i: ua.scatter_reduce(s, i + 10, 4), ValueError, "index"),
    (lambda s, i: ua.scatter_reduce(s, i - 5, 4), ValueError, "index"),
    (lambda s, i: ua.scatter_reduce(s, i, -1), ValueError, "num_segments"),
    (lambda s, i: ua.scatter_reduce(s, i, 4, "min"), ValueError, "reduce"),
    (lambda s, i: ua.gather_rows(s, i + 100), ValueError, "index"),
])
def test_bad_input(backend, call, error, match):
    src, index = make(10, 4, 2, seed=0, skip=False)
    with ua.use_backend(backend), pytest.raises(error, match=match):
        call(src, index)


@pytest.mark.parametrize("reduce", ["sum", "mean"])
@pytest.mark.parametrize("shape", [(0, 4, 3), (1, 1, 1), (200, 13, 5), (3000, 700, 16), (50, 0, 2), (40, 8, 0)])
def test_warp_sorted_sums_are_the_one_thread_sums(monkeypatch, device, reduce, shape):
    """The deterministic sums (rows gathered per segment in a stable sort: the CUDA path, forced here on every
    device) equal the reference, and on the CPU equal its one-thread atomic adds bit for bit (same order)."""
    from unilion.kernels import warp_common as wc

    rows, segments, channels = shape
    src, index = make(rows, segments, channels, seed=rows + 1, dtype=torch.float32, device=device)
    plain = ua.scatter_reduce(src.cpu(), index.cpu(), segments, reduce, backend="warp")
    monkeypatch.setattr(wc, "SORTED_GROUPING", {"cpu", "cuda"})
    got = ua.scatter_reduce(src, index, segments, reduce, backend="warp")
    again = ua.scatter_reduce(src, index, segments, reduce, backend="warp")
    ref = ua.scatter_reduce(src.cpu(), index.cpu(), segments, reduce, backend="reference")
    torch.testing.assert_close(got.cpu(), ref, rtol=1e-5, atol=1e-5)
    assert torch.equal(got, again)
    assert torch.equal(got.cpu(), plain)
