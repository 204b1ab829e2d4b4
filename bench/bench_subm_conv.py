"""Benchmark of the submanifold 3x3x3 convolution (128 -> 128 channels) on 1e5 LiDAR-like voxels.

    python bench/bench_subm_conv.py [--device cpu|cuda] [--repeats 9] [--backends warp taichi reference]
                                    [--dtype float32|float16|bfloat16] [--no-spconv] [--no-idle-wait]
                                    [--plain-torch] [--keep 0.35] [--bucket-padding P ...] [--split-rows R ...]

Prints median and min milliseconds of: the kernel-map build, the forward with the map cached, the forward
including the map build, and forward+backward (features and weight requiring grad, map cached), per backend,
and spconv's ``SubMConv3d`` forward if spconv is importable (its CPU build has no backward). The timed calls of
all candidates are interleaved, so background load hits them alike; on the CPU each timed call first waits
(up to a few seconds) for the machine to be idle, since other jobs share it.

Workload: two samples of a street scene (ground plane, building walls, parked cars, poles) ray-cast by a
spinning 32-beam sensor over several sweeps of a moving ego car, voxelized at 0.3 x 0.3 x 0.25 m on the
360 x 360 x 32 grid: ground rings, occlusion shadows and wall scan lines, 10.4 pairs per voxel (centre
included). ``--keep 0.35`` thins more such samples to 1e5 voxels with 4.1 pairs per voxel.

Importing this module (not running it) also registers the op with ``unilion.bench.harness``.
"""

from __future__ import annotations

import argparse
import functools
import math
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import torch

from unilion.autograd.subm_conv import KernelMap, build_kernel_map, subm_conv3d
from unilion.kernels import use_backend

SPATIAL_SHAPE = (32, 360, 360)  # (Z, Y, X)
VOXEL_SIZE = (0.3, 0.3, 0.25)  # (x, y, z) m
GRID_ORIGIN = (-54.0, -54.0, -3.0)
SENSOR_Z, GROUND_Z = 0.0, -1.84
CHANNELS = 128


