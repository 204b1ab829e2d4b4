"""Host time of the Warp backends' calls on tiny inputs, replayed Warp launches on and off, interleaved in one process.

    python bench/host_ab.py [--device cuda] [--rounds 15] [--calls 20]

The GPU passes of subm, the lift and the small voxel ops are bound by the host (bench/RESULTS.md). Their host-side
Python is the same code on the CPU, so tiny inputs time it on either device; on CUDA each call ends with a
synchronisation, so the time is the call's wall time. Each round times every case with
``warp_runtime.REPLAY_LAUNCHES`` off, then on. On the CPU, the subm case runs the gathered driver (the CUDA path)
with the Warp row kernels. Median / min microseconds a call over the rounds.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from unilion.autograd import camera_lift, kernel_map, scatter_reduce, subm_conv3d, use_backend, voxelize
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.kernels import warp_runtime
from unilion.kernels.subm_conv import reference, warp as subm_warp

RANGE, VOXEL = (-6.0, -6.0, -1.0, 6.0, 6.0, 1.0), (0.5, 0.5, 0.5)


def subm_case(device: torch.device) -> Callable[[], None]:
    """fwd+bwd of a 16 -> 16 submanifold convolution over 300 voxels (the kernel map cached)."""
    gen = torch.Generator().manual_seed(0)
    flat = torch.randperm(24 * 24 * 4, generator=gen)[:300]
    coords = torch.stack((torch.zeros_like(flat), flat // 576, flat // 24 % 24, flat % 24), 1).int().to(device)
    voxels = SparseVoxels(torch.randn(300, 16, generator=gen).to(device), coords, (4, 24, 24), 1)
    weight = torch.randn(3, 3, 3, 16, 16, generator=gen).to(device).requires_grad_()
    features = voxels.features.clone().requires_grad_()
    grad = torch.randn(300, 16, generator=gen).to(device)
    kmap = kernel_map(voxels, 3, indice_key="host_ab")
    if device.type == "cuda":
        return lambda: torch.autograd.grad(subm_conv3d(features, kmap, weight), (features, weight), grad)
    rows = (subm_warp.warp_gather, subm_warp.warp_sum_pairs)
    flat_weight = weight.detach().reshape(27, 16, 16)
    rulebook = kmap.rulebook

    def gathered() -> None:  # the CUDA driver, run on the CPU
        out = reference.gathered_forward(features.detach(), flat_weight, None, rulebook, *rows)
        reference.gathered_backward(grad, features.detach(), flat_weight, rulebook, True, True, *rows)
        del out

    return gathered


def cases(device: torch.device) -> dict[str, Callable[[], None]]:
    gen = torch.Generator().manual_seed(1)
    points = (torch.rand(500, 4, generator=gen) * 12 - 6).to(device)
    batch_idx = torch.zeros(500, dtype=torch.int64, device=device)
    src = torch.randn(500, 16, generator=gen).to(device).requires_grad_()
    index = torch.randint(0, 50, (500,), generator=gen).to(device)
    seg_grad = torch.randn(50, 16, generator=gen).to(device)
    probs = torch.randn(1, 1, 8, 4, 6, generator=gen).softmax(2).to(device).requires_grad_()
    feats = torch.randn(1, 1, 16, 4, 6, generator=gen).to(device).requires_grad_()
    cam2ego = torch.eye(4, dtype=torch.float64).expand(1, 1, 4, 4).to(device)
    intrinsics = torch.tensor(((20.0, 0, 24), (0, 20.0, 16), (0, 0, 1)), dtype=torch.float64).expand(1, 1, 3, 3)
    intrinsics = intrinsics.to(device)

    def lift() -> None:
        out = camera_lift(probs, feats, cam2ego, intrinsics, None, None, None, depth_bins=(1.0, 5.0, 0.5),
                          point_range=(-6.0, -6.0, -1.0, 6.0, 6.0, 6.0), voxel_size=VOXEL)
        if out.num_voxels:
            torch.autograd.grad(out.features.sum(), (probs, feats))

    return {
        "subm fwd+bwd, 300 voxels, 16 -> 16, float32": subm_case(device),
        "scatter_reduce mean fwd+bwd, 500 x 16 -> 50": lambda: torch.autograd.grad(
            scatter_reduce(src, index, 50, "mean"), src, seg_grad),
        "scatter_reduce max fwd+bwd, 500 x 16 -> 50": lambda: torch.autograd.grad(
            scatter_reduce(src, index, 50, "max"), src, seg_grad),
        "voxelize, 500 points": lambda: voxelize(points, batch_idx, RANGE, VOXEL),
        "camera_lift fwd+bwd, 1 camera 4x6, 8 bins, k 4": lift,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--calls", type=int, default=20, help="calls a round (the median of a round's calls is kept)")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    with use_backend("warp"):
        calls = cases(device)
        samples: dict[tuple[str, bool], list[float]] = {(n, r): [] for n in calls for r in (False, True)}
        for replay in (False, True):  # compile, load, record
            warp_runtime.REPLAY_LAUNCHES = replay
            for fn in calls.values():
                fn()
        for _ in range(args.rounds):
            for replay in (False, True):
                warp_runtime.REPLAY_LAUNCHES = replay
                for name, fn in calls.items():
                    times = []
                    for _ in range(args.calls):
                        sync()
                        start = time.perf_counter()
                        fn()
                        sync()
                        times.append(time.perf_counter() - start)
                    samples[(name, replay)].append(statistics.median(times) * 1e6)
    print(f"host time a call, {card}, torch {torch.__version__}; {args.rounds} rounds x {args.calls} calls "
          f"(median / min us over the rounds)")
    print("| call (tiny input) | direct wp.launch | replayed launches | ratio |")
    print("|---|---|---|---|")
    for name in calls:
        off, on = samples[(name, False)], samples[(name, True)]
        print(f"| {name} | {statistics.median(off):,.0f} / {min(off):,.0f} | {statistics.median(on):,.0f} / "
              f"{min(on):,.0f} | {statistics.median(off) / statistics.median(on):.2f}x |")


if __name__ == "__main__":
    main()
