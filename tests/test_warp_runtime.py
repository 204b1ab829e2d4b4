"""Warp launch arguments: ``wp.array`` views and the cheaper array descriptors (``warp_runtime.kernel_array``)."""

import gc
import weakref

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
