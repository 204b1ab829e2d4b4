"""Warp launch arguments: ``wp.array`` views and the cheaper array descriptors (``warp_runtime.kernel_array``)."""

import gc
import weakref

import pytest
import torch

from unilion.kernels import warp_common as wc
from unilion.kernels import warp_runtime


def test_kernel_array_holds_its_tensor():
    """A descriptor of a temporary keeps the temporary's memory alive until the descriptor goes."""
    descriptor = warp_runtime.kernel_array(torch.arange(6, dtype=torch.int64) * 3)
    held = weakref.ref(descriptor._tensor)
    gc.collect()
    assert held() is not None
    del descriptor
    gc.collect()
    assert held() is None


def test_descriptor_and_array_launches_agree(device):
    """The same kernel writes the same output through descriptors as through ``wp.array`` views, including a
    strided (non-contiguous) output and temporaries wrapped inline."""
    shape_xyz = wc.wp.vec3l(7, 5, 3)
    keys = torch.randperm(2 * 7 * 5 * 3, generator=torch.Generator().manual_seed(0)).to(device)
    through_arrays = torch.full((keys.shape[0], 4), -1, dtype=torch.int32, device=device)
    wc.launch(wc.decode_keys, keys.shape[0], [wc.arr(keys), shape_xyz, wc.arr(through_arrays)], keys)
    padded = torch.full((keys.shape[0], 6), -1, dtype=torch.int32, device=device)
    wc.launch(wc.decode_keys, keys.shape[0], [wc.karg(keys.clone()), shape_xyz, wc.karg(padded[:, 1:5])], keys)
    assert torch.equal(padded[:, 1:5], through_arrays)
    assert (padded[:, 0] == -1).all() and (padded[:, 5] == -1).all()
    b, z, y, x = through_arrays.long().unbind(1)
    assert torch.equal(((b * 3 + z) * 5 + y) * 7 + x, keys)


@pytest.mark.parametrize("case", ["float32", "vec4", "mat33", "int64", "strided", "vec16", "bfloat16", "vec8h",
                                  "vec4i_of_int32", "empty", "empty_vec4", "one_vec4", "uint32_of_int32"])
def test_kernel_array_is_from_torchs_descriptor(case):
    """``kernel_array`` builds the descriptor ``from_torch(return_ctype=True)`` would: pointer, shape, strides."""
    wp = warp_runtime.warp()
    tensor, dtype = {
        "float32": (torch.zeros(3, 4), None), "vec4": (torch.zeros(3, 4, 4), wp.vec4),
        "mat33": (torch.zeros(5, 2, 3, 3), wp.mat33), "int64": (torch.zeros(6, dtype=torch.int64), None),
        "strided": (torch.zeros(4, 8, dtype=torch.int32)[:, 1:5], None),
        "vec16": (torch.zeros(2, 3, 16), wp.types.vector(16, wp.float32)),
        "bfloat16": (torch.zeros(4, dtype=torch.bfloat16), None),
        "vec8h": (torch.zeros(4, 8, dtype=torch.float16), wp.types.vector(8, wp.float16)),
        "vec4i_of_int32": (torch.zeros(4, 4, dtype=torch.int32), wp.types.vector(4, wp.int32)),
        "empty": (torch.zeros(0, 4), None), "empty_vec4": (torch.zeros(0, 4), wp.vec4),
        "one_vec4": (torch.zeros(4), wp.vec4), "uint32_of_int32": (torch.zeros(5, dtype=torch.int32), wp.uint32),
    }[case]
    arg = warp_runtime.kernel_array(tensor, dtype)
    want = wp.from_torch(tensor, dtype=dtype, requires_grad=False, return_ctype=True)
    got = warp_runtime.as_ctype(arg)
    assert (got.data, got.grad, got.ndim) == (want.data, want.grad, want.ndim)
    assert list(got.shape)[:got.ndim] == list(want.shape)[:want.ndim]
    assert list(got.strides)[:got.ndim] == list(want.strides)[:want.ndim]
    field_by_field = warp_runtime._descriptor_ctype(tensor, tuple(got.shape)[:got.ndim], tuple(got.strides)[:got.ndim],
                                                    None)
    assert bytes(got) == bytes(field_by_field)  # the packed bytes: every field, unused slots and flags included


