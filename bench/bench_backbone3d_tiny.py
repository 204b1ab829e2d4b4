"""Time the UniLION 3D backbone at the tiny setting (dim 32, 3 blocks, grid 16 x 128 x 128) on a LiDAR-density frame.

The frame: sample 0 of the synthetic street scene (``bench.workloads``, 10 sweeps, about 150k points) voxelized
over [-25.6, 25.6]^2 x [-3, 5] m at (0.4, 0.4, 0.5) m, random 32-channel features.

    python bench/bench_backbone3d_tiny.py                     # CPU, warp backend, current torch threads
    python bench/bench_backbone3d_tiny.py --threads 1 --backends warp reference
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import unilion.autograd as ua
from unilion.bench.workloads import lidar_points
from unilion.kernels import use_backend
from unilion.model.unilion_backbone3d import TINY_CONFIG, UniLIONBackbone3D

POINT_RANGE = (-25.6, -25.6, -3.0, 25.6, 25.6, 5.0)
VOXEL_SIZE = (0.4, 0.4, 0.5)


def tiny_frame(device: str = "cpu", seed: int = 0) -> ua.SparseVoxels:
    points, batch = lidar_points("cpu", "full", seed)
    points = points[batch == 0]
    vox = ua.voxelize(points, torch.zeros(points.shape[0], dtype=torch.int32), POINT_RANGE, VOXEL_SIZE,
                      backend="reference")
    assert tuple(vox.spatial_shape) == TINY_CONFIG["sparse_shape"]
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(vox.coords.shape[0], TINY_CONFIG["dim"], generator=gen)
    return ua.SparseVoxels(features, vox.coords, vox.spatial_shape, 1).to(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backends", nargs="+", default=["warp"])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = UniLIONBackbone3D.from_config(TINY_CONFIG).to(args.device).train()
    frame = tiny_frame(args.device)
    print(f"tiny backbone ({sum(p.numel() for p in model.parameters()):,} parameters), {frame.num_voxels:,} voxels, "
          f"{args.device}, torch threads {torch.get_num_threads()}")
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    for backend in args.backends:
        with use_backend(backend):
            fwd, both = [], []
            for i in range(args.repeat + 1):
                sync()
                t0 = time.perf_counter()
                with torch.no_grad():
                    out = model(frame)
                sync()
                t1 = time.perf_counter()
                model(frame).features.square().mean().backward()
                sync()
                t2 = time.perf_counter()
                model.zero_grad(set_to_none=True)
                if i:  # the first round warms up (kernel compilation, allocator)
                    fwd.append(t1 - t0)
                    both.append(t2 - t1)
        print(f"{backend:>9}: forward {statistics.median(fwd) * 1e3:8.0f} ms   forward+backward "
              f"{statistics.median(both) * 1e3:8.0f} ms   (median of {args.repeat}; output {out.num_voxels:,} "
              f"voxels on {out.spatial_shape})")


if __name__ == "__main__":
    main()