def _street_boxes(gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-aligned boxes (low [K, 3], high [K, 3]) standing on the ground: walls, cars, poles."""
    def uniform(n: int, a: float, b: float) -> torch.Tensor:
        return a + (b - a) * torch.rand(n, generator=gen)

    def side(n: int) -> torch.Tensor:
        return torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0)

    walls, cars, poles = 16, 14, 10
    wall_x, wall_half, wall_y = uniform(walls, -50, 50), uniform(walls, 4, 15), side(walls) * uniform(walls, 10, 16)
    car_x, car_y = uniform(cars, -45, 45), side(cars) * uniform(cars, 2, 8)
    pole_x, pole_y = uniform(poles, -45, 45), side(poles) * uniform(poles, 8, 10)
    x0 = torch.cat([wall_x - wall_half, car_x - 2.3, pole_x - 0.15])
    x1 = torch.cat([wall_x + wall_half, car_x + 2.3, pole_x + 0.15])
    y0 = torch.cat([torch.minimum(wall_y, wall_y * 1.4), car_y - 0.95, pole_y - 0.15])
    y1 = torch.cat([torch.maximum(wall_y, wall_y * 1.4), car_y + 0.95, pole_y + 0.15])
    height = torch.cat([uniform(walls, 4, 12), uniform(cars, 1.4, 1.8), torch.full((poles,), 7.0)])
    low = torch.stack([x0, y0, torch.full_like(x0, GROUND_Z)], 1)
    return low, torch.stack([x1, y1, GROUND_Z + height], 1)


def _sweep_keys(gen: torch.Generator, low: torch.Tensor, high: torch.Tensor, origin: torch.Tensor,
                sample: int) -> torch.Tensor:
    """Linear voxel keys of one 32-beam sweep from ``origin``: first returns on the ground or a box."""
    azimuths = 2000
    az = (torch.arange(azimuths) + torch.rand(azimuths, generator=gen)) * (2 * math.pi / azimuths)
    el = torch.deg2rad(torch.linspace(-30.67, 10.67, 32))[:, None] + 0.003 * torch.randn(32, azimuths, generator=gen)
    d = torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], -1).reshape(-1, 3)
    t = torch.where(d[:, 2] < 0, (GROUND_Z - origin[2]) / d[:, 2], torch.full((d.shape[0],), math.inf))
    q = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)[:, None]
    t1, t2 = (low[None] - origin) / q, (high[None] - origin) / q  # slab test, [rays, boxes, 3]
    near, far = torch.minimum(t1, t2).amax(-1), torch.maximum(t1, t2).amin(-1)
    t = torch.minimum(t, torch.where((near <= far) & (near > 0), near, torch.full_like(near, math.inf)).amin(1))
    hit = (t > 1.0) & (t < 70.0)
    p = origin + (t[hit] + 0.03 * torch.randn(int(hit.sum()), generator=gen))[:, None] * d[hit]
    p[:, 2] += 0.15 * torch.sin(p[:, 0] / 5) * torch.cos(p[:, 1] / 7)  # gentle ground relief
    idx = torch.floor((p - torch.tensor(GRID_ORIGIN)) / torch.tensor(VOXEL_SIZE)).long()  # (x, y, z)
    z_size, y_size, x_size = SPATIAL_SHAPE
    idx = idx[((idx >= 0) & (idx < torch.tensor([x_size, y_size, z_size]))).all(1)]
    return ((sample * z_size + idx[:, 2]) * y_size + idx[:, 1]) * x_size + idx[:, 0]


@functools.lru_cache(maxsize=2)
def lidar_coords(num_voxels: int = 100_000, batch_size: int = 2, seed: int = 0) -> torch.Tensor:
    """int32 [num_voxels, 4] (b, z, y, x), unique and sorted by key; ``num_voxels // batch_size`` per sample."""
    z_size, y_size, x_size = SPATIAL_SHAPE
    per_sample = [num_voxels // batch_size + (b < num_voxels % batch_size) for b in range(batch_size)]
    keys = []
    for b, wanted in enumerate(per_sample):
        gen = torch.Generator().manual_seed(seed * 1000 + b)
        low, high = _street_boxes(gen)
        sample_keys = torch.empty(0, dtype=torch.long)
        for sweep in range(60):  # the ego car drives 1.5 m per sweep
            origin = torch.tensor([sweep * 1.5 - 15.0, float(torch.rand(1, generator=gen)) * 2 - 1, SENSOR_Z])
            sample_keys = torch.unique(torch.cat([sample_keys, _sweep_keys(gen, low, high, origin, b)]))
            if sample_keys.numel() >= wanted:
                break
        keep = torch.randperm(sample_keys.numel(), generator=gen)[:wanted]
        keys.append(sample_keys[keep].sort().values)
    key = torch.cat(keys)
    x, rest = key % x_size, key // x_size
    y, rest = rest % y_size, rest // y_size
    return torch.stack([rest // z_size, rest % z_size, y, x], 1).to(torch.int32)


def workload(num_voxels: int = 100_000, keep: float = 1.0, seed: int = 0) -> tuple[torch.Tensor, int]:
    """(coords [num_voxels, 4], batch size): ``lidar_coords`` over 2 samples, or with ``keep`` < 1 the
    voxels of ceil(2 / keep) such samples thinned to a random ``keep`` fraction (sparser returns: fewer
    neighbours per voxel, about 1 + 9.4 * keep pairs per voxel)."""
    if keep >= 1.0:
        return lidar_coords(num_voxels, 2, seed), 2
    samples = math.ceil(2 / keep)
    dense = lidar_coords(round(num_voxels / keep), samples, seed)
    gen = torch.Generator().manual_seed(seed + 17)
    return dense[torch.randperm(dense.shape[0], generator=gen)[:num_voxels].sort().values], samples


def layer_inputs(num_voxels: int, device: torch.device | str, dtype: torch.dtype = torch.float32
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(features [num_voxels, CHANNELS], weight [3, 3, 3, CHANNELS, CHANNELS]) of the benchmark's layer, seeded."""
    gen = torch.Generator().manual_seed(1)
    features = torch.randn(num_voxels, CHANNELS, generator=gen).to(device, dtype)
    weight = (torch.randn(3, 3, 3, CHANNELS, CHANNELS, generator=gen) / math.sqrt(27 * CHANNELS)).to(device, dtype)
    return features, weight


# Timing -------------------------------------------------------------------------------------------------------


def _busy_fraction(window_s: float = 0.05) -> float:
    """Fraction of the machine's CPU time spent busy over a short window (Linux /proc/stat)."""
    def read() -> tuple[int, int]:
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:]]
        return sum(values), values[3] + values[4]

    total0, idle0 = read()
    time.sleep(window_s)
    total1, idle1 = read()
    return 1.0 - (idle1 - idle0) / max(total1 - total0, 1)


def _wait_idle(limit: float = 0.15, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if _busy_fraction() < limit:
                return
        except OSError:
            return


def time_interleaved(calls: dict[str, Callable[[], Any]], device: torch.device, repeats: int, idle_wait: bool
                     ) -> dict[str, list[float]]:
    """Milliseconds of each call, ``repeats`` times, round-robin, after one untimed warm-up call each."""
    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for fn in calls.values():
        fn()
    sync()
    samples: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        for name, fn in calls.items():
            if idle_wait and device.type == "cpu":
                _wait_idle()
            sync()
            start = time.perf_counter()
            fn()
            sync()
            samples[name].append((time.perf_counter() - start) * 1e3)
    return samples


# The benchmark ------------------------------------------------------------------------------------------------


def _ours(backend: str, features: torch.Tensor, coords: torch.Tensor, weight: torch.Tensor, kmap: KernelMap
          ) -> dict[str, Callable[[], Any]]:
    def build() -> KernelMap:
        with use_backend(backend):
            return build_kernel_map(coords, SPATIAL_SHAPE, 3)

    def forward(m: KernelMap | None = None) -> torch.Tensor:
        with use_backend(backend), torch.no_grad():
            return subm_conv3d(features, kmap if m is None else m, weight)

    x = features.detach().requires_grad_()
    w = weight.detach().requires_grad_()

    def forward_backward() -> None:
        with use_backend(backend):
            out = subm_conv3d(x, kmap, w)
            torch.autograd.grad(out, (x, w), torch.ones_like(out))

    return {f"{backend} map": build, f"{backend} fwd": forward, f"{backend} map+fwd": lambda: forward(build()),
            f"{backend} fwd+bwd": forward_backward}


def _with_setting(name: str, value: float, label: str, calls: dict[str, Callable[[], Any]]
                  ) -> dict[str, Callable[[], Any]]:
    """``calls`` run with ``subm_conv.reference.<name> = value``, named "warp[label] ..."."""
    from unilion.kernels.subm_conv import reference

    def wrapped(call: Callable[[], Any]) -> Callable[[], Any]:
        def run() -> Any:
            saved = getattr(reference, name)
            setattr(reference, name, value)
            try:
                return call()
            finally:
                setattr(reference, name, saved)
        return run

    return {key.replace("warp", f"warp[{label}]", 1): wrapped(call) for key, call in calls.items()}


def _with_bucket_padding(padding: float, calls: dict[str, Callable[[], Any]]) -> dict[str, Callable[[], Any]]:
    """``calls`` run with ``subm_conv.reference.BUCKET_PADDING = padding``, named "warp[pad P] ..."."""
    return _with_setting("BUCKET_PADDING", padding, f"pad {padding:g}", calls)


def _with_split_rows(rows: int, calls: dict[str, Callable[[], Any]]) -> dict[str, Callable[[], Any]]:
    """``calls`` run with ``subm_conv.reference.SPLIT_ROWS = rows`` (the weight gradient's slice rows), named
    "warp[split R] ..."."""
    return _with_setting("SPLIT_ROWS", rows, f"split {rows}", calls)


def _plain_torch(features: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> dict[str, Callable[[], Any]]:
    """The textbook baseline: index_select -> matmul -> index_add_ per offset, differentiated by autograd."""
    rb = kmap.rulebook
    x = features.detach().requires_grad_()
    w = weight.detach().reshape(kmap.num_offsets, CHANNELS, CHANNELS).requires_grad_()

    def forward(xs: torch.Tensor, ws: torch.Tensor) -> torch.Tensor:
        out = xs @ ws[kmap.num_offsets // 2]
        for o in range(kmap.num_offsets):
            a, b = rb.starts[o], rb.starts[o + 1]
            if b > a:
                out = out.index_add(0, rb.out_index[a:b], xs.index_select(0, rb.in_index[a:b]) @ ws[o])
        return out

    def forward_backward() -> None:
        out = forward(x, w)
        torch.autograd.grad(out, (x, w), torch.ones_like(out))

    def forward_only() -> torch.Tensor:
        with torch.no_grad():
            return forward(features, w)

    return {"plain torch fwd": forward_only, "plain torch fwd+bwd": forward_backward}


def _spconv(features: torch.Tensor, coords: torch.Tensor, batch_size: int, weight: torch.Tensor
            ) -> dict[str, Callable[[], Any]]:
    try:
        import spconv.pytorch as spconv
    except ImportError:
        return {}
    from unilion.autograd.subm_conv import weight_to_spconv

    layer = spconv.SubMConv3d(CHANNELS, CHANNELS, 3, bias=False, indice_key="subm").to(features.device,
                                                                                         features.dtype)
    with torch.no_grad():
        layer.weight.copy_(weight_to_spconv(weight))
    indices = coords.contiguous()  # spconv reads indices as contiguous whatever their strides

    def with_map() -> torch.Tensor:
        with torch.no_grad():
            return layer(spconv.SparseConvTensor(features, indices, list(SPATIAL_SHAPE), batch_size)).features

    with torch.no_grad():
        carrier = layer(spconv.SparseConvTensor(features, indices, list(SPATIAL_SHAPE), batch_size))  # has the map

    def cached() -> torch.Tensor:
        with torch.no_grad():
            return layer(carrier.replace_feature(features)).features

    calls = {"spconv fwd": cached, "spconv map+fwd": with_map}
    if features.is_cuda:
        x = features.detach().requires_grad_()

        def forward_backward() -> None:
            out = layer(carrier.replace_feature(x)).features
            torch.autograd.grad(out, (x, layer.weight), torch.ones_like(out))

        calls["spconv fwd+bwd"] = forward_backward
    return calls


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--backends", nargs="+", default=["warp", "taichi", "reference"])
    parser.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    parser.add_argument("--voxels", type=int, default=100_000)
    parser.add_argument("--keep", type=float, default=1.0,
                        help="thin the voxels of more samples to this fraction (e.g. 0.35: 4.1 pairs per voxel)")
    parser.add_argument("--bucket-padding", type=float, nargs="*", default=[],
                        help="also time the warp backend with the CUDA (gathered) driver's offsets bucketed with "
                             "this padding (reference.BUCKET_PADDING; 0: equal counts, -1: one offset a bucket)")
    parser.add_argument("--split-rows", type=int, nargs="*", default=[],
                        help="also time the warp backend with the CUDA driver's weight gradient cut into slices of "
                             "at most this many pair rows (reference.SPLIT_ROWS)")
    parser.add_argument("--no-spconv", action="store_true")
    parser.add_argument("--no-idle-wait", action="store_true")
    parser.add_argument("--plain-torch", action="store_true",
                        help="also time index_select/matmul/index_add_ differentiated by autograd")
    args = parser.parse_args(argv)
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)

    coords, batch_size = workload(args.voxels, args.keep)
    coords = coords.to(device)
    features, weight = layer_inputs(coords.shape[0], device, dtype)
    kmap = build_kernel_map(coords, SPATIAL_SHAPE, 3, backend="reference")
    pairs = sum(kmap.pair_counts())
    gflop = 2 * pairs * CHANNELS * CHANNELS / 1e9
    print(f"N={coords.shape[0]:,} voxels in {batch_size} samples, grid {SPATIAL_SHAPE[::-1]} (X, Y, Z), "
          f"C={CHANNELS}->{CHANNELS}, k=3, "
          f"{args.dtype} on {device}; {pairs:,} pairs ({pairs / coords.shape[0]:.2f} per voxel), "
          f"forward {gflop:.1f} GFLOP; torch threads {torch.get_num_threads()}")

    calls: dict[str, Callable[[], Any]] = {}
    for backend in args.backends:
        calls.update(_ours(backend, features, coords, weight, kmap))
    for padding in args.bucket_padding:
        calls.update(_with_bucket_padding(padding, _ours("warp", features, coords, weight, kmap)))
    for rows in args.split_rows:
        calls.update(_with_split_rows(rows, _ours("warp", features, coords, weight, kmap)))
    if args.plain_torch:
        calls.update(_plain_torch(features, weight, kmap))
    if not args.no_spconv:
        calls.update(_spconv(features, coords, batch_size, weight))
    samples = time_interleaved(calls, device, args.repeats, not args.no_idle_wait)

    print(f"\n{'':24s}{'median ms':>12s}{'min ms':>10s}")
    for name, values in samples.items():
        print(f"{name:24s}{statistics.median(values):12.1f}{min(values):10.1f}")
    return 0


# Registration with the benchmark harness -------------------------------------------------------------------


def _register() -> None:
    from unilion.bench import harness

    def conv_state(device: torch.device, size: str) -> harness.State:
        state = harness.voxel_state(device, size)
        voxels = state["voxels"]
        channels = voxels.num_channels
        gen = torch.Generator().manual_seed(0)
        state["weight"] = (torch.randn(3, 3, 3, channels, channels, generator=gen)
                           / math.sqrt(27 * channels)).to(device)
        state["kernel_map"] = build_kernel_map(voxels.coords, voxels.spatial_shape, 3)
        return state

    harness.register(harness.Bench(
        "subm_conv3d", "3x3x3", "N={N:,} C={C}->{C}", conv_state,
        lambda s: subm_conv3d(s["voxels"].features, s["kernel_map"], s["weight"]), backward=True))
    harness.register(harness.Bench(
        "subm_conv3d", "kernel map 3x3x3", "N={N:,}", harness.voxel_state,
        lambda s: build_kernel_map(s["voxels"].coords, s["voxels"].spatial_shape, 3)))


if __name__ == "__main__":
    sys.exit(main())
else:
    _register()
