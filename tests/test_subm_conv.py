import math

import pytest
import torch

import unilion.autograd.subm_conv as sc
from unilion.autograd import SparseVoxels
from unilion.kernels import use_backend
from unilion.kernels.subm_conv import reference
from unilion.model.sparse_conv import SpatialFeatureDescriptor, SubMConv3d
from voxel_cases import random_coords

SHAPE = (7, 9, 11)


def make_case(num, batch_size=2, c_in=4, c_out=5, kernel_size=(3, 3, 3), seed=0, dtype=torch.float64,
              device="cpu", shape=SHAPE):
    coords = random_coords(num, batch_size, shape, seed, device=device)
    g = torch.Generator().manual_seed(seed + 1)
    features = torch.randn(coords.shape[0], c_in, generator=g, dtype=torch.float64)
    weight = torch.randn(*kernel_size, c_in, c_out, generator=g, dtype=torch.float64) / math.sqrt(c_in * 27)
    bias = torch.randn(c_out, generator=g, dtype=torch.float64)
    return coords, features.to(dtype).to(device), weight.to(dtype).to(device), bias.to(dtype).to(device)


def dense_conv(features, coords, weight, bias, shape=SHAPE, dilation=(1, 1, 1)):
    """The oracle: torch conv3d over the densified grid, read at the active sites."""
    c = coords.long().cpu()
    batch_size = int(c[:, 0].max()) + 1 if c.shape[0] else 1
    grid = torch.zeros(batch_size, features.shape[1], *shape, dtype=features.dtype)
    grid[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = features.cpu()
    kernel = weight.cpu().permute(4, 3, 0, 1, 2)  # [C_out, C_in, kz, ky, kx]
    padding = tuple(d * (k // 2) for d, k in zip(dilation, weight.shape[:3]))
    out = torch.nn.functional.conv3d(grid, kernel, None if bias is None else bias.cpu(), padding=padding,
                                     dilation=dilation)
    return out[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]]


def triple(v):
    return (v,) * 3 if isinstance(v, int) else v


def conv(features, coords, weight, bias, backend, dilation=1, shape=SHAPE):
    kmap = sc.build_kernel_map(coords, shape, tuple(weight.shape[:3]), dilation, backend=backend)
    return sc.subm_conv3d(features, kmap, weight, bias, backend=backend)


# Against the dense oracle and the reference ------------------------------------------------------------------


@pytest.mark.parametrize("kernel_size, dilation", [((3, 3, 3), 1), ((1, 1, 1), 1), ((3, 1, 5), 1), ((3, 3, 3), 2),
                                                   ((5, 5, 5), (1, 2, 1))])
def test_reference_matches_dense_conv3d(kernel_size, dilation):
    coords, x, w, b = make_case(400, kernel_size=kernel_size, seed=3)
    got = conv(x, coords, w, b, "reference", dilation)
    want = dense_conv(x, coords, w, b, dilation=triple(dilation))
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kernel_size, dilation", [((3, 3, 3), 1), ((3, 1, 5), (2, 1, 1))])
@pytest.mark.parametrize("num", [0, 1, 600])
def test_backends_match_reference(backend, device, kernel_size, dilation, num):
    coords, x, w, b = make_case(num, kernel_size=kernel_size, seed=num, dtype=torch.float32, device=device)
    kmap = sc.build_kernel_map(coords, SHAPE, kernel_size, dilation, backend=backend)
    ref_map = sc.build_kernel_map(coords, SHAPE, kernel_size, dilation, backend="reference")
    for got, want in zip(kmap.rulebook[:3], ref_map.rulebook[:3]):
        assert torch.equal(got.cpu(), want.cpu())
    assert kmap.rulebook.starts == ref_map.rulebook.starts
    grad = torch.randn(x.shape[0], w.shape[-1], device=device)
    results = []
    for name, m in ((backend, kmap), ("reference", ref_map)):
        xx, ww, bb = (t.clone().requires_grad_() for t in (x, w, b))
        out = sc.subm_conv3d(xx, m, ww, bb, backend=name)
        out.backward(grad)
        results.append([t.detach().cpu() for t in (out, xx.grad, ww.grad, bb.grad)])
    for got, want in zip(*results):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    if num:
        torch.testing.assert_close(results[0][0].double(), dense_conv(x.double(), coords, w.double(), b.double(),
                                                                      dilation=triple(dilation)),
                                   rtol=1e-5, atol=1e-5)


def test_gradcheck_float64(backend):
    coords, x, w, b = make_case(60, c_in=3, c_out=2, seed=5, shape=(4, 5, 6))
    kmap = sc.build_kernel_map(coords, (4, 5, 6), backend=backend)
    inputs = tuple(t.clone().requires_grad_() for t in (x, w, b))
    assert torch.autograd.gradcheck(lambda f, wt, bs: sc.subm_conv3d(f, kmap, wt, bs, backend=backend), inputs)


def test_gradcheck_float64_gathered_driver(monkeypatch):
    """gradcheck through the autograd Function with the warp backend running the CUDA (gathered) driver on the
    CPU: its split-K weight gradient (small slices), paired gather and as_strided buckets."""
    from unilion.kernels.subm_conv import warp as warp_backend

    def forward(features, weight, bias, rulebook):
        return reference.gathered_forward(features, weight, bias, rulebook, *warp_backend._cuda_rows(features)[:3])

    def backward(grad_out, features, weight, rulebook, need_features, need_weight):
        return reference.gathered_backward(grad_out, features, weight, rulebook, need_features, need_weight,
                                           *warp_backend._cuda_rows(features))

    monkeypatch.setattr(warp_backend, "forward", forward)
    monkeypatch.setattr(warp_backend, "backward", backward)
    monkeypatch.setattr(reference, "SPLIT_ROWS", 3)
    coords, x, w, b = make_case(60, c_in=3, c_out=2, seed=5, shape=(4, 5, 6))
    kmap = sc.build_kernel_map(coords, (4, 5, 6), backend="warp")
    assert reference.bucketed_pairs(kmap.rulebook).slices > 1
    inputs = tuple(t.clone().requires_grad_() for t in (x, w, b))
    assert torch.autograd.gradcheck(lambda f, wt, bs: sc.subm_conv3d(f, kmap, wt, bs, backend="warp"), inputs)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_split_weight_grad_values(monkeypatch, device, dtype):
    """The gathered driver's split-K weight gradient (several slices) and feature gradient, in each dtype, against
    the float32 reference: on CUDA the warp backend takes that driver itself (cuBLAS batched GEMMs; half types with
    its implicit GEMM off), on the CPU it is forced."""
    from unilion.kernels.subm_conv import warp as warp_backend

    monkeypatch.setattr(warp_backend, "IMPLICIT_HALF", False)
    if device.type == "cpu":
        def backward(grad_out, features, weight, rulebook, need_features, need_weight):
            return reference.gathered_backward(grad_out, features, weight, rulebook, need_features, need_weight,
                                               *warp_backend._cuda_rows(features))

        monkeypatch.setattr(warp_backend, "backward", backward)
    monkeypatch.setattr(reference, "SPLIT_ROWS", 7)
    shape = (8, 16, 16)
    coords = random_coords(600, 1, shape, seed=3, device=device)
    kmap = sc.build_kernel_map(coords, shape, backend="warp")
    assert reference.bucketed_pairs(kmap.rulebook).slices > 1
    g = torch.Generator().manual_seed(4)
    x = torch.randn(coords.shape[0], 16, generator=g).to(device=device, dtype=dtype)
    w = (torch.randn(3, 3, 3, 16, 8, generator=g) / 12).to(device=device, dtype=dtype)
    grad_out = torch.randn(coords.shape[0], 8, generator=g).to(device=device, dtype=dtype)
    xx, ww = x.clone().requires_grad_(), w.clone().requires_grad_()
    sc.subm_conv3d(xx, kmap, ww, backend="warp").backward(grad_out)
    want_x, want_w = reference.backward(grad_out.float(), x.float(), w.float().reshape(27, 16, 8), kmap.rulebook,
                                        True, True)
    tol = 1e-5 if dtype == torch.float32 else 1e-2
    for got, want in ((xx.grad, want_x), (ww.grad.reshape(27, 16, 8), want_w)):
        assert got.dtype == dtype
        torch.testing.assert_close(got.float(), want, rtol=tol, atol=tol * float(want.abs().max()))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_dtypes(backend, device, dtype):
    coords, x, w, b = make_case(500, c_in=16, c_out=8, seed=7, dtype=dtype, device=device)
    xx, ww = x.clone().requires_grad_(), w.clone().requires_grad_()
    out = conv(xx, coords, ww, b, backend)
    assert out.dtype == dtype
    out.float().square().sum().backward()
    assert xx.grad.dtype == dtype and ww.grad.dtype == dtype
    want = dense_conv(x.double(), coords, w.double(), b.double())
    torch.testing.assert_close(out.double().cpu(), want, rtol=2e-2, atol=2e-2)


def test_bucketed_pairs_pad_each_offset_to_its_bucket():
    """The gathered driver's layout: every real pair once, in its offset's block; blocks of a bucket as long as
    its longest offset, within BUCKET_PADDING of each real count; padding rows out of every output."""
    coords, *_ = make_case(500, c_in=4, c_out=4, seed=11, dtype=torch.float32)
    rulebook = sc.build_kernel_map(coords, SHAPE).rulebook
    pairs = reference.bucketed_pairs(rulebook)
    assert reference.bucketed_pairs(rulebook) is pairs  # cached
    padded, s = pairs.rulebook, rulebook.starts
    real = {(int(o), i, q) for o in range(len(s) - 1)
            for i, q in zip(rulebook.in_index[s[o]:s[o + 1]].tolist(), rulebook.out_index[s[o]:s[o + 1]].tolist())}
    seen = set()
    for first, block, count, rows in pairs.buckets:
        for j in range(block, block + count):
            o = int(pairs.offsets[j])
            a, end, b = padded.starts[j], padded.cache["valid_ends"][j], padded.starts[j + 1]
            assert b - a == rows and end - a == s[o + 1] - s[o] >= (1 - reference.BUCKET_PADDING) * rows
            seen |= {(o, i, q) for i, q in zip(padded.in_index[a:end].tolist(), padded.out_index[a:end].tolist())}
            assert (padded.out_index[end:b] == -1).all()
    assert seen == real and int((~pairs.real).sum()) == padded.starts[-1] - s[-1]
    row_start, rows_csr = reference.output_pairs(padded)
    assert rows_csr.shape[0] == s[-1] and (padded.out_index[rows_csr.long()] >= 0).all()


@pytest.mark.parametrize("max_padding", [-1.0, 0.0])
def test_bucketed_layout_variants(max_padding, monkeypatch):
    """One offset a bucket (-1) and equal counts only (0, mirror offsets): no padding; the gathered driver gives
    the reference's results under each."""
    monkeypatch.setattr(reference, "BUCKET_PADDING", max_padding)
    coords, x, w, b = make_case(500, c_in=4, c_out=6, seed=11, dtype=torch.float32)
    rulebook = sc.build_kernel_map(coords, SHAPE).rulebook
    pairs = reference.bucketed_pairs(rulebook)
    assert bool(pairs.real.all()) and pairs.rulebook.starts[-1] == rulebook.starts[-1]
    singles = len(pairs.buckets) == len(pairs.offsets)
    assert singles if max_padding < 0 else len(pairs.buckets) <= (len(pairs.offsets) + 1) // 2  # mirror pairs
    flat, g = w.reshape(27, 4, 6), torch.randn(x.shape[0], 6)
    torch.testing.assert_close(reference.gathered_forward(x, flat, b, rulebook, reference.torch_gather,
                                                          reference.torch_sum_pairs),
                               reference.forward(x, flat, b, rulebook))
    for got, want in zip(reference.gathered_backward(g, x, flat, rulebook, True, True, reference.torch_gather,
                                                     reference.torch_sum_pairs),
                         reference.backward(g, x, flat, rulebook, True, True)):
        torch.testing.assert_close(got, want)


@pytest.mark.parametrize("case", ["random", "dense", "one_pair", "kernel_1x1x3", "dilated"])
@pytest.mark.parametrize("max_padding", [None, -1.0, 0.0])
def test_warp_layout_builders_match_torch(device, case, max_padding):
    """The Warp builders of the gathered driver's layout (padded rows in one launch, the output CSR in two) give
    exactly the torch builders' arrays: the same rows, so the same summation order."""
    from unilion.kernels.subm_conv import warp as warp_backend

    kernel_size, dilation, shape = (3, 3, 3), (1, 1, 1), SHAPE
    if case == "random":
        coords = random_coords(500, 2, SHAPE, seed=21, device=device)
    elif case == "dense":  # every site of a small grid, two samples
        z, y, x = torch.meshgrid(*(torch.arange(n) for n in (3, 4, 5)), indexing="ij")
        one = torch.stack((torch.zeros_like(z), z, y, x), -1).reshape(-1, 4)
        coords = torch.cat((one, one + torch.tensor((1, 0, 0, 0)))).int().to(device)
        shape = (3, 4, 5)
    elif case == "one_pair":
        coords = torch.tensor([[0, 2, 2, 2], [0, 2, 2, 3]], dtype=torch.int32, device=device)
    elif case == "kernel_1x1x3":
        coords, kernel_size = random_coords(300, 1, SHAPE, seed=22, device=device), (1, 1, 3)
    else:
        coords, dilation = random_coords(400, 2, SHAPE, seed=23, device=device), (2, 1, 2)
    rulebook = sc.build_kernel_map(coords, shape, kernel_size, dilation, backend="warp").rulebook
    pairs = reference.bucketed_pairs(rulebook, max_padding)
    source, meta = pairs.rulebook.cache["pair_source"]
    assert source is rulebook
    padded_rows = pairs.rulebook.starts[-1]
    for got, want in zip(warp_backend.warp_pad_rows(rulebook, meta, padded_rows),
                         reference.torch_pad_rows(rulebook, meta, padded_rows)):
        assert got.dtype == want.dtype and torch.equal(got, want)
    for got, want in zip(warp_backend.warp_output_pairs(pairs.rulebook), reference.torch_output_pairs(pairs.rulebook)):
        assert got.dtype == want.dtype and torch.equal(got, want)
    # without a bucketed source, the Warp builder is the torch one
    for got, want in zip(warp_backend.warp_output_pairs(rulebook), reference.torch_output_pairs(rulebook)):
        assert torch.equal(got, want)


@pytest.mark.parametrize("channels", [(6, 3), (16, 8)], ids=str)  # (16, 8): rows of whole 16-byte vectors
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_drivers_with_every_row_kernel(dtype, channels):
    """The fast drivers on the CPU, with small tiles and blocks, and the CUDA driver with every backend's row
    kernels (Warp's and Taichi's run on the CPU too)."""
    from unilion.kernels.subm_conv import taichi as taichi_backend
    from unilion.kernels.subm_conv import warp as warp_backend

    c_in, c_out = channels
    coords, x, w, b = make_case(500, c_in=c_in, c_out=c_out, seed=11, dtype=torch.float32)
    kmap = sc.build_kernel_map(coords, SHAPE)
    flat = w.reshape(27, c_in, c_out)
    g = torch.randn(x.shape[0], c_out)
    xd, fd, bd, gd = x.to(dtype), flat.to(dtype), b.to(dtype), g.to(dtype)
    # The float32 reference of the rounded inputs; half types then differ by their GEMM outputs' rounding.
    want = reference.forward(xd.float(), fd.float(), bd.float(), kmap.rulebook)
    want_x, want_w = reference.backward(gd.float(), xd.float(), fd.float(), kmap.rulebook, True, True)
    rel = 1e-5 if dtype == torch.float32 else 1e-2

    def close(got, expected):
        torch.testing.assert_close(got.float(), expected, rtol=rel, atol=rel * float(expected.abs().max()))

    for tile in (16, 100, 4096):
        plan = reference.tile_plan(kmap.rulebook, tile)
        warp_plan = warp_backend.warp_plan_arrays(kmap.rulebook, tile)
        for got, want_array in zip(warp_plan, reference.torch_plan_arrays(kmap.rulebook, tile)):
            assert torch.equal(got, want_array)
        close(reference.tiled_forward(xd, fd, bd, plan), want)
        close(reference.tiled_forward(gd, reference.transposed_weight(fd), None, plan), want_x)
    pairs = reference.bucketed_pairs(kmap.rulebook)
    assert not pairs.real.all() and len(pairs.buckets) < len(pairs.offsets)  # padded buckets run below
    rows = [(reference.torch_gather, reference.torch_sum_pairs),
            (warp_backend.warp_gather, warp_backend.warp_sum_pairs)]
    if dtype == torch.float32:  # Taichi's row kernels take float32 / float64 only
        rows.append((taichi_backend.taichi_gather, taichi_backend.taichi_sum_pairs))
    for gather, sum_pairs in rows:
        close(reference.gathered_forward(xd, fd, bd, kmap.rulebook, gather, sum_pairs), want)
        got_x, got_w = reference.gathered_backward(gd, xd, fd, kmap.rulebook, True, True, gather, sum_pairs)
        close(got_x, want_x)
        close(got_w, want_w)
        assert reference.gathered_backward(gd, xd, fd, kmap.rulebook, False, True, gather, sum_pairs)[0] is None
    for gather_pairs in (reference.torch_gather_pairs, warp_backend.warp_gather_pairs):  # the paired gathers
        for need_x in (True, False):
            got_x, got_w = reference.gathered_backward(gd, xd, fd, kmap.rulebook, need_x, True, warp_backend.warp_gather,
                                                       warp_backend.warp_sum_pairs, None, gather_pairs)
            close(got_w, want_w)
            assert (got_x is None) != need_x and (got_x is None or close(got_x, want_x) is None)
    for block in (7, 1 << 20):
        close(reference.weight_grad(gd, xd, kmap.rulebook, reference.torch_gather, block), want_w)


# The gathered driver's split-K weight gradient ---------------------------------------------------------------


@pytest.mark.parametrize("split", [1, 2, 7, 4096])
def test_split_slices_cover_each_block(split):
    """The fewest equal slices of at most ``split`` rows; rows rounded up by less than a slice count. Counts just
    below, at and above multiples of ``split``."""
    for rows in sorted({0, 1, split - 1, split, split + 1, 2 * split - 1, 2 * split, 2 * split + 1, 3 * split + 2}):
        slices, padded = reference.split_slices(rows, split)
        assert slices == max(1, math.ceil(rows / split))
        assert padded % slices == 0 and padded // slices <= split and 0 <= padded - rows < slices
    with pytest.raises(ValueError, match="split_rows"):
        reference.split_slices(10, 0)


def _gathered_grads(x, flat, rulebook, g, rows=(reference.torch_gather, reference.torch_sum_pairs)):
    return reference.gathered_backward(g, x, flat, rulebook, True, True, *rows)


@pytest.mark.parametrize("shift", [-1, 0, 1])
@pytest.mark.parametrize("multiple", [1, 2, 3])
def test_split_weight_grad_at_slice_boundaries(monkeypatch, multiple, shift):
    """SPLIT_ROWS set so that the longest block's pairs lie just below, at or just above ``multiple`` slices: the
    split-K weight gradient (one batched GEMM a bucket, partials summed) equals the reference's, float64."""
    coords, x, w, b = make_case(500, c_in=3, c_out=4, seed=31)
    rulebook = sc.build_kernel_map(coords, SHAPE).rulebook
    longest = max(rulebook.starts[o + 1] - rulebook.starts[o] for o in range(27))
    split = max(1, (longest - shift) // multiple)
    monkeypatch.setattr(reference, "SPLIT_ROWS", split)
    pairs = reference.bucketed_pairs(rulebook)
    assert pairs.slices == math.ceil(longest / split) >= multiple
    for first, block, count, rows in pairs.buckets:
        assert rows % pairs.slices == 0 and rows // pairs.slices <= split
    flat, g = w.reshape(27, 3, 4), torch.randn(x.shape[0], 4, dtype=torch.float64)
    want_x, want_w = reference.backward(g, x, flat, rulebook, True, True)
    got_x, got_w = _gathered_grads(x, flat, rulebook, g)
    torch.testing.assert_close(got_w, want_w, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got_x, want_x, rtol=1e-12, atol=1e-12)


def test_split_weight_grad_with_default_split_rows():
    """A dense grid whose blocks exceed SPLIT_ROWS (several slices a block at the default), padded buckets
    included: the weight gradient equals the reference's (float64) and the Warp row kernels give the same."""
    from unilion.kernels.subm_conv import warp as warp_backend

    z, y, x = torch.meshgrid(*(torch.arange(n) for n in (10, 24, 24)), indexing="ij")
    coords = torch.stack((torch.zeros_like(z), z, y, x), -1).reshape(-1, 4).int()
    coords = coords[torch.randperm(coords.shape[0], generator=torch.Generator().manual_seed(3))[:5000]]
    shape = (10, 24, 24)
    rulebook = sc.build_kernel_map(coords, shape).rulebook
    pairs = reference.bucketed_pairs(rulebook)
    assert pairs.slices > 1 and pairs.padding is not None
    g = torch.Generator().manual_seed(4)
    feats = torch.randn(coords.shape[0], 4, generator=g, dtype=torch.float64)
    flat = torch.randn(27, 4, 3, generator=g, dtype=torch.float64)
    grad = torch.randn(coords.shape[0], 3, generator=g, dtype=torch.float64)
    want_x, want_w = reference.backward(grad, feats, flat, rulebook, True, True)
    for rows in ((reference.torch_gather, reference.torch_sum_pairs),
                 (warp_backend.warp_gather, warp_backend.warp_sum_pairs)):
        got_x, got_w = _gathered_grads(feats, flat, rulebook, grad, rows)
        torch.testing.assert_close(got_w, want_w, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(got_x, want_x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_split_weight_grad_half_types(monkeypatch, dtype):
    """Half types through the split (partials in the dtype, summed in float32): within the dtype's rounding of
    the float32 reference of the rounded inputs, as the unsplit GEMM is."""
    coords, x, w, _ = make_case(500, c_in=16, c_out=8, seed=33, dtype=torch.float32)
    rulebook = sc.build_kernel_map(coords, SHAPE).rulebook
    monkeypatch.setattr(reference, "SPLIT_ROWS", 7)
    assert reference.bucketed_pairs(rulebook).slices > 1
    xd, fd = x.to(dtype), w.reshape(27, 16, 8).to(dtype)
    gd = torch.randn(x.shape[0], 8).to(dtype)
    want_w = reference.backward(gd.float(), xd.float(), fd.float(), rulebook, False, True)[1]
    got_w = _gathered_grads(xd, fd, rulebook, gd)[1]
    assert got_w.dtype == dtype
    torch.testing.assert_close(got_w.float(), want_w, rtol=1e-2, atol=1e-2 * float(want_w.abs().max()))


@pytest.mark.parametrize("dtype, c_in", [(torch.float32, 16), (torch.float32, 3), (torch.float16, 8),
                                         (torch.float16, 3), (torch.bfloat16, 5), (torch.float64, 2)])
def test_warp_gather_pairs_matches_torch(dtype, c_in):
    """The backward's paired gather in one Warp launch equals its torch definition bit for bit: 16-byte words,
    int32 and int16 rows; x rows of negative indices zero, even where x holds NaN."""
    from unilion.kernels.subm_conv import warp as warp_backend

    g = torch.Generator().manual_seed(6)
    x = torch.randn(9, c_in, generator=g).to(dtype)
    x[0] = float("nan")
    grad = torch.randn(9, 4, generator=g).to(dtype)
    g_index = torch.randint(0, 9, (40,), generator=g)
    x_index = torch.randint(-1, 9, (40,), generator=g)
    x_index[::5], x_index[1] = -1, 0  # padding rows, and row 0 (the NaN row) gathered too
    outs = []
    for gather_pairs in (reference.torch_gather_pairs, warp_backend.warp_gather_pairs):
        g_out, x_out = torch.full((40, 4), 7.0, dtype=dtype), torch.full((40, c_in), 7.0, dtype=dtype)
        gather_pairs(grad, g_index, g_out, x, x_index, x_out)
        outs.append((g_out, x_out))
    (g_want, x_want), (g_got, x_got) = outs
    assert torch.equal(g_got, g_want) and torch.equal(x_got.isnan(), x_want.isnan())
    assert torch.equal(x_got.nan_to_num(), x_want.nan_to_num()) and not x_got[x_index < 0].any()
    assert bool((x_index < 0).any()) and bool((x_index == 0).any())


def test_split_weight_grad_empty_offsets_and_no_pairs():
    """Offsets without pairs (a flat sheet: every offset that moves in z) get a zero weight gradient; a single
    voxel and no voxels (no pairs at all: no layout) give the centre's x^T g alone."""
    y, x = torch.meshgrid(torch.arange(9), torch.arange(11), indexing="ij")
    sheet = torch.stack((torch.zeros_like(y), torch.full_like(y, 3), y, x), -1).reshape(-1, 4).int()
    g = torch.Generator().manual_seed(5)
    for coords in (sheet, sheet[:1], sheet[:0]):
        rulebook = sc.build_kernel_map(coords, SHAPE).rulebook
        feats = torch.randn(coords.shape[0], 3, generator=g, dtype=torch.float64)
        flat = torch.randn(27, 3, 2, generator=g, dtype=torch.float64)
        grad = torch.randn(coords.shape[0], 2, generator=g, dtype=torch.float64)
        want_x, want_w = reference.backward(grad, feats, flat, rulebook, True, True)
        got_x, got_w = _gathered_grads(feats, flat, rulebook, grad)
        torch.testing.assert_close(got_w, want_w, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(got_x, want_x, rtol=1e-12, atol=1e-12)
        moving = [o for o, (dz, _, _) in enumerate(reference.kernel_offsets((3, 3, 3), (1, 1, 1))) if dz]
        assert not got_w[moving].any()
        torch.testing.assert_close(got_w[13], feats.T @ grad, rtol=1e-12, atol=1e-12)


# spconv (optional, CPU build) ---------------------------------------------------------------------------------


def test_matches_spconv_cpu_build():
    spconv = pytest.importorskip("spconv.pytorch")
    shape = (16, 40, 40)
    coords = random_coords(6000, 2, shape, seed=13).contiguous()  # spconv ignores strides: keep it contiguous
    g = torch.Generator().manual_seed(13)
    c_in, c_out = 16, 32
    x = torch.randn(coords.shape[0], c_in, generator=g)
    layer = spconv.SubMConv3d(c_in, c_out, 3, bias=True, indice_key="subm")
    ours = SubMConv3d(c_in, c_out, 3, bias=True, indice_key="subm")
    ours.load_spconv_weights(layer.weight.detach(), layer.bias.detach())
    voxels = SparseVoxels(x, coords, shape, 2)
    oracle = dense_conv(x.double(), coords, ours.weight.detach().double(), ours.bias.detach().double(), shape)

    def differing(out):
        return ((out.double() - oracle).abs().amax(1) > 1e-4).float().mean().item()

    def run_spconv():
        with torch.no_grad():
            return layer(spconv.SparseConvTensor(x, coords, list(shape), 2)).features

    threads = torch.get_num_threads()
    multi = differing(run_spconv())
    torch.set_num_threads(1)
    try:
        single = differing(run_spconv())
    finally:
        torch.set_num_threads(threads)
    print(f"\nspconv CPU SubMConv3d: {multi:.2%} of voxels differ from dense conv3d with {threads} threads, "
          f"{single:.2%} with 1")
    assert single == 0.0  # our weight conversion and the oracle agree with spconv where spconv is race-free
    for backend in ("warp", "taichi", "reference"):
        with use_backend(backend), torch.no_grad():
            got = ours(voxels).features
        assert differing(got) == 0.0, backend
        torch.testing.assert_close(got.double(), oracle, rtol=1e-5, atol=1e-5)


# Edge cases -------------------------------------------------------------------------------------------------


def test_single_voxel_and_empty(backend):
    coords = torch.tensor([[0, 3, 4, 5]], dtype=torch.int32)
    _, x, w, b = make_case(0, seed=1)
    x = torch.randn(1, 4, dtype=torch.float64)
    out = conv(x, coords, w, b, backend)
    torch.testing.assert_close(out, x @ w[1, 1, 1] + b)
    empty = torch.zeros(0, 4, dtype=torch.int32)
    xx = torch.zeros(0, 4, dtype=torch.float64, requires_grad=True)
    ww = w.clone().requires_grad_()
    out = conv(xx, empty, ww, b, backend)
    assert out.shape == (0, 5)
    out.sum().backward()
    assert ww.grad.abs().sum() == 0 and xx.grad.shape == (0, 4)


def test_voxels_on_every_grid_face(backend):
    shape = (4, 5, 6)
    grid = torch.ones(*shape, dtype=torch.bool)
    grid[1:-1, 1:-1, 1:-1] = False  # the boundary shell: every face, edge and corner
    zyx = grid.nonzero().int()
    coords = torch.cat([torch.zeros(zyx.shape[0], 1, dtype=torch.int32), zyx], 1).contiguous()
    g = torch.Generator().manual_seed(2)
    x = torch.randn(coords.shape[0], 3, generator=g, dtype=torch.float64)
    w = torch.randn(3, 3, 3, 3, 2, generator=g, dtype=torch.float64)
    got = conv(x, coords, w, None, backend, shape=shape)
    torch.testing.assert_close(got, dense_conv(x, coords, w, None, shape), rtol=1e-12, atol=1e-12)


def test_samples_with_identical_coords_do_not_mix(backend):
    one = random_coords(300, 1, SHAPE, seed=4)
    coords = torch.cat([one, one + torch.tensor([1, 0, 0, 0], dtype=torch.int32),
                        one + torch.tensor([2, 0, 0, 0], dtype=torch.int32)])
    _, _, w, b = make_case(0, seed=4)
    x = torch.randn(coords.shape[0], 4, dtype=torch.float64)
    got = conv(x, coords, w, b, backend)
    n = one.shape[0]
    for s in range(3):
        alone = conv(x[s * n:(s + 1) * n], one, w, b, "reference")
        torch.testing.assert_close(got[s * n:(s + 1) * n], alone, rtol=1e-12, atol=1e-12)
    kmap = sc.build_kernel_map(coords, SHAPE, backend=backend)
    nb = kmap.rulebook.neighbors.long()
    valid = nb >= 0
    sample = coords[:, 0].long()
    assert torch.equal(sample[nb[valid]], sample.expand_as(nb)[valid])


def test_rulebook_order_and_symmetry(backend):
    coords = random_coords(800, 2, SHAPE, seed=9)
    kmap = sc.build_kernel_map(coords, SHAPE, backend=backend)
    rb = kmap.rulebook
    k = kmap.num_offsets
    assert rb.starts[k // 2] == rb.starts[k // 2 + 1]  # the centre is implicit
    assert torch.equal(rb.neighbors[k // 2].long(), torch.arange(coords.shape[0]))
    for o in range(k):
        ins, outs = (t[rb.starts[o]:rb.starts[o + 1]].long() for t in (rb.in_index, rb.out_index))
        assert torch.all(outs[1:] > outs[:-1])  # sorted by output, each output once
        mirror = k - 1 - o
        if o != k // 2:
            assert torch.equal(rb.neighbors[mirror].long()[ins], outs)  # the mirror offset holds the swapped pair
        delta = coords[ins, 1:] - coords[outs, 1:]
        assert torch.equal(delta, torch.tensor(reference.kernel_offsets((3, 3, 3), (1, 1, 1))[o]).expand_as(delta))


def test_duplicate_coords_raise(backend, device):
    coords = torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2], [0, 1, 1, 1]], dtype=torch.int32, device=device)
    with pytest.raises(ValueError, match="coords"):
        sc.build_kernel_map(coords, SHAPE, backend=backend)


@pytest.mark.parametrize("fold", [False, True])
def test_warp_duplicate_count_in_the_lookup(fold):
    """The Warp table counts duplicated coords in its lookup launch (CUDA's default, forced here on the CPU) as
    the separate count does: the same table and count, with duplicates and without."""
    from unilion.kernels.subm_conv import warp as warp_backend

    unique = random_coords(400, 2, SHAPE, seed=17)
    repeated = torch.cat((unique, unique[:7], unique[3:5]))
    for coords, want in ((unique, 0), (repeated, 9)):
        table, count = warp_backend.neighbors(coords, SHAPE, (3, 3, 3), (1, 1, 1), fold_duplicates=fold)
        assert count.dtype == torch.int64 and int(count) == want
        if want == 0:
            assert torch.equal(table, reference.neighbors(coords, SHAPE, (3, 3, 3), (1, 1, 1))[0])


@pytest.mark.parametrize("call, error, match", [
    (lambda c, x, w, m: sc.build_kernel_map(c, SHAPE, 2), ValueError, "kernel_size"),
    (lambda c, x, w, m: sc.build_kernel_map(c, SHAPE, (3, 4, 3)), ValueError, "kernel_size"),
    (lambda c, x, w, m: sc.build_kernel_map(c, SHAPE, 3, 0), ValueError, "dilation"),
    (lambda c, x, w, m: sc.build_kernel_map(c.long(), SHAPE), TypeError, "coords"),
    (lambda c, x, w, m: sc.build_kernel_map(c[:, :3], SHAPE), ValueError, "coords"),
    (lambda c, x, w, m: sc.build_kernel_map(c + 20, SHAPE), ValueError, "coords"),
    (lambda c, x, w, m: sc.build_kernel_map(c, (7, 9)), ValueError, "spatial_shape"),
    (lambda c, x, w, m: sc.subm_conv3d(x[:-1], m, w), ValueError, "features"),
    (lambda c, x, w, m: sc.subm_conv3d(x[0], m, w), ValueError, "features"),
    (lambda c, x, w, m: sc.subm_conv3d(x.long(), m, w), TypeError, "features"),
    (lambda c, x, w, m: sc.subm_conv3d(x, "map", w), TypeError, "kernel_map"),
    (lambda c, x, w, m: sc.subm_conv3d(x, m, w.float()), TypeError, "weight"),
    (lambda c, x, w, m: sc.subm_conv3d(x, m, w[:, :, :, :2]), ValueError, "weight"),
    (lambda c, x, w, m: sc.subm_conv3d(x, m, w[:2]), ValueError, "weight"),
    (lambda c, x, w, m: sc.subm_conv3d(x, m, w[0]), ValueError, "weight"),
    (lambda c, x, w, m: sc.subm_conv3d(x, m, w, torch.zeros(3, dtype=torch.float64)), ValueError, "bias"),
    (lambda c, x, w, m: sc.subm_conv3d(x, m, w, torch.zeros(5)), TypeError, "bias"),
    (lambda c, x, w, m: sc.kernel_map(x, 3), TypeError, "voxels"),
    (lambda c, x, w, m: SubMConv3d(4, 5, 3, stride=2), ValueError, "stride"),
    (lambda c, x, w, m: SubMConv3d(4, 5, 4), ValueError, "kernel_size"),
    (lambda c, x, w, m: SubMConv3d(0, 5, 3), ValueError, "in_channels"),
])
def test_bad_arguments(call, error, match):
    coords, x, w, _ = make_case(50, seed=8)
    kmap = sc.build_kernel_map(coords, SHAPE, backend="reference")
    with pytest.raises(error, match=match):
        call(coords, x, w, kmap)


# Kernel-map sharing ------------------------------------------------------------------------------------------


def test_kernel_map_is_built_once_per_indice_key():
    coords, x, _, _ = make_case(300, seed=10, dtype=torch.float32)
    voxels = SparseVoxels(x, coords, SHAPE, 2)
    layers = [SubMConv3d(4, 4, 3, indice_key="subm1") for _ in range(3)]
    before = sc.kernel_map_builds()
    out = voxels
    for layer in layers:
        out = layer(out)  # the features change, the coords tensor is the same
    assert sc.kernel_map_builds() == before + 1
    SubMConv3d(4, 4, 3, indice_key="subm2")(voxels)
    SubMConv3d(4, 4, (3, 1, 3), indice_key="subm1")(voxels)
    assert sc.kernel_map_builds() == before + 3
    SubMConv3d(4, 4, 3)(voxels)
    SubMConv3d(4, 4, 3)(voxels)  # no indice_key: no sharing, as spconv
    assert sc.kernel_map_builds() == before + 5
    assert sc.kernel_map(voxels, 3, indice_key="subm1") is sc.kernel_map(out, 3, indice_key="subm1")
    other = SparseVoxels(x, coords.clone(), SHAPE, 2)  # equal values, another tensor: its own map
    SubMConv3d(4, 4, 3, indice_key="subm1")(other)
    assert sc.kernel_map_builds() == before + 6
    coords.add_(0)  # an in-place change invalidates the cached maps
    SubMConv3d(4, 4, 3, indice_key="subm1")(voxels)
    assert sc.kernel_map_builds() == before + 7


# Modules ------------------------------------------------------------------------------------------------------


def test_subm_conv_module_forward_backward(backend):
    coords, x, _, _ = make_case(400, seed=12, dtype=torch.float32)
    voxels = SparseVoxels(x.requires_grad_(), coords, SHAPE, 2)
    layer = SubMConv3d(4, 6, 3, bias=True, indice_key="m")
    assert layer.weight.shape == (3, 3, 3, 4, 6)
    bound = 1 / math.sqrt(4 * 27)
    assert layer.weight.abs().max() <= bound and layer.bias.abs().max() <= bound
    with use_backend(backend):
        out = layer(voxels)
    assert out.coords is voxels.coords and out.features.shape == (x.shape[0], 6)
    want = dense_conv(x.detach().double(), coords, layer.weight.detach().double(), layer.bias.detach().double())
    torch.testing.assert_close(out.features.detach().double(), want, rtol=1e-5, atol=1e-5)
    out.features.square().sum().backward()
    assert x.grad is not None and layer.weight.grad.abs().sum() > 0 and layer.bias.grad.abs().sum() > 0


def test_spatial_feature_descriptor(backend):
    coords, x, _, _ = make_case(400, seed=14, c_in=8, dtype=torch.float32)
    voxels = SparseVoxels(x.requires_grad_(), coords, SHAPE, 2)
    sfd = SpatialFeatureDescriptor(8)
    assert sfd.conv.bias is None
    with use_backend(backend):
        out = sfd(voxels)
    conv_out = dense_conv(x.detach().double(), coords, sfd.conv.weight.detach().double(), None).float()
    want = torch.nn.functional.gelu(sfd.norm(conv_out))
    torch.testing.assert_close(out.features, want, rtol=1e-4, atol=1e-4)
    out.features.sum().backward()
    for p in sfd.parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    assert x.grad.abs().sum() > 0


def test_weight_conversions_round_trip():
    w = torch.randn(3, 1, 5, 4, 6)
    assert torch.equal(sc.weight_from_spconv(sc.weight_to_spconv(w)), w)
    conv3d = torch.randn(6, 4, 3, 1, 5)
    assert torch.equal(sc.weight_from_conv3d(conv3d), conv3d.permute(2, 3, 4, 1, 0))
