from types import SimpleNamespace

import pytest
import torch

from unilion.autograd import SparseVoxels


def make(n=5, c=3, batch_size=2, shape=(4, 5, 6)):
    coords = torch.stack([torch.arange(n) % batch_size, torch.arange(n) % shape[0], torch.arange(n) % shape[1],
                          torch.arange(n) % shape[2]], 1).int()
    return SparseVoxels(torch.randn(n, c), coords, shape, batch_size)


def test_fields_and_properties():
    v = make()
    assert v.num_voxels == 5 and v.num_channels == 3 and v.device.type == "cpu"
    assert torch.equal(v.keys(), ((v.coords[:, 0].long() * 4 + v.coords[:, 1]) * 5 + v.coords[:, 2]) * 6
                       + v.coords[:, 3])


def test_empty_is_valid():
    v = SparseVoxels(torch.zeros(0, 8), torch.zeros(0, 4, dtype=torch.int32), (2, 2, 2), 3)
    assert v.num_voxels == 0


def test_replace_and_to():
    v = make()
    f = torch.ones(5, 7)
    w = v.replace(features=f)
    assert w.features is f and w.coords is v.coords and w.spatial_shape == v.spatial_shape
    assert v.to("cpu").coords.data_ptr() == v.coords.data_ptr()
    with pytest.raises(ValueError, match="unknown field"):
        v.replace(colour=1)
    with pytest.raises(ValueError, match="features"):
        v.replace(features=torch.ones(4, 7))


def test_spconv_round_trip_without_spconv():
    v = make()
    features, indices, shape, batch_size = v.to_spconv_fields()
    fake = SimpleNamespace(features=features, indices=indices, spatial_shape=shape, batch_size=batch_size)
    back = SparseVoxels.from_spconv(fake)
    assert torch.equal(back.coords, v.coords) and back.spatial_shape == v.spatial_shape
    back2 = SparseVoxels.from_spconv_fields(features, indices.long(), shape, batch_size)
    assert back2.coords.dtype == torch.int32


@pytest.mark.parametrize("change, error, match", [
    (dict(coords=torch.zeros(5, 4)), TypeError, "coords"),
    (dict(coords=torch.zeros(5, 3, dtype=torch.int32)), ValueError, "coords"),
    (dict(features=torch.zeros(5, 3, dtype=torch.int64)), TypeError, "features"),
    (dict(features=torch.zeros(5)), ValueError, "features"),
    (dict(spatial_shape=(4, 5)), ValueError, "spatial_shape"),
    (dict(spatial_shape=(4, 0, 6)), ValueError, "spatial_shape"),
    (dict(batch_size=0), ValueError, "batch_size"),
    (dict(batch_size=1), ValueError, "coords"),  # batch index 1 out of range
    (dict(spatial_shape=(1, 5, 6)), ValueError, "coords"),
])
def test_validation(change, error, match):
    v = make()
    fields = dict(features=v.features, coords=v.coords, spatial_shape=v.spatial_shape, batch_size=v.batch_size)
    fields.update(change)
    with pytest.raises(error, match=match):
        SparseVoxels(**fields)


def test_negative_coord_rejected():
    v = make()
    coords = v.coords.clone()
    coords[0, 3] = -1
    with pytest.raises(ValueError, match="coords"):
        SparseVoxels(v.features, coords, v.spatial_shape, v.batch_size)
