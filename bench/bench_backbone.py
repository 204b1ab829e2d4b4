"""Time the whole UniLION backbone and each of its modules: forward and forward+backward, with peak memory.

Data: procedural-world frames (``unilion.data.world``; 32-beam LiDAR with 10 past sweeps, about 3.5e5 points per
frame, 6 cameras rendered at the config's image width and test-time resized / cropped to its image size), one
scene per batch slot. The temporal memory is filled from each scene's frame 0; frame 1 is timed (its memory is
restored before every timed call, so each one sees the same previous frame).

Rows: ``lidar`` (LiDAR encoder), ``camera`` (camera encoder), ``temporal`` (memory fetch: alignment,
re-voxelization, Linear), ``fusion`` (concat + merge), ``backbone3d`` (UniLION 3D backbone after the merge), ``bev``
(height compression + BEV backbone), ``total`` (``UniLIONBackbone.forward`` end to end). A module's
forward+backward starts from its real inputs, detached (leaves that require grad where they are features).
Forward runs in eval mode under ``no_grad``; forward+backward in train mode. Times are medians over ``--repeat``
calls after ``--warmup``. Peak memory: CUDA ``torch.cuda.max_memory_allocated`` (absolute, and above what was
allocated before the call); CPU the peak resident set size above the one before the call (``VmHWM`` after a
``/proc/self/clear_refs`` reset) — the tables' CPU "peak" is the process's peak RSS, and memory that the allocator
had already taken from the OS and reuses does not show in the part above the start.

    python bench/bench_backbone.py                                     # CPU, tiny, batch 1, warp, LCT
    python bench/bench_backbone.py --device cuda --config paper_lc paper_lct --batch 1 2 \\
        --backend warp reference --json bench/results/backbone_gpu.json --markdown bench/results/backbone_gpu.md
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.data.augment import AugmentConfig
from unilion.data.augment_image import ImageAugConfig
from unilion.data.collate import Batch, collate
from unilion.data.dataset import DrivingDataset
from unilion.data.world import ProceduralDataset, SceneConfig
from unilion.data.world.camera import CameraConfig
from unilion.data.world.lidar import LidarConfig
from unilion.kernels import use_backend
from unilion.model.camera_encoder import CameraEncoding
from unilion.model.temporal_memory import TemporalVoxels
from unilion.model.unilion_backbone import BackboneOutput, UniLIONBackbone, normalize_inputs

MODULE_ROWS = ("lidar", "camera", "temporal", "fusion", "backbone3d", "bev")


# ------------------------------------------------------------------------------------------------ data
def world_frames(config_image_size: tuple[int, int], batch: int, sweeps: int, azimuth_steps: int,
                 first_seed: int = 0) -> tuple[Batch, Batch]:
    """Frames 0 and 1 of ``batch`` scenes (slot b: scene ``first_seed + b``), collated; images resized / cropped
    to ``config_image_size`` (H, W) from a 16:9 render of the same width."""
    height, width = config_image_size
    world = SceneConfig(num_frames=2, num_sweeps=sweeps, lidar=LidarConfig(azimuth_steps=azimuth_steps),
                        camera=CameraConfig(width, max(height, round(width * 9 / 16))))
    aug = AugmentConfig(train=False, image=ImageAugConfig(final_size=(height, width)))
    frames: list[list[Any]] = [[], []]
    for b in range(batch):
        ds = DrivingDataset(ProceduralDataset(None, "train", num_scenes=1, first_seed=first_seed + b, config=world),
                            aug)
        for k in range(2):
            frames[k].append(ds[k])
    return collate(frames[0]), collate(frames[1])


# --------------------------------------------------------------------------------------------- measures
class PeakMemory:
    """Peak memory of a block in bytes: CUDA allocator peak (absolute and above the start) or CPU peak RSS above
    the start (None where /proc/self/clear_refs cannot reset it)."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.peak: int | None = None
        self.delta: int | None = None

    @staticmethod
    def _status(field: str) -> int:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
        raise KeyError(field)

    def __enter__(self) -> PeakMemory:
        if self.cuda:
            torch.cuda.synchronize()
            self.start = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
        else:
            try:
                Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
                self.start = self._status("VmRSS")
            except OSError:
                self.start = None
        return self

    def __exit__(self, *exc: object) -> None:
        if self.cuda:
            torch.cuda.synchronize()
            self.peak = torch.cuda.max_memory_allocated()
            self.delta = self.peak - self.start
        elif self.start is not None:
            self.peak = self._status("VmHWM")
            self.delta = self.peak - self.start