def test_kernel_array_rejects_bad_views():
    wp = warp_runtime.warp()
    with pytest.raises(ValueError, match="contiguous"):
        warp_runtime.kernel_array(torch.zeros(3, 5), wp.vec4)
    with pytest.raises(ValueError, match="contiguous"):
        warp_runtime.kernel_array(torch.zeros(4, 2).T, wp.vec2)
    with pytest.raises(TypeError, match="cannot be viewed"):
        warp_runtime.kernel_array(torch.zeros(3, dtype=torch.float64), wp.float32)
    with pytest.raises(ValueError, match="at most 4"):
        warp_runtime.kernel_array(torch.zeros(1, 1, 1, 1, 2))


@pytest.mark.parametrize("case", ["words_of_float16", "vec4_of_float32", "vec8h", "empty"])
def test_reinterpreted_array_is_the_views_descriptor(case):
    """``reinterpreted_array`` gives the descriptor of the torch view it stands for (pointer, shape, strides)."""
    wp = warp_runtime.warp()
    words = wp.types.vector(4, wp.int32)
    tensor, shape, dtype, view = {
        "words_of_float16": (torch.zeros(5, 16, dtype=torch.float16), (5, 2), words,
                             lambda t: t.view(torch.int32).view(5, 2, 4)),
        "vec4_of_float32": (torch.zeros(3, 8), (3, 2), wp.vec4, lambda t: t.view(3, 2, 4)),
        "vec8h": (torch.zeros(2, 16, dtype=torch.float16), (2, 2), wp.types.vector(8, wp.float16),
                  lambda t: t.view(2, 2, 8)),
        "empty": (torch.zeros(0, 8), (0, 2), wp.vec4, lambda t: t.view(0, 2, 4)),
    }[case]
    got = warp_runtime.reinterpreted_array(tensor, shape, dtype)
    assert_descriptor_bytes(got, warp_runtime.kernel_array(view(tensor), dtype))


