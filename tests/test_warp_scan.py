"""``warp_common.exclusive_scan``: torch's cumsum (CUDA, short CPU arrays) and Warp's scan (long CPU arrays) agree."""

import pytest
import torch

from unilion.kernels import warp_common as wc


@pytest.mark.parametrize("n", [0, 1, 2, 1000, 70_001])
@pytest.mark.parametrize("warp_from", [0, None])  # 0: Warp's scan for every CPU length; None: the default split
def test_exclusive_scan(device, n, warp_from, monkeypatch):
    if warp_from is not None:
        monkeypatch.setattr(wc, "WARP_SCAN_MIN_CPU", warp_from)
    values = torch.randint(0, 40, (n,), dtype=torch.int32, generator=torch.Generator().manual_seed(n)).to(device)
    out, total = wc.exclusive_scan(values)
    want = torch.cumsum(values.long(), 0) - values.long()
    assert out.dtype == torch.int32 and out.shape == (n,) and out.device == values.device
    assert torch.equal(out.long(), want)
    assert total == int(values.long().sum())
    assert wc.exclusive_scan(values, total=False)[1] is None


def test_exclusive_scan_long_cpu_array_takes_warp():
    """At the default split a long CPU array runs Warp's scan, and gets the same answer."""
    n = wc.WARP_SCAN_MIN_CPU + 3
    values = torch.randint(0, 5, (n,), dtype=torch.int32, generator=torch.Generator().manual_seed(0))
    out, total = wc.exclusive_scan(values)
    assert torch.equal(out.long(), torch.cumsum(values.long(), 0) - values.long())
    assert total == int(values.long().sum())
