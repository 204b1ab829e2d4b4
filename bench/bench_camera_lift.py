"""Benchmark camera_lift and project_points_to_cameras per backend: medians after warm-up.

    python bench/bench_camera_lift.py                      # CPU, batch 1 and 2, every backend
    python bench/bench_camera_lift.py --device cuda
    python bench/bench_camera_lift.py --device cuda --backends warp warp-eager reference   # graphs on / off

Workload of the paper's base camera branch: 6 nuScenes-like cameras (1600x900 images resized by 0.66 and
cropped to 384x1056), stride-8 features (48x132), D = 118 bins (1-60 m by 0.5 m), C = 128, K = 4, float32,
default range and voxel size; the depth map projects a 34k-point sweep per sample into the 6 images.

Each backend runs in its own process (no runtime, thread pool or cache of one backend can disturb another's
timings), ``--rounds`` times in turn (warp, taichi, reference, warp, ...), so that the load of other jobs on
a shared machine falls on every backend alike. Medians and minima are over all rounds' repeats.
``warp-eager`` is the warp backend with ``UNILION_CUDA_GRAPHS=0`` (its CUDA lift launch by launch, not replayed as
a CUDA graph), for an A/B of the graph in one call.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import torch

from unilion.autograd.camera_lift import camera_lift, project_points_to_cameras

IMAGE = (384, 1056)
STRIDE = 8
CAMERA_YAWS = (0.0, -55.0, 55.0, 180.0, -110.0, 110.0)  # degrees, front first
PHASES = ("forward", "fwd+bwd", "depth map")
VARIANTS = {"warp-eager": ("warp", {"UNILION_CUDA_GRAPHS": "0"})}  # label: (backend, environment)


def cameras(batch: int, device: str) -> dict[str, torch.Tensor]:
    """cam2ego, intrinsics, image augmentation (resize 0.66 + crop) and identity BEV augmentation."""
    cams = len(CAMERA_YAWS)
    cam2ego = torch.zeros(batch, cams, 4, 4, dtype=torch.float64)
    for n, yaw_deg in enumerate(CAMERA_YAWS):
        yaw = math.radians(yaw_deg)
        forward = torch.tensor((math.cos(yaw), math.sin(yaw), 0.0), dtype=torch.float64)
        right = torch.tensor((math.sin(yaw), -math.cos(yaw), 0.0), dtype=torch.float64)
        down = torch.tensor((0.0, 0.0, -1.0), dtype=torch.float64)
        cam2ego[:, n, :3, :3] = torch.stack((right, down, forward), dim=1)  # columns: camera x, y, z in ego
        cam2ego[:, n, :3, 3] = torch.tensor((1.0 + 0.5 * math.cos(yaw), 0.5 * math.sin(yaw), 1.6))
        cam2ego[:, n, 3, 3] = 1.0
    intrinsics = torch.tensor(((1266.0, 0.0, 816.0), (0.0, 1266.0, 491.0), (0.0, 0.0, 1.0)), dtype=torch.float64)
    scale, crop_top = 0.66, 594 - IMAGE[0]
    rot = torch.diag(torch.tensor((scale, scale, 1.0), dtype=torch.float64))
    trans = torch.tensor((0.0, -float(crop_top), 0.0), dtype=torch.float64)
    shape = (batch, cams)
    return dict(cam2ego=cam2ego.to(device), intrinsics=intrinsics.expand(*shape, 3, 3).to(device),
                img_aug_rot=rot.expand(*shape, 3, 3).to(device), img_aug_trans=trans.expand(*shape, 3).to(device),
                bev_aug=torch.eye(4, dtype=torch.float64).expand(batch, 4, 4).to(device))


def lift_inputs(batch: int, device: str, bins: int = 118, channels: int = 128
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Generator]:
    """The workload's depth probabilities (B, 6, D, 48, 132), a softmax over D, and features (B, 6, C, 48, 132),
    drawn from a generator seeded by ``batch`` (returned, for further draws)."""
    height, width = IMAGE[0] // STRIDE, IMAGE[1] // STRIDE
    g = torch.Generator().manual_seed(batch)
    logits = torch.randn(batch, len(CAMERA_YAWS), bins, height, width, generator=g) * 2.0
    probs = logits.softmax(dim=2).to(device)
    features = torch.randn(batch, len(CAMERA_YAWS), channels, height, width, generator=g).to(device)
    return probs, features, g


def lifter(cams: dict[str, torch.Tensor], bins: int, k: int, backend: str) -> Callable[..., object]:
    """``camera_lift(depth_probs, features)`` with ``cameras``' matrices, the workload's depth bins (from 1 m by
    0.5 m) and stride, on ``backend``."""
    def lift(p: torch.Tensor, f: torch.Tensor):
        return camera_lift(p, f, cams["cam2ego"], cams["intrinsics"], cams["img_aug_rot"], cams["img_aug_trans"],
                           cams["bev_aug"], depth_bins=(1.0, 1.0 + 0.5 * bins, 0.5), feature_stride=STRIDE, k=k,
                           backend=backend)
    return lift


def time_ms(fn: Callable[[], None], device: str) -> float:
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    sync()
    t0 = time.perf_counter()
    fn()
    sync()
    return (time.perf_counter() - t0) * 1e3


def measure(backend: str, batch: int, args: argparse.Namespace) -> dict:
    """{"voxels": M, "times": [[ms per repeat] per phase]} for one backend and batch size."""
    probs, features, g = lift_inputs(batch, args.device, args.bins, args.channels)
    cams = cameras(batch, args.device)
    points = torch.randn(34000 * batch, 5, generator=g) * torch.tensor((20.0, 20.0, 1.0, 1.0, 1.0))
    points = points.to(args.device)
    batch_idx = torch.arange(batch).repeat_interleave(34000).to(args.device)

    lift = lifter(cams, args.bins, args.k, backend)

    def fwd() -> None:
        with torch.no_grad():
            lift(probs, features)

    p_leaf, f_leaf = probs.clone().requires_grad_(), features.clone().requires_grad_()
    voxels = lift(p_leaf, f_leaf).num_voxels
    grad = torch.randn(voxels, args.channels, generator=torch.Generator().manual_seed(0)).to(args.device)

    def fwd_bwd() -> None:
        out = lift(p_leaf, f_leaf)
        with torch.autograd.set_multithreading_enabled(not args.backward_on_caller):
            torch.autograd.grad(out.features, (p_leaf, f_leaf), grad)

    def depth_map() -> None:
        project_points_to_cameras(points, batch_idx, cams["cam2ego"], cams["intrinsics"], cams["img_aug_rot"],
                                  cams["img_aug_trans"], IMAGE, backend=backend)

    runs = (fwd, fwd_bwd, depth_map)
    for fn in runs * args.warmup:
        fn()
    times: list[list[float]] = [[], [], []]
    for _ in range(args.repeat):
        for phase, fn in enumerate(runs):
            times[phase].append(time_ms(fn, args.device))
    return {"voxels": voxels, "times": times}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--backends", nargs="+", default=["warp", "taichi", "reference"])
    parser.add_argument("--channels", type=int, default=128)
    parser.add_argument("--bins", type=int, default=118)
    parser.add_argument("--k", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=5, help="timed repeats per round")
    parser.add_argument("--rounds", type=int, default=2, help="processes per backend, taking turns")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (also the Warp CPU shards; Taichi's CPU backend uses every core)")
    parser.add_argument("--backward-on-caller", action="store_true",
                        help="run the autograd engine on the calling thread (set_multithreading_enabled(False)), "
                             "not on its CUDA device thread")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.worker:  # one backend, one batch size: print the measurement as JSON
        print(json.dumps(measure(args.backends[0], args.batch[0], args)))
        return

    height, width = IMAGE[0] // STRIDE, IMAGE[1] // STRIDE
    print(f"camera_lift {args.device} cams={len(CAMERA_YAWS)} features={height}x{width} D={args.bins} "
          f"C={args.channels} K={args.k} float32; torch threads={torch.get_num_threads()}; "
          f"{args.rounds} rounds x {args.repeat} repeats"
          f"{'; autograd engine on the calling thread' if args.backward_on_caller else ''}")
    print(f"{'backend':<10} {'batch':>5} {'voxels':>8} " + " ".join(f"{p + ' ms (median / min)':>26}" for p in PHASES))
    passthrough = ["--threads", str(torch.get_num_threads()), "--device", args.device, "--channels", str(args.channels), "--bins", str(args.bins),
                   "--k", str(args.k), "--repeat", str(args.repeat), "--warmup", str(args.warmup),
                   *(["--backward-on-caller"] if args.backward_on_caller else [])]
    for batch in args.batch:
        results: dict[str, dict] = {b: {"voxels": 0, "times": [[], [], []]} for b in args.backends}
        for _ in range(args.rounds):
            for backend in args.backends:
                name, env = VARIANTS.get(backend, (backend, {}))
                out = subprocess.run([sys.executable, __file__, "--worker", "--backends", name, "--batch",
                                      str(batch), *passthrough], capture_output=True, text=True, check=True,
                                     env={**os.environ, **env})
                got = json.loads(out.stdout.strip().splitlines()[-1])
                results[backend]["voxels"] = got["voxels"]
                for phase in range(3):
                    results[backend]["times"][phase] += got["times"][phase]
        for backend in args.backends:
            cells = " ".join(f"{statistics.median(t):>15.2f} / {min(t):>8.2f}" for t in results[backend]["times"])
            print(f"{backend:<10} {batch:>5} {results[backend]['voxels']:>8} {cells}", flush=True)
        if "reference" in results:
            reference = results["reference"]["times"]
            for backend in args.backends:
                if backend != "reference":
                    ratios = " ".join(
                        f"{statistics.median(r) / statistics.median(t):>15.1f}x / {min(r) / min(t):>7.1f}x"
                        for r, t in zip(reference, results[backend]["times"]))
                    print(f"{'speedup':<10} {backend:>14} {ratios}  (reference / backend)", flush=True)


if __name__ == "__main__":
    main()
