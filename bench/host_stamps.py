"""Where the host time of a call goes, function by function, without a profiler (CUPTI inflates CUDA API times).

    python bench/host_stamps.py [--device cuda] [--ops lift scan map] [--repeat 20] [--caller-thread]

Each named function is wrapped by a timer (``time.perf_counter`` at entry and exit, inclusive of what it calls, and
of any wait on the GPU inside it) for the duration of the run; the call is synchronised before and after each repeat.
Printed: the call's wall time, then each wrapped function's median inclusive time a call and its share of the wall.
Functions are wrapped where they are looked up (a module attribute, a class attribute), so only calls that go
through that lookup are counted.

Workloads as ``backward_breakdown.py``: the lift at batch 1 (forward under no_grad, and fwd+bwd through
``autograd.grad``); the scan on the paper's first block (forward and fwd+bwd through ``autograd.grad``); ``map``:
subm's kernel-map build on issue 4's LiDAR scene (``bench_subm_conv.workload``, 1e5 voxels kept at 0.35), alone and
right after a subm fwd+bwd. ``--caller-thread`` runs every case with a backward once more with the autograd engine on
the calling thread.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import statistics
import time
from collections.abc import Callable, Iterator

import torch

import bench_camera_lift as lift_bench
import bench_selective_scan as scan_bench
import bench_subm_conv as subm_bench

Target = tuple[object, str]  # (owner, attribute name)


@contextlib.contextmanager
def timed(targets: dict[str, Target]) -> Iterator[dict[str, list[tuple[float, float]]]]:
    """Within the block, each ``owner.name`` records the ``perf_counter`` (entry, exit) of every call into
    ``times[label]``."""
    times: dict[str, list[tuple[float, float]]] = {label: [] for label in targets}
    originals = []
    for label, (owner, name) in targets.items():
        own = isinstance(owner, type) and name in owner.__dict__  # else inherited (e.g. a torch.Tensor method)
        original = owner.__dict__[name] if own else getattr(owner, name)
        inner = original.__func__ if isinstance(original, staticmethod) else original

        def wrapper(*args, _inner=inner, _label=label, **kwargs):
            t0 = time.perf_counter()
            try:
                return _inner(*args, **kwargs)
            finally:
                times[_label].append((t0, time.perf_counter()))

        setattr(owner, name, staticmethod(wrapper) if isinstance(original, staticmethod) else wrapper)
        originals.append((owner, name, original, own or not isinstance(owner, type)))
    try:
        yield times
    finally:
        for owner, name, original, restore in originals:
            if restore:
                setattr(owner, name, original)
            else:
                delattr(owner, name)


def synchronizer(device: str) -> Callable[[], None]:
    """Waits for ``device``'s queued work (nothing to wait for on the CPU)."""
    return torch.cuda.synchronize if device == "cuda" else (lambda: None)


def run(label: str, call: Callable[[], object], targets: dict[str, Target], repeat: int, device: str) -> None:
    sync = synchronizer(device)
    for _ in range(3):
        call()
    walls: list[float] = []
    with timed(targets) as times:
        for _ in range(repeat):
            sync()
            t0 = time.perf_counter()
            call()
            sync()
            walls.append(time.perf_counter() - t0)
    wall = statistics.median(walls) * 1e3
    print(f"== {label}: wall {wall:.3f} ms (median of {repeat}, synchronised)")
    for name, calls in times.items():
        seconds = [exit_ - entry for entry, exit_ in calls]
        if not seconds:
            print(f"   {name:<44} not called")
            continue
        per_call = len(seconds) / repeat
        ms = statistics.median(seconds) * 1e3 * per_call
        print(f"   {name:<44} {ms:8.3f} ms  {100 * ms / wall:5.1f} %  ({per_call:g} a call)")


def lift_targets() -> dict[str, Target]:
    from unilion.autograd import camera_geometry
    from unilion.kernels import cuda_graphs
    from unilion.kernels.camera_lift import warp as warp_lift

    camera_lift = importlib.import_module("unilion.autograd.camera_lift")  # the package exports the function
    return {
        "camera_lift": (lift_bench, "camera_lift"),
        "  geometry.check_cameras": (camera_geometry, "check_cameras"),
        "    geometry._to_host (D2H, sync)": (camera_geometry, "_to_host"),
        "  geometry.lift_params": (camera_geometry, "lift_params"),
        "  CameraLiftFn.forward": (camera_lift.CameraLiftFn, "forward"),
        "    cuda_graphs._replay": (cuda_graphs, "_replay"),
        "      CUDAGraph.replay": (torch.cuda.CUDAGraph, "replay"),
        "      warp take_bounded (item sync, clones)": (warp_lift, "take_bounded"),
        "    warp _launch_candidates (not on a replay)": (warp_lift, "_launch_candidates"),
        "  CameraLiftFn.backward": (camera_lift.CameraLiftFn, "backward"),
        "    warp lift_backward": (warp_lift, "lift_backward"),
    }


def lift_cases(device: str) -> dict[str, Callable[[], object]]:
    cams = lift_bench.cameras(1, device)
    probs, features, g = lift_bench.lift_inputs(1, device)
    lift = lift_bench.lifter(cams, 118, 4, "warp")
    leaves = (probs.clone().requires_grad_(), features.clone().requires_grad_())
    grad = torch.randn(lift(*leaves).features.shape, generator=g).to(device)

    def forward() -> None:
        with torch.no_grad():
            lift(probs, features)

    def fwd_bwd() -> None:
        torch.autograd.grad(lift(*leaves).features, leaves, grad)

    return {"lift forward (no_grad)": forward, "lift fwd+bwd (autograd.grad)": fwd_bwd}


