"""The implicit-GEMM Warp kernels of submanifold convolution (``kernels/subm_conv/warp_implicit.py``) against the
plain reference, on every device of the ``device`` fixture: the CPU (Warp's tile kernels run there with a scalar
GEMM, one thread a block) and, where present, CUDA (cuBLASDx GEMMs)."""

import functools
import math

import pytest
import torch

import unilion.autograd.subm_conv as sc
from unilion.kernels.subm_conv import reference
from unilion.kernels.subm_conv import warp_implicit as wi
from voxel_cases import random_coords

SHAPE = (7, 9, 11)


def lidar_like_coords(batch_size: int = 2, shape: tuple[int, int, int] = (6, 24, 40), keep: float = 0.6,
                      seed: int = 0) -> torch.Tensor:
    """int32 [N, 4] sorted by (b, z, y, x), as a voxelizer's unique keys: a gently sloping ground surface one or two
    voxels thick plus a wall along x, thinned to a random ``keep`` fraction. Sorted rows make row tiles spatially
    coherent, so many (row tile, offset) pairs have no neighbour at all (the skip path)."""
    g = torch.Generator().manual_seed(seed)
    z_size, y_size, x_size = shape
    y, x = torch.meshgrid(torch.arange(y_size), torch.arange(x_size), indexing="ij")
    sites = []
    for b in range(batch_size):
        ground = (1 + (x + 2 * y + 7 * b) // 23 % 2).flatten()  # steps of one voxel
        thick = torch.rand(ground.shape, generator=g) < 0.3
        surface = torch.stack((torch.full_like(ground, b), ground, y.flatten(), x.flatten()), 1)
        raised = surface[thick] + torch.tensor((0, 1, 0, 0))
        wz, wx = torch.meshgrid(torch.arange(2, z_size), torch.arange(x_size // 2), indexing="ij")
        wall = torch.stack((torch.full_like(wz, b), wz, torch.full_like(wz, 3 + b), wx), -1).reshape(-1, 4)
        sites += [surface, raised, wall]
    coords = torch.unique(torch.cat(sites), dim=0)  # sorted rows: (b, z, y, x) order
    coords = coords[torch.rand(coords.shape[0], generator=g) < keep]
    return coords.to(torch.int32)


def operands(n: int, c_in: int, c_out: int, seed: int = 0):
    """float32 features [n, C_in], weight [27, C_in, C_out], bias [C_out], grad_out [n, C_out]."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, c_in, generator=g)
    w = torch.randn(27, c_in, c_out, generator=g) / math.sqrt(27 * c_in)
    return x, w, torch.randn(c_out, generator=g), torch.randn(n, c_out, generator=g)


def on(device, *tensors):
    return tuple(None if t is None else t.to(device) for t in tensors)


def case(name: str) -> tuple[torch.Tensor, tuple[int, int, int]]:
    """(coords, spatial shape) of a named case."""
    if name == "empty":
        return torch.zeros((0, 4), dtype=torch.int32), SHAPE
    if name == "one":
        return torch.tensor([[0, 3, 4, 5]], dtype=torch.int32), SHAPE
    if name == "random":  # 3 samples; N (266) not a multiple of TILE_M
        return random_coords(300, 3, SHAPE, seed=4), SHAPE
    return lidar_like_coords(), (6, 24, 40)


def close(got: torch.Tensor, want: torch.Tensor, rel: float) -> None:
    scale = float(want.abs().max()) if want.numel() else 1.0
    torch.testing.assert_close(got.float().cpu(), want.float().cpu(), rtol=rel, atol=rel * scale)


@functools.cache
def rulebook_of(name: str, device: str = "cpu"):
    coords, shape = case(name)
    return sc.build_kernel_map(coords.to(device), shape).rulebook


@pytest.fixture
def lidar_map(device):
    return rulebook_of("lidar", str(device))


def test_lidar_case_exercises_the_skip_path(lidar_map):
    """The case the skip tests rely on: several row tiles, a partial last one, and both active and skipped
    (row tile, offset) pairs outside the centre (whose column is all active)."""
    n = lidar_map.neighbors.shape[1]
    assert n > 3 * wi.TILE_M and n % wi.TILE_M
    mask = wi.active_tiles(lidar_map.neighbors)
    centre = mask[:, 13]
    others = torch.cat((mask[:, :13], mask[:, 14:]), 1)
    assert bool((centre == 1).all()) and 0 < int(others.sum()) < others.numel()


@pytest.mark.parametrize("name", ["empty", "one", "random", "lidar"])
@pytest.mark.parametrize("tile_rows", [wi.TILE_M, 5])
def test_active_tiles_match_torch(device, name, tile_rows):
    table = rulebook_of(name, str(device)).neighbors
    k, n = table.shape
    tiles = -(-n // tile_rows)
    padded = torch.full((k, tiles * tile_rows), -1, dtype=torch.int32, device=device)
    padded[:, :n] = table
    want = (padded.view(k, tiles, tile_rows) >= 0).any(2).T.int()
    got = wi.active_tiles(table, tile_rows)
    assert got.dtype == torch.int32 and got.shape == (tiles, k) and torch.equal(got, want)


@pytest.mark.parametrize("name", ["empty", "one", "random", "lidar"])
# not multiples of any tile, C_in != C_out; (72, 136): two GEMM steps over C_in and two output-channel tiles, the
# last of each partial
@pytest.mark.parametrize("channels", [(20, 40), (16, 8), (72, 136)], ids=str)
@pytest.mark.parametrize("with_bias", [True, False])
def test_forward_float32_matches_reference(device, name, channels, with_bias):
    rulebook = rulebook_of(name, str(device))
    n = rulebook.neighbors.shape[1]
    x, w, b, _ = on(device, *operands(n, *channels))
    b = b if with_bias else None
    got = wi.implicit_forward(x, w, b, rulebook.neighbors)
    assert got.dtype == torch.float32 and got.shape == (n, channels[1])
    close(got, reference.forward(x, w, b, rulebook), 1e-5)


@pytest.mark.parametrize("dtype, rel", [(torch.float16, 1e-2), (torch.bfloat16, 3e-2)])
@pytest.mark.parametrize("with_bias", [True, False])
def test_forward_half_matches_float32(device, lidar_map, dtype, rel, with_bias):
    """Half inputs, float32 accumulation: within rel of the float32 result of the unrounded inputs, and closer to
    the float32 result of the rounded inputs (one rounding of the output)."""
    x, w, b, _ = on(device, *operands(lidar_map.neighbors.shape[1], 20, 40, seed=1))
    b = b if with_bias else None
    rounded = [None if t is None else t.to(dtype) for t in (x, w, b)]
    got = wi.implicit_forward(*rounded, lidar_map.neighbors)
    assert got.dtype == dtype
    close(got, reference.forward(x, w, b, lidar_map), rel)
    exact = reference.forward(*[None if t is None else t.float() for t in rounded], lidar_map)
    close(got, exact, {torch.float16: 2e-3, torch.bfloat16: 1e-2}[dtype])


def test_forward_honours_the_mask(device, lidar_map):
    """The mask only skips work: all ones gives the same result; clearing one active (row tile, offset) entry drops
    exactly that offset's contribution to that tile's rows."""
    x, w, b, _ = on(device, *operands(lidar_map.neighbors.shape[1], 16, 8, seed=2))
    table = lidar_map.neighbors
    mask = wi.active_tiles(table)
    want = wi.implicit_forward(x, w, b, table, wi.Schedule(table, mask, None))
    assert torch.equal(wi.implicit_forward(x, w, b, table, wi.Schedule(table, torch.ones_like(mask), None)), want)
    full_tiles = lidar_map.neighbors.shape[1] // wi.TILE_M
    t, o = next((t, o) for t, o in mask.nonzero().tolist() if o != 13 and t < full_tiles)
    cleared = mask.clone()
    cleared[t, o] = 0
    got = wi.implicit_forward(x, w, b, table, wi.Schedule(table, cleared, None))
    rows = torch.arange(t * wi.TILE_M, (t + 1) * wi.TILE_M, device=device)
    index = lidar_map.neighbors[o, rows]
    dropped = torch.zeros(rows.shape[0], w.shape[2], device=device)
    dropped[index >= 0] = x[index[index >= 0].long()] @ w[o]
    expected = want.clone()
    expected[rows] -= dropped
    assert float(dropped.abs().max()) > 0
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ["random", "lidar"])
def test_neighbors_are_mirror_symmetric(name):
    """The transposed problem's premise: neighbors[o, i] = j exactly when neighbors[K - 1 - o, j] = i."""
    table = rulebook_of(name).neighbors
    k, n = table.shape
    for o in range(k):
        rows = (table[o] >= 0).nonzero().squeeze(1)
        assert torch.equal(table[k - 1 - o, table[o, rows].long()].long(), rows)
        assert int((table[o] >= 0).sum()) == int((table[k - 1 - o] >= 0).sum())


def autograd_reference(grad_out, x, w, b, rulebook):
    """Gradients of ``reference.forward`` by autograd (float32)."""
    xx, ww = x.clone().requires_grad_(), w.clone().requires_grad_()
    reference.forward(xx, ww, b, rulebook).backward(grad_out)
    return xx.grad, ww.grad


@pytest.mark.parametrize("name", ["empty", "one", "random", "lidar"])
@pytest.mark.parametrize("need", [(True, True), (True, False), (False, True)], ids=str)
@pytest.mark.parametrize("channels", [(20, 40), (72, 136)], ids=str)
def test_backward_float32_matches_autograd(device, name, need, channels):
    rulebook = rulebook_of(name, str(device))
    x, w, b, g = on(device, *operands(rulebook.neighbors.shape[1], *channels, seed=3))
    want_x, want_w = autograd_reference(g, x, w, b, rulebook)
    got_x, got_w = wi.implicit_backward(g, x, w, rulebook.neighbors, *need)
    assert (got_x is None) != need[0] and (got_w is None) != need[1]
    if need[0]:
        assert got_x.dtype == torch.float32 and got_x.shape == x.shape
        close(got_x, want_x, 1e-5)
    if need[1]:
        assert got_w.dtype == torch.float32 and got_w.shape == w.shape
        close(got_w, want_w, 1e-5)


@pytest.mark.parametrize("dtype, rel", [(torch.float16, 1e-2), (torch.bfloat16, 3e-2)])
def test_backward_half_matches_float32(device, lidar_map, dtype, rel):
    x, w, b, g = on(device, *operands(lidar_map.neighbors.shape[1], 20, 40, seed=5))
    want_x, want_w = autograd_reference(g, x, w, b, lidar_map)
    got_x, got_w = wi.implicit_backward(g.to(dtype), x.to(dtype), w.to(dtype), lidar_map.neighbors, True, True)
    assert got_x.dtype == dtype and got_w.dtype == dtype
    close(got_x, want_x, rel)
    close(got_w, want_w, rel)


def test_supported_operands():
    x, w = torch.zeros(5, 4), torch.zeros(27, 4, 6)
    assert wi.implicit_supported(x, w)
    assert wi.implicit_supported(x.half(), w.half()) and wi.implicit_supported(x.bfloat16(), w.bfloat16())
    assert not wi.implicit_supported(x.double(), w.double())  # no float64 kernels
    assert not wi.implicit_supported(x.half(), w)  # mixed dtypes
    assert not wi.implicit_supported(torch.zeros(4, 5).T, w)  # not contiguous
    assert not wi.implicit_supported(x, torch.zeros(27, 6, 4).transpose(1, 2))


@pytest.mark.parametrize("chunks", [1, 3, 1000])  # 1000: more chunks than row tiles (clamped)
@pytest.mark.parametrize("channels", [(20, 40), (72, 8)], ids=str)  # 72: two input-channel tiles, the last partial
@pytest.mark.parametrize("copy_transpose", [False, True])
def test_weight_grad_chunks_match_autograd(device, lidar_map, monkeypatch, chunks, channels, copy_transpose):
    """The Warp weight gradient with its row tiles cut into chunks (float32 partials added by torch), multiplying
    the gathered tile's transposed view or a copy of it."""
    monkeypatch.setattr(wi, "WEIGHT_GRAD_COPY_TRANSPOSE", copy_transpose)
    x, w, b, g = on(device, *operands(lidar_map.neighbors.shape[1], *channels, seed=6))
    _, want = autograd_reference(g, x, w, b, lidar_map)
    got = wi.implicit_weight_grad(g, x, lidar_map.neighbors, chunks=chunks)
    assert got.dtype == torch.float32 and got.shape == w.shape
    close(got, want, 1e-5)


def test_weight_grad_rows_past_n_add_nothing(device, lidar_map):
    """The last row tile's rows past N read index 0 from the table; they must add nothing: with a non-finite row 0,
    exactly the offsets through which row 0 is a real neighbour get non-finite gradients (as in the reference)."""
    n = lidar_map.neighbors.shape[1]
    x, w, b, g = on(device, *operands(n, 16, 8, seed=7))
    x[0, 3] = float("inf")
    assert wi.active_tiles(lidar_map.neighbors)[-1].sum() > 1  # the partial last tile runs several offsets
    got = wi.implicit_weight_grad(g, x, lidar_map.neighbors, chunks=2)
    _, want = autograd_reference(g, x, w, b, lidar_map)
    reads_row_0 = (lidar_map.neighbors == 0).any(1)
    assert torch.equal(~torch.isfinite(got).all(2).all(1), reads_row_0)
    assert torch.equal(~torch.isfinite(want).all(2).all(1), reads_row_0)
    assert 0 < int(reads_row_0.sum()) < reads_row_0.numel()
    close(got[~reads_row_0], want[~reads_row_0], 1e-5)


# The Warp backend's dispatch ----------------------------------------------------------------------------------


def test_uses_implicit_conditions(monkeypatch, device):
    """Half dtypes on an implicit device type (CUDA; the CPU when the tests make it one) with the flag on and
    supported operands; nothing else."""
    from unilion.kernels.subm_conv import warp as warp_backend

    x, w = torch.zeros(5, 4, dtype=torch.float16, device=device), torch.zeros(27, 4, 6, dtype=torch.float16,
                                                                               device=device)
    monkeypatch.setattr(warp_backend, "IMPLICIT_HALF", True)
    assert warp_backend.IMPLICIT_DEVICES == {"cuda"}
    assert warp_backend.uses_implicit(x, w) == (device.type == "cuda")  # the CPU keeps its tiled driver
    monkeypatch.setattr(warp_backend, "IMPLICIT_DEVICES", {device.type})
    assert warp_backend.uses_implicit(x, w) and warp_backend.uses_implicit(x.bfloat16(), w.bfloat16())
    assert not warp_backend.uses_implicit(x.float(), w.float())  # float32 keeps the gathered driver
    assert not warp_backend.uses_implicit(x.double(), w.double())
    assert not warp_backend.uses_implicit(x.T.contiguous().T, w)  # not supported (not contiguous)
    monkeypatch.setattr(warp_backend, "IMPLICIT_HALF", False)
    assert not warp_backend.uses_implicit(x, w)


@pytest.mark.parametrize("flag, ordered", [(True, False), (True, True), (False, False)])
def test_warp_backend_dispatches_to_implicit(monkeypatch, device, flag, ordered):
    """On CUDA, and on the CPU made an implicit device, the warp backend's forward and backward run the implicit
    kernels for float16 (flag on) with the schedule built once per kernel map (rows ordered or not), and give the
    reference's results; with the flag off they never run."""
    from unilion.kernels.subm_conv import warp as warp_backend

    monkeypatch.setattr(warp_backend, "IMPLICIT_DEVICES", {"cuda", device.type})
    monkeypatch.setattr(warp_backend, "IMPLICIT_HALF", flag)
    monkeypatch.setattr(warp_backend, "IMPLICIT_ORDERED", ordered)
    calls = {"implicit_forward": 0, "implicit_backward": 0, "schedule": 0}
    for name in calls:
        def spy(*args, _name=name, _original=getattr(wi, name)):
            calls[_name] += 1
            return _original(*args)

        monkeypatch.setattr(wi, name, spy)
    coords, shape = case("lidar")
    kmap = sc.build_kernel_map(coords.to(device), shape, backend="warp")
    x, w, b, g = operands(coords.shape[0], 16, 8, seed=8)
    xh, wh, bh, gh = (t.half().to(device) for t in (x, w, b, g))
    for _ in range(2):
        xx, ww = xh.clone().requires_grad_(), wh.reshape(3, 3, 3, 16, 8).clone().requires_grad_()
        out = sc.subm_conv3d(xx, kmap, ww, bh, backend="warp")
        out.backward(gh)
        assert out.dtype == xx.grad.dtype == ww.grad.dtype == torch.float16
    want = (4, 2, 1) if flag else (0, 0, 0)  # a backward's feature gradient is a forward too
    assert (calls["implicit_forward"], calls["implicit_backward"], calls["schedule"]) == want
    plans = [v for k, v in kmap.rulebook.cache.items() if isinstance(k, tuple) and k[0] == "implicit_schedule"]
    assert len(plans) == int(flag) and all((p.order is not None) == ordered for p in plans)
    want_x, want_w = autograd_reference(gh.float(), xh.float(), wh.float(), bh.float(), kmap.rulebook)
    close(out, reference.forward(xh.float(), wh.float(), bh.float(), kmap.rulebook), 2e-3)
    close(xx.grad, want_x, 1e-2)
    close(ww.grad.reshape(27, 16, 8), want_w, 1e-2)


# Rows ordered by neighbour pattern -----------------------------------------------------------------------------


def pattern_keys(table: torch.Tensor) -> torch.Tensor:
    """int64 [N]: bit o set where the row has a neighbour through offset o (K <= 63)."""
    return ((table >= 0).long() << torch.arange(table.shape[0])[:, None]).sum(0)


@pytest.mark.parametrize("name", ["empty", "one", "random", "lidar"])
def test_ordered_schedule(device, name):
    """A stable sort of the rows by neighbour pattern: its table is the table's columns in that order, its mask that
    table's; on the LiDAR-like case it skips more (row tile, offset) pairs than the table's own order."""
    table = rulebook_of(name, str(device)).neighbors
    plan = wi.schedule(table, ordered=True)
    n = table.shape[1]
    assert plan.order.dtype == torch.int32
    assert torch.equal(plan.order.sort().values, torch.arange(n, dtype=torch.int32, device=device))
    order = plan.order.long()
    assert torch.equal(order.cpu(), torch.argsort(pattern_keys(table.cpu()), stable=True))
    assert torch.equal(plan.table, table[:, order]) and torch.equal(plan.mask, wi.active_tiles(plan.table))
    unordered = wi.schedule(table)
    assert unordered.order is None and unordered.table is table
    if name == "lidar":
        assert int(plan.mask.sum()) < int(unordered.mask.sum())


@pytest.mark.parametrize("name", ["empty", "one", "random", "lidar"])
@pytest.mark.parametrize("channels", [(20, 40), (72, 136)], ids=str)
def test_ordered_rows_match_reference(device, name, channels):
    """Forward (scattered output rows), feature and weight gradients (gathered grad_out rows) on the ordered
    schedule: the reference's results. The LiDAR case's last row tile is partial: its rows past N must neither
    overwrite nor read a real row."""
    rulebook = rulebook_of(name, str(device))
    plan = wi.schedule(rulebook.neighbors, ordered=True)
    x, w, b, g = on(device, *operands(rulebook.neighbors.shape[1], *channels, seed=9))
    close(wi.implicit_forward(x, w, b, rulebook.neighbors, plan), reference.forward(x, w, b, rulebook), 1e-5)
    want_x, want_w = autograd_reference(g, x, w, b, rulebook)
    got_x, got_w = wi.implicit_backward(g, x, w, rulebook.neighbors, True, True, plan)
    close(got_x, want_x, 1e-5)
    close(got_w, want_w, 1e-5)
    for chunks in (2, 5):
        close(wi.implicit_weight_grad(g, x, rulebook.neighbors, plan, chunks=chunks), want_w, 1e-5)


def test_ordered_half_matches_float32(device, lidar_map):
    plan = wi.schedule(lidar_map.neighbors, ordered=True)
    x, w, b, g = on(device, *operands(lidar_map.neighbors.shape[1], 20, 40, seed=10))
    xh, wh, bh, gh = (t.half() for t in (x, w, b, g))
    got = wi.implicit_forward(xh, wh, bh, lidar_map.neighbors, plan)
    assert got.dtype == torch.float16
    close(got, reference.forward(x, w, b, lidar_map), 1e-2)
    want_x, want_w = autograd_reference(g, x, w, b, lidar_map)
    got_x, got_w = wi.implicit_backward(gh, xh, wh, lidar_map.neighbors, True, True, plan)
    close(got_x, want_x, 1e-2)
    close(got_w, want_w, 1e-2)
