"""The unique-keys primitive of each backend (and both tables of the Warp one) against the reference."""

import pytest
import torch

from unilion.kernels import kernel
from unilion.kernels.hash_unique import reference


def cases():
    g = torch.Generator().manual_seed(5)
    yield torch.zeros(0, dtype=torch.int64)
    yield torch.tensor([7])
    yield torch.tensor([-1, -1])
    yield torch.tensor([31, 32, 0, 63, 64, 2**20 - 1, 31])  # word boundaries of the bit table
    yield torch.randint(-1, 50, (1000,), generator=g)
    yield torch.randint(0, 2**40, (3000,), generator=g)  # sparse range: hashed path
    yield torch.randint(-5, 8_000_000, (50000,), generator=g)


@pytest.mark.parametrize("case", list(range(7)))
def test_unique_matches_reference(backend, device, case):
    keys = list(cases())[case].to(device)
    want = reference.unique_keys(keys.cpu())
    got = kernel("hash_unique", "unique_keys", backend)(keys)
    for g, w in zip(got, want):
        assert torch.equal(g.cpu(), w)


DENSE_CASES = [(dense, case) for dense in (True, False) for case in range(7) if not (dense and case == 5)]


@pytest.mark.parametrize("dense, case", DENSE_CASES)  # no bit table over the 2^40 keys of case 5
def test_warp_tables_agree(device, dense, case):
    from unilion.kernels.hash_unique import warp

    keys = list(cases())[case].to(device)
    got = warp.unique_keys(keys, dense=dense)
    for g, w in zip(got, reference.unique_keys(keys.cpu())):
        assert torch.equal(g.cpu(), w)


@pytest.mark.parametrize("dense, case", DENSE_CASES)
def test_warp_unique_coords_decode_the_unique_keys(device, dense, case):
    """``unique_coords`` (the dense table writes the coords as it emits the keys) gives the reference's inverse
    and counts and its unique keys decoded on the grid."""
    from unilion.kernels.hash_unique import warp
    from unilion.kernels.keys import decode_keys

    keys = list(cases())[case].to(device)
    shape = (4, 9, 11)  # (Z, Y, X): the keys span many batch indices
    want_unique, want_inverse, want_counts = reference.unique_keys(keys.cpu())
    max_key = max(int(keys.max()), 0) if keys.numel() else 0
    coords, inverse, counts = warp.unique_coords(keys, max_key, warp.wc.wp.vec3l(shape[2], shape[1], shape[0]),
                                                 dense=dense)
    assert coords.dtype == torch.int32 and coords.shape == (want_unique.shape[0], 4)
    assert torch.equal(coords.cpu(), decode_keys(want_unique, shape))
    assert torch.equal(inverse.cpu(), want_inverse) and torch.equal(counts.cpu(), want_counts)