def scan_targets() -> dict[str, Target]:
    selective_scan = importlib.import_module("unilion.autograd.selective_scan")
    from unilion.kernels.selective_scan import warp as warp_scan

    return {
        "selective_scan_fn": (selective_scan, "selective_scan_fn"),
        "  SelectiveScanFn.forward": (selective_scan.SelectiveScanFn, "forward"),
        "    warp forward": (warp_scan, "forward"),
        "  SelectiveScanFn.backward": (selective_scan.SelectiveScanFn, "backward"),
        "    warp backward": (warp_scan, "backward"),
        "      warp _common": (warp_scan, "_common"),
        "      warp _gradient_sums": (warp_scan, "_gradient_sums"),
        "      warp _carry": (warp_scan, "_carry"),
    }


def scan_cases(device: str, shape: list[int]) -> dict[str, Callable[[], object]]:
    selective_scan = importlib.import_module("unilion.autograd.selective_scan")
    batch, dim, length, n = shape
    leaves = scan_bench.make_inputs(batch, dim, length, n, device, torch.float32, True, "time-major")
    grad = scan_bench.per_step(torch.randn(batch, dim, length, device=device), "time-major")

    def forward() -> None:
        with torch.no_grad():
            selective_scan.selective_scan_fn(*leaves, delta_softplus=True, backend="warp")

    def fwd_bwd() -> None:
        out = selective_scan.selective_scan_fn(*leaves, delta_softplus=True, backend="warp")
        torch.autograd.grad(out, leaves, grad)

    return {"scan forward (no_grad)": forward, "scan fwd+bwd (autograd.grad)": fwd_bwd}


def map_targets() -> dict[str, Target]:
    subm_conv = importlib.import_module("unilion.autograd.subm_conv")
    from unilion.kernels import warp_runtime
    from unilion.kernels.subm_conv import warp as warp_subm

    return {
        "build_kernel_map": (subm_conv, "build_kernel_map"),
        "  warp neighbors (hash insert, lookups)": (warp_subm, "neighbors"),
        "    warp_runtime.launch": (warp_runtime, "launch"),
        "  Tensor.tolist (D2H, sync)": (torch.Tensor, "tolist"),
        "  _nonzero (the pair list)": (subm_conv, "_nonzero"),
        "  Tensor.aminmax (bounds)": (torch.Tensor, "aminmax"),
    }


def map_cases(device: str) -> dict[str, Callable[[], object]]:
    """The map alone, and the map right after a subm fwd+bwd (as ``bench_subm_conv`` interleaves its calls): its
    stamps then say whether the calls around it slow it down."""
    subm_conv = importlib.import_module("unilion.autograd.subm_conv")
    coords = subm_bench.workload(100_000, 0.35)[0].to(device)
    x, w = (t.requires_grad_() for t in subm_bench.layer_inputs(coords.shape[0], device))

    def build() -> object:
        return subm_conv.build_kernel_map(coords, subm_bench.SPATIAL_SHAPE, 3, backend="warp")

    kmap = build()
    sync = synchronizer(device)

    def after_fwd_bwd() -> object:
        out = subm_conv.subm_conv3d(x, kmap, w, backend="warp")
        torch.autograd.grad(out, (x, w), torch.ones_like(out))
        sync()
        return build()

    return {"subm kernel map (issue 4's scene)": build,
            "subm fwd+bwd, then the kernel map (the bench's order; stamps of the map only)": after_fwd_bwd}


def on_calling_thread(call: Callable[[], object]) -> Callable[[], object]:
    """``call`` with the autograd engine on the calling thread (no hand-off to its CUDA device thread)."""
    def wrapped() -> object:
        with torch.autograd.set_multithreading_enabled(False):
            return call()
    return wrapped


def with_caller_thread(cases: dict[str, Callable[[], object]], enabled: bool) -> dict[str, Callable[[], object]]:
    """``cases``, and where ``enabled`` each one with a backward once more on the calling thread."""
    if not enabled:
        return cases
    extra = {f"{label}, engine on the calling thread": on_calling_thread(call) for label, call in cases.items()
             if "bwd" in label}
    return {**cases, **extra}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--ops", nargs="+", default=["lift", "scan"], choices=["lift", "scan", "map"])
    parser.add_argument("--scan-shape", type=int, nargs=4, default=[37, 256, 4096, 16])
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--caller-thread", action="store_true",
                        help="also run each case with a backward under set_multithreading_enabled(False)")
    args = parser.parse_args()
    name = torch.cuda.get_device_name() if args.device == "cuda" else args.device
    print(f"host stamps on {name}")
    if "lift" in args.ops:
        for label, call in with_caller_thread(lift_cases(args.device), args.caller_thread).items():
            run(label, call, lift_targets(), args.repeat, args.device)
    if "scan" in args.ops:
        for label, call in with_caller_thread(scan_cases(args.device, args.scan_shape), args.caller_thread).items():
            run(label, call, scan_targets(), args.repeat, args.device)
    if "map" in args.ops:
        for label, call in with_caller_thread(map_cases(args.device), args.caller_thread).items():
            run(label, call, map_targets(), args.repeat, args.device)


if __name__ == "__main__":
    main()
