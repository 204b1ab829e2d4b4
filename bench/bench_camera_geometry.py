"""Host time of the camera geometry ahead of the lift and the depth projection: median / min us a call.

    python bench/bench_camera_geometry.py [--device cuda] [--batches 1 2] [--calls 2000] [--dtype float64]

``lift``: check_bev_aug + check_cameras + lift_params (camera_lift's preamble); ``projection``: check_cameras
(need_cam2ego_inverse) + projection_params (project_points_to_cameras'). The cameras are bench_camera_lift's
(6 cameras, float64, resize + crop image augmentation, identity BEV augmentation); ``none`` passes no
augmentation (img_aug_rot / img_aug_trans / bev_aug None). CPU float64 tensors are read in place; other dtypes,
or CUDA tensors, take the one concatenated device-to-host copy (on CUDA: the call's one synchronisation).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from bench_camera_lift import cameras
from unilion.autograd import camera_geometry as geometry


def cases(batch: int, device: torch.device, dtype: torch.dtype) -> dict[str, Callable[[], torch.Tensor]]:
    """{"lift, aug": ..., "lift, none": ..., "projection, aug": ..., "projection, none": ...} for one batch."""
    cams = {key: value.to(dtype) for key, value in cameras(batch, str(device)).items()}
    out = {}
    for label, aug in (("aug", True), ("none", False)):
        rot, trans, bev = (cams["img_aug_rot"], cams["img_aug_trans"], cams["bev_aug"]) if aug else (None,) * 3

        def lift(rot=rot, trans=trans, bev=bev) -> torch.Tensor:
            bev = geometry.check_bev_aug(bev, batch, device)
            checked = geometry.check_cameras(cams["cam2ego"], cams["intrinsics"], rot, trans, device, batch,
                                             cams["cam2ego"].shape[1], bev_aug=bev)
            return geometry.lift_params(checked, device)

        def projection(rot=rot, trans=trans) -> torch.Tensor:
            checked = geometry.check_cameras(cams["cam2ego"], cams["intrinsics"], rot, trans, device,
                                             need_cam2ego_inverse=True)
            return geometry.projection_params(checked, device)

        out[f"lift, {label}"], out[f"projection, {label}"] = lift, projection
    return out


def time_us(fn: Callable[[], torch.Tensor], calls: int, device: torch.device) -> tuple[float, float]:
    """(median, min) us of ``calls`` calls after a warm-up, each synchronised on CUDA."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(max(calls // 10, 20)):
        fn()
    sync()
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    args = parser.parse_args()
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    print(f"device {device}, {args.dtype}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    for batch in args.batches:
        for name, fn in cases(batch, device, dtype).items():
            median, low = time_us(fn, args.calls, device)
            print(f"batch {batch}  {name:17s} median {median:7.1f} us   min {low:7.1f} us")


if __name__ == "__main__":
    main()
