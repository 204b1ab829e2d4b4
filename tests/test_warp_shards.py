"""``warp_common.launch_sharded``: per-item kernels cut into concurrent CPU launches (one per torch thread)."""

from typing import Any

import pytest
import torch

from unilion.kernels import warp_common as wc

wp = wc.wp


@wp.kernel
def _doubled(first: int, src: wp.array(dtype=Any), out: wp.array(dtype=Any)):
    i = wp.tid() + first
    out[i] = src[i] + src[i]


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_generic_kernel_first_launched_in_shards(two_threads):
    """A generic (``Any``) kernel whose overload is first needed by a sharded launch, after its module was loaded
    with another overload: the overload is resolved before the threads start (each thread adding it to the loaded
    module raced: a KeyError in Warp's launch in 3 of 4 runs of this test without the fix)."""
    small = torch.arange(8, dtype=torch.float32)
    wc.launch(_doubled, small.shape[0], [0, wc.arr(small), wc.arr(small)], small)  # loads the module
    assert torch.equal(small, torch.arange(8, dtype=torch.float32) * 2)
    for dtype in (torch.float64, torch.int64, torch.int32):  # overloads the loaded module does not have yet
        for width in (1, 2, 4, 8):  # a race: several new overloads make it likely to show
            src = torch.arange(10_000 * width, dtype=dtype).view(-1, width)
            out = torch.full_like(src, -1)
            vector = None if width == 1 else wp.types.vector(length=width, dtype=wp.dtype_from_torch(dtype))
            flat = (lambda t: t.view(-1)) if width == 1 else (lambda t: t)
            wc.launch_sharded(_doubled, src.shape[0], 1, [wc.arr(flat(src), vector), wc.arr(flat(out), vector)],
                              src, grain=1000)
            assert torch.equal(out, src * 2), (dtype, width)


def test_shards_cover_every_item_once(two_threads):
    """Bounds split [0, items) without gaps or overlaps, for counts that do not divide evenly; zero items launch
    nothing."""
    for items in (0, 1, 999, 2001, 4097):
        src = torch.arange(items, dtype=torch.float32)
        out = torch.full_like(src, -1.0)
        wc.launch_sharded(_doubled, items, 1, [wc.arr(src), wc.arr(out)], src, grain=1000)
        assert torch.equal(out, src * 2)
