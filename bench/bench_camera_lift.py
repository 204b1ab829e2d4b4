"""Benchmark camera_lift per backend: forward and forward+backward medians after warm-up.

    python bench/bench_camera_lift.py                      # CPU, batch 1 and 2
    python bench/bench_camera_lift.py --device cuda

Workload of the paper's base camera branch: 6 nuScenes-like cameras (1600x900 images resized by 0.66 and
cropped to 384x1056), stride-8 features (48x132), D = 118 bins (1-60 m by 0.5 m), C = 128, K = 4, float32,
default range and voxel size. Also times project_points_to_cameras for a 34k-point sweep per sample.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

import torch

from unilion.autograd.camera_lift import camera_lift, project_points_to_cameras

IMAGE = (384, 1056)
STRIDE = 8
CAMERA_YAWS = (0.0, -55.0, 55.0, 180.0, -110.0, 110.0)  # degrees, front first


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


def median_ms(fn: Callable[[], None], repeat: int, warmup: int, device: str) -> tuple[float, float]:
    """(median, min) wall time of ``fn`` in ms."""
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--backends", nargs="+", default=["warp", "taichi", "reference"])
    parser.add_argument("--channels", type=int, default=128)
    parser.add_argument("--bins", type=int, default=118)
    parser.add_argument("--k", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    args = parser.parse_args()
    height, width = IMAGE[0] // STRIDE, IMAGE[1] // STRIDE
    depth_bins = (1.0, 1.0 + 0.5 * args.bins, 0.5)
    print(f"camera_lift {args.device} cams={len(CAMERA_YAWS)} features={height}x{width} D={args.bins} "
          f"C={args.channels} K={args.k} float32; torch threads={torch.get_num_threads()}")
    print(f"{'backend':<10} {'batch':>5} {'voxels':>8} {'forward ms (median / min)':>26} "
          f"{'fwd+bwd ms (median / min)':>26} {'depth map ms (median / min)':>28}")
    for batch in args.batch:
        g = torch.Generator().manual_seed(batch)
        logits = torch.randn(batch, len(CAMERA_YAWS), args.bins, height, width, generator=g) * 2.0
        probs = logits.softmax(dim=2).to(args.device)
        features = torch.randn(batch, len(CAMERA_YAWS), args.channels, height, width, generator=g).to(args.device)
        grad = None
        cams = cameras(batch, args.device)
        points = (torch.randn(34000 * batch, 5, generator=g) * torch.tensor((20.0, 20.0, 1.0, 1.0, 1.0))).to(args.device)
        batch_idx = torch.arange(batch).repeat_interleave(34000).to(args.device)
        for backend in args.backends:
            def lift(p: torch.Tensor, f: torch.Tensor):
                return camera_lift(p, f, cams["cam2ego"], cams["intrinsics"], cams["img_aug_rot"],
                                   cams["img_aug_trans"], cams["bev_aug"], depth_bins=depth_bins,
                                   feature_stride=STRIDE, k=args.k, backend=backend)

            def fwd() -> None:
                with torch.no_grad():
                    lift(probs, features)

            p_leaf, f_leaf = probs.clone().requires_grad_(), features.clone().requires_grad_()
            voxels = lift(p_leaf, f_leaf).num_voxels
            grad = torch.randn(voxels, args.channels, generator=g).to(args.device)

            def fwd_bwd() -> None:
                out = lift(p_leaf, f_leaf)
                torch.autograd.grad(out.features, (p_leaf, f_leaf), grad)

            def depth_map() -> None:
                project_points_to_cameras(points, batch_idx, cams["cam2ego"], cams["intrinsics"],
                                          cams["img_aug_rot"], cams["img_aug_trans"], IMAGE, backend=backend)

            f_med, f_min = median_ms(fwd, args.repeat, args.warmup, args.device)
            fb_med, fb_min = median_ms(fwd_bwd, args.repeat, args.warmup, args.device)
            d_med, d_min = median_ms(depth_map, args.repeat, args.warmup, args.device)
            print(f"{backend:<10} {batch:>5} {voxels:>8} {f_med:>15.2f} / {f_min:>8.2f} "
                  f"{fb_med:>15.2f} / {fb_min:>8.2f} {d_med:>17.2f} / {d_min:>8.2f}", flush=True)


if __name__ == "__main__":
    main()