def scalar_loss(out: Any) -> torch.Tensor:
    """A scalar that depends on every output feature of a step (mean of squares; + the depth loss)."""
    if isinstance(out, BackboneOutput):
        return out.bev.square().mean() + (out.depth_loss if out.depth_loss is not None else 0.0)
    if isinstance(out, CameraEncoding):
        return out.voxels.features.square().mean() + out.depth_probs.square().mean()
    if isinstance(out, TemporalVoxels):
        return out.voxels.features.square().mean()
    if isinstance(out, SparseVoxels):
        return out.features.square().mean()
    if hasattr(out, "voxels"):  # FusedVoxels
        return out.voxels.features.square().mean()
    return out.square().mean()


def measure(step: Callable[[], Any], device: torch.device, repeat: int, warmup: int, backward: bool,
            before: Callable[[], None] = lambda: None) -> tuple[float, int | None, int | None]:
    """(median seconds, peak bytes, peak bytes above the start) of ``step`` (+ backward of its loss)."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times, peaks, deltas = [], [], []
    for i in range(warmup + repeat):
        before()
        with PeakMemory(device) as mem:
            sync()
            t0 = time.perf_counter()
            if backward:
                scalar_loss(step()).backward()
            else:
                with torch.no_grad():
                    step()
            sync()
            t1 = time.perf_counter()
        if i >= warmup:
            times.append(t1 - t0)
            peaks.append(mem.peak)
            deltas.append(mem.delta)
    peak = None if None in peaks else max(peaks)
    delta = None if None in deltas else max(deltas)
    return statistics.median(times), peak, delta


def leaf(v: SparseVoxels | None) -> SparseVoxels | None:
    """Detached copy whose features require grad (a module's input in a forward+backward timing)."""
    if v is None:
        return None
    return v.replace(features=v.features.detach().clone().requires_grad_(True))


# ------------------------------------------------------------------------------------------------- bench
def bench_one(model: UniLIONBackbone, frames: tuple[Batch, Batch], inputs: str, device: torch.device, repeat: int,
              warmup: int, modules: bool, total: bool = True) -> list[dict[str, Any]]:
    """Rows (module, fwd/fwd+bwd ms and peak bytes, counts) for one model / batch / backend."""
    first, batch = frames
    model.reset_memory()
    model.eval()
    with torch.no_grad():
        model(first, inputs)  # fills the memory with frame 0
    slots = list(model.temporal.slots) if model.temporal is not None else []

    def restore() -> None:  # ``forward`` overwrites the memory with frame 1; put frame 0 back
        if model.temporal is not None:
            model.temporal.slots = list(slots)

    with torch.no_grad():  # each module's input (the module path of ``forward``, which only reads the memory)
        restore()
        lidar = model.encode_lidar(batch)
        camera = model.encode_camera(batch).voxels if "C" in inputs else None
        temporal = model.fetch_temporal(batch).voxels if "T" in inputs else None
        merged = model.fuse(lidar, camera, temporal)
        fused = merged.voxels
        voxels3d = model.backbone3d.forward_merged(fused)
    counts = {**merged.counts, "points": int(batch.points.shape[0]), "out_voxels": voxels3d.num_voxels}

    steps: dict[str, Callable[[], Any]] = {}
    if modules:
        steps["lidar"] = lambda: model.encode_lidar(batch)
        if "C" in inputs:
            steps["camera"] = lambda: model.encode_camera(batch)
        if "T" in inputs:
            steps["temporal"] = lambda: model.fetch_temporal(batch)
        steps["fusion"] = lambda: model.fuse(leaf(lidar), leaf(camera), leaf(temporal))
        steps["backbone3d"] = lambda: model.backbone3d.forward_merged(leaf(fused))
        steps["bev"] = lambda: model.bev_feature(leaf(voxels3d))
    if total:
        steps["total"] = lambda: model(batch, inputs)

    rows = []
    for name, step in steps.items():
        row: dict[str, Any] = {"module": name}
        for key, backward in (("fwd", False), ("fwdbwd", True)):
            model.train(backward)
            seconds, peak, delta = measure(step, device, repeat, warmup, backward, restore)
            model.zero_grad(set_to_none=True)
            row[f"{key}_ms"] = seconds * 1e3
            row[f"{key}_peak_mb"] = None if peak is None else peak / 2 ** 20
            row[f"{key}_delta_mb"] = None if delta is None else delta / 2 ** 20
        rows.append(row)
    for row in rows:
        row["counts"] = counts
    model.reset_memory()
    return rows


def fmt(value: float | None, digits: int = 0) -> str:
    return "–" if value is None else f"{value:,.{digits}f}"


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    lines = ["| config | inputs | batch | backend | module | forward ms | fwd+bwd ms | forward peak MB | "
             "fwd+bwd peak MB (above start) |", "|" + " --- |" * 9]
    for r in rows:
        config = r["config"] + (" (checkpointed)" if r.get("checkpoint") else "")
        lines.append(f"| {config} | {r['inputs']} | {r['batch']} | {r['backend']} | {r['module']} | "
                     f"{fmt(r['fwd_ms'])} | {fmt(r['fwdbwd_ms'])} | {fmt(r['fwd_peak_mb'])} | "
                     f"{fmt(r['fwdbwd_peak_mb'])} ({fmt(r['fwdbwd_delta_mb'])}) |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--config", nargs="+", default=["tiny"], help="config names or YAML paths")
    parser.add_argument("--batch", nargs="+", type=int, default=[1])
    parser.add_argument("--backend", nargs="+", default=["warp"], help="warp | taichi | reference")
    parser.add_argument("--inputs", default=None, help="L, LT, LC or LCT (default: every branch the config has)")
    parser.add_argument("--repeat", type=int, default=None, help="timed calls (default 3 on the CPU, 10 on CUDA)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--sweeps", type=int, default=10, help="past LiDAR sweeps per frame (0-10)")
    parser.add_argument("--azimuth-steps", type=int, default=1084, help="LiDAR firings per revolution")
    parser.add_argument("--no-modules", action="store_true", help="time only the whole backbone")
    parser.add_argument("--no-total", action="store_true", help="time only the modules, not the whole backbone")
    parser.add_argument("--checkpoint", action=argparse.BooleanOptionalAction, default=None,
                        help="activation checkpointing per 3D-backbone block on / off (UniLIONBackbone.checkpoint_blocks;"
                             " default: as the config's backbone3d.checkpoint_blocks)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    parser.add_argument("--markdown", type=Path, default=None, help="write the table here")
    args = parser.parse_args(argv)
    if args.no_modules and args.no_total:
        parser.error("--no-modules and --no-total leave nothing to time")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    repeat = args.repeat if args.repeat is not None else (10 if device.type == "cuda" else 3)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    print(f"device: {card}; torch {torch.__version__}", flush=True)

    rows: list[dict[str, Any]] = []
    for config in args.config:
        torch.manual_seed(args.seed)
        model = UniLIONBackbone.from_config(config, checkpoint_blocks=args.checkpoint).to(device)
        inputs = model.check_inputs(normalize_inputs(args.inputs) if args.inputs else None)
        params = sum(p.numel() for p in model.parameters())
        print(f"{model.config.name}: {params:,} parameters, inputs {inputs}, grid {model.config.grid.spatial_shape}, "
              f"BEV ({model.out_channels}, {model.bev_shape[0]}, {model.bev_shape[1]})", flush=True)
        for batch_size in args.batch:
            frames = world_frames(model.config.camera.image_size, batch_size, args.sweeps, args.azimuth_steps)
            frames = (frames[0].to(device), frames[1].to(device))
            for backend in args.backend:
                with use_backend(backend):
                    found = bench_one(model, frames, inputs, device, repeat, args.warmup, not args.no_modules,
                                      not args.no_total)
                for row in found:
                    row.update(config=model.config.name, inputs=inputs, batch=batch_size, backend=backend, device=card,
                               repeat=repeat, checkpoint=model.checkpoint_blocks)
                print(markdown(found), flush=True)
                print(f"counts: {found[0]['counts']}", flush=True)
                rows.extend(found)
        del model
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print("\n" + markdown(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"device": card, "date": time.strftime("%Y-%m-%d"), "argv": sys.argv[1:],
                                         "rows": rows}, indent=1))
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        command = " ".join(["python bench/bench_backbone.py", *(argv if argv is not None else sys.argv[1:])])
        args.markdown.write_text(f"# UniLION backbone on {card}, {time.strftime('%Y-%m-%d')}\n\n`{command}`\n\n"
                                 f"{markdown(rows)}\n\ncounts: {rows[0]['counts']}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