@pytest.mark.parametrize("case", ["scalars", "vec16_rows", "vec8_shares", "float64", "n1_odd_stride", "empty"])
def test_flat_array_is_the_flat_views_descriptor(case):
    """``flat_array`` gives the descriptor of ``kernel_array`` over the flat (or row-flat) view it stands for."""
    wp = warp_runtime.warp()
    vec16, vec8 = (wp.types.vector(k, wp.float32) for k in (16, 8))
    tensor, dtype, width = {
        "scalars": (torch.zeros(2, 3, 5), None, 0),
        "vec16_rows": (torch.zeros(2, 3, 4, 16), vec16, 16),
        "vec8_shares": (torch.zeros(2, 3, 16), vec8, 8),
        "float64": (torch.zeros(7, dtype=torch.float64), None, 0),
        "n1_odd_stride": (torch.zeros(4, 1).as_strided((4, 1), (1, 3)), wp.types.vector(1, wp.float32), 1),
        "empty": (torch.zeros(0, 16), vec16, 16),
    }[case]
    arg = warp_runtime.flat_array(tensor, dtype)
    flat = tensor.reshape(-1) if not width else tensor.reshape(-1, width).as_strided((tensor.numel() // width, width),
                                                                                     (width, 1))
    want = warp_runtime.kernel_array(flat, dtype)
    assert_descriptor_bytes(arg, want)


def assert_descriptor_bytes(arg: object, want: object) -> None:
    """A launch array (``PackedArray``) as a descriptor, and as the bytes a replay copies into its own descriptor,
    equals ``want`` in every byte (the unused shape / stride slots and the flags included), with the same (dtype,
    rank) for overload resolution."""
    want = warp_runtime.as_ctype(want)
    got = warp_runtime.as_ctype(arg)
    assert (got.data, got.ndim, got._wp_type, arg._wp_type) == (want.data, want.ndim, want._wp_type, want._wp_type)
    assert bytes(got) == bytes(want)
    slot = warp_runtime._descriptor_type()(7, 7, 1, (9,), [9])  # stale values: every byte must be written
    memoryview(slot).cast("B")[:] = arg[1]
    assert bytes(slot) == bytes(want)


def test_flat_array_rejects_strided_tensors():
    with pytest.raises(ValueError, match="contiguous"):
        warp_runtime.flat_array(torch.zeros(8, 3).T)


@pytest.mark.parametrize("case", ["contiguous", "time_major", "slice", "float64", "empty", "one"])
def test_span_array_is_the_spanning_views_descriptor(case):
    """``span_array`` gives the descriptor of the flat ``as_strided`` view over the storage a tensor spans."""
    base = torch.arange(2 * 5 * 7, dtype=torch.float32).reshape(2, 5, 7)
    tensor = {
        "contiguous": base,
        "time_major": base.transpose(1, 2).contiguous().transpose(1, 2),
        "slice": base[1:, 1:4, ::2],
        "float64": base.double()[:, :, 2:],
        "empty": base[:, :0],
        "one": base[1, 2, 3:4],
    }[case]
    span = 1 + sum((n - 1) * s for n, s in zip(tensor.shape, tensor.stride())) if tensor.numel() else 0
    want = warp_runtime.kernel_array(torch.as_strided(tensor, (span,), (1,), tensor.storage_offset()))
    assert_descriptor_bytes(warp_runtime.span_array(tensor), want)


def test_launch_arrays_are_packed_on_this_warp():
    """The packed layout matches this Warp's ``array_t`` (else every launch array is built field by field)."""
    warp_runtime.warp()
    assert warp_runtime._packs_arrays()
    assert type(warp_runtime.kernel_array(torch.zeros(2, 3))) is warp_runtime.PackedArray


def test_one_dimensional_descriptor_rejects_what_int32_cannot_hold():
    with pytest.raises(ValueError, match="int32"):
        warp_runtime._flat_descriptor(torch.zeros(1), 2 ** 31, 4, None)
    with pytest.raises(ValueError, match="int32"):
        warp_runtime._flat_descriptor(torch.zeros(1), 1, 2 ** 31, None)
    with pytest.raises(ValueError, match="int32"):  # n-d too (a ctypes int field would wrap silently)
        warp_runtime._descriptor(torch.zeros(1), (2, 3), [2 ** 31, 4], None)


def test_reinterpreted_array_rejects_other_bytes():
    wp = warp_runtime.warp()
    with pytest.raises(ValueError, match="not"):
        warp_runtime.reinterpreted_array(torch.zeros(3, 8), (3, 3), wp.vec4)
    with pytest.raises(ValueError, match="contiguous"):
        warp_runtime.reinterpreted_array(torch.zeros(8, 3).T, (3, 2), wp.vec4)


def test_generic_kernel_overload_from_descriptors(device):
    """``concrete`` picks a generic kernel's overload from descriptors as Warp does from ``wp.array``s (the same
    overload object), caches it, and tells dtypes apart; the launch through descriptors copies the right rows."""
    from unilion.kernels.subm_conv.warp import gather_rows

    src = torch.randn(6, 4, device=device)
    index = torch.tensor([5, 0, 3], device=device)
    out = torch.empty(3, 4, device=device)
    descriptors = [wc.karg(src), wc.karg(index), 1, wc.karg(out)]
    overload = warp_runtime.concrete(gather_rows, descriptors)
    assert not overload.is_generic
    assert warp_runtime.concrete(gather_rows, descriptors) is overload
    assert warp_runtime.concrete(gather_rows, [wc.arr(src), wc.arr(index), 1, wc.arr(out)]) is overload
    wide = [wc.karg(src.double()), wc.karg(index), 1, wc.karg(out.double())]
    assert warp_runtime.concrete(gather_rows, wide) is not overload
    wc.launch(gather_rows, (3, 1), descriptors, src)
    assert torch.equal(out, src[index])


def test_descriptor_of_the_wrong_type_is_rejected_before_launch():
    """With ``CHECK_DESCRIPTORS`` (on in the tests), a descriptor whose dtype or rank differs from the concrete
    kernel's declared argument raises TypeError naming the argument, and the output stays untouched."""
    shape_xyz = wc.wp.vec3l(7, 5, 3)
    keys = torch.arange(6, dtype=torch.int64)
    coords = torch.full((6, 4), -1, dtype=torch.int32)
    assert warp_runtime.CHECK_DESCRIPTORS
    with pytest.raises(TypeError, match="'keys'"):
        wc.launch(wc.decode_keys, 6, [wc.karg(keys.int()), shape_xyz, wc.karg(coords)], keys)
    with pytest.raises(TypeError, match="'coords'"):
        wc.launch(wc.decode_keys, 6, [wc.karg(keys), shape_xyz, wc.karg(coords.view(-1))], keys)
    assert bool((coords == -1).all())
    wc.launch(wc.decode_keys, 6, [wc.karg(keys), shape_xyz, wc.karg(coords)], keys)
    assert bool((coords[:, 3] == torch.arange(6)).all())


@pytest.fixture
def replay_off(monkeypatch):
    monkeypatch.setattr(warp_runtime, "REPLAY_LAUNCHES", False)


def _gather(src: torch.Tensor, index: torch.Tensor, lanes: int, as_arrays: bool = False) -> torch.Tensor:
    from unilion.kernels.subm_conv.warp import gather_rows

    out = torch.full((index.shape[0], src.shape[1]), -1.0, dtype=src.dtype, device=src.device)
    wrap = wc.arr if as_arrays else wc.karg
    wc.launch(gather_rows, (index.shape[0], lanes), [wrap(src), wrap(index), lanes, wrap(out)], src)
    return out


def test_replayed_launches_follow_every_argument(device):
    """A kernel launched again and again (its recorded launch replayed) sees each call's arrays, scalars and
    dimensions: new tensors, a scalar that changes and changes back, fewer and more rows, ``wp.array`` views."""
    assert warp_runtime.REPLAY_LAUNCHES
    gen = torch.Generator().manual_seed(1)
    for rows, lanes, as_arrays in [(5, 1, False), (5, 3, False), (17, 3, False), (2, 1, True), (40, 2, False),
                                   (1, 1, True), (9, 4, False)]:
        src = torch.randn(11, 6, generator=gen).to(device)
        index = torch.randint(0, 11, (rows,), generator=gen).to(device)
        assert torch.equal(_gather(src, index, lanes, as_arrays), src[index])
    shape_a, shape_b = wc.wp.vec3l(7, 5, 3), wc.wp.vec3l(3, 5, 7)
    keys = torch.arange(2 * 7 * 5 * 3, device=device)
    for shape_xyz in (shape_a, shape_b, shape_a):
        coords = torch.empty(keys.shape[0], 4, dtype=torch.int32, device=device)
        wc.launch(wc.decode_keys, keys.shape[0], [wc.karg(keys), shape_xyz, wc.karg(coords)], keys)
        b, z, y, x = coords.long().unbind(1)
        sx, sy, sz = (int(v) for v in shape_xyz)
        assert torch.equal(((b * sz + z) * sy + y) * sx + x, keys)


def test_replayed_and_direct_launches_agree(device, replay_off):
    src = torch.randn(9, 8, device=device)
    index = torch.tensor([8, 0, 4, 4], device=device)
    direct = _gather(src, index, 2)
    warp_runtime.REPLAY_LAUNCHES = True  # monkeypatch restores it
    assert torch.equal(_gather(src, index, 2), direct)


def test_replayed_launch_keeps_no_tensor_alive(device):
    """After a replayed launch, its recorded command holds no descriptor of the call's tensors."""
    src = torch.randn(7, 4, device=device)
    index = torch.tensor([1, 2], device=device)
    _gather(src, index, 1)  # recorded
    temporary = src.clone()
    held = weakref.ref(temporary)
    out = _gather(temporary, index, 1)
    assert torch.equal(out, src[index])
    del temporary
    gc.collect()
    assert held() is None


def test_replayed_launches_from_threads(device):
    """Concurrent launches of one kernel from several threads (as the CPU backends make them) each get their own
    recorded launch: no thread sees another's arguments."""
    import concurrent.futures

    gen = torch.Generator().manual_seed(2)
    cases = [(torch.randn(50, 16, generator=gen).to(device), torch.randint(0, 50, (300,), generator=gen).to(device))
             for _ in range(16)]
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda case: _gather(case[0], case[1], 2), cases))
    for (src, index), out in zip(cases, results):
        assert torch.equal(out, src[index])
