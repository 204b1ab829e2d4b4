"""Benchmark the procedural world's renderer per backend: one key frame, a full scene, and where the time goes.

    python bench/bench_world_render.py                     # numpy and warp, 3 rounds, markdown table
    python bench/bench_world_render.py --rounds 5 --json out.json

Timed through the entry point users hit: a scene is ``ProceduralDataset(None, config=...)`` items 0..F-1 (the
in-memory path: ``render_scene`` once, then every key frame's point cloud assembled), one key frame is the
same with ``num_frames=1`` (its 10 past sweeps included). Default ``SceneConfig``: 40 key frames, 10 sweeps,
32-beam LiDAR, 6 cameras at 352x192. The backends take turns within each round (numpy, warp, numpy, ...), so
the load of other jobs on a shared machine falls on each alike; medians over rounds. Before timing, each
backend renders a 1-frame scene once (Warp compiles or loads its kernels then).

Per part (seconds of the scene): ``cameras`` (``render_cameras``: pair search, ray cast, shading), ``lidar``
(``render_sweep``: pair search, ray cast, noise, intensity), ``ground truth`` (boxes, futures, map, occupancy,
camera visibility, points in boxes), ``assemble`` (key-frame point clouds from sweeps) and ``other`` (town,
agents, traffic simulation, poses: the rest). Parts are measured by wrapping those functions of
``unilion.data.world.scene``'s namespace for the run. Backend ``default`` uses ``SceneConfig()``'s renderer
(also on code without a ``renderer`` field, to time an older checkout).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import statistics
import time
from collections.abc import Callable, Iterator

from unilion.data.world import ground_truth as gt
from unilion.data.world import scene as scene_module
from unilion.data.world.scene import SceneConfig
from unilion.data.world.source import ProceduralDataset

PARTS = ("cameras", "lidar", "ground truth", "assemble", "other")
_TIMED = {"render_cameras": "cameras", "render_sweep": "lidar", "assemble_points": "assemble"}
_GROUND_TRUTH = ("boxes_in_frame", "displacement_future", "ego_future", "count_points_in_boxes", "map_masks",
                 "occupancy")


@contextlib.contextmanager
def part_timers(totals: dict[str, float]) -> Iterator[None]:
    """Add the seconds spent in each part's functions to ``totals`` while inside (wraps the scene module's
    names and the ground-truth functions, restores them on exit)."""
    saved: list[tuple[object, str, object]] = []

    def wrap(owner: object, name: str, part: str) -> None:
        fn = getattr(owner, name)

        def timed(*args: object, **kwargs: object) -> object:
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                totals[part] = totals.get(part, 0.0) + time.perf_counter() - t

        saved.append((owner, name, fn))
        setattr(owner, name, timed)

    for name, part in _TIMED.items():
        wrap(scene_module, name, part)
    for name in _GROUND_TRUTH:
        wrap(gt, name, "ground truth")
    wrap(gt.CameraVisibility, "__init__", "ground truth")
    wrap(gt.CameraVisibility, "__call__", "ground truth")
    try:
        yield
    finally:
        for owner, name, fn in reversed(saved):
            setattr(owner, name, fn)


def config_of(backend: str, num_frames: int) -> SceneConfig:
    """The default SceneConfig with ``num_frames`` key frames, rendered by ``backend``."""
    if backend == "default":
        return SceneConfig(num_frames=num_frames)
    return SceneConfig(num_frames=num_frames, renderer=backend)


def time_scene(config: SceneConfig, seed: int) -> dict[str, float]:
    """Seconds: ``total`` for every item of a one-scene in-memory ProceduralDataset, and per part."""
    totals: dict[str, float] = {}
    with part_timers(totals):
        t = time.perf_counter()
        dataset = ProceduralDataset(None, "train", num_scenes=1, config=config, first_seed=seed)
        for i in range(len(dataset)):
            dataset[i]
        total = time.perf_counter() - t
    out = {"total": total, **{p: totals.get(p, 0.0) for p in PARTS[:-1]}}
    out["other"] = total - sum(out[p] for p in PARTS[:-1])
    return out


def measure(backends: list[str], frames: int, rounds: int, seed: int,
            log: Callable[[str], None]) -> dict[str, dict[str, list[dict[str, float]]]]:
    """Per backend, per workload ('frame', 'scene'): one timing dict per round."""
    for backend in backends:  # warm-up: imports, Warp kernel compile / load
        time_scene(config_of(backend, 1), seed)
    runs: dict[str, dict[str, list[dict[str, float]]]] = {b: {"frame": [], "scene": []} for b in backends}
    for r in range(rounds):
        for backend in backends:
            for workload, n in (("frame", 1), ("scene", frames)):
                runs[backend][workload].append(time_scene(config_of(backend, n), seed + r))
            log(f"round {r + 1}/{rounds} {backend}: frame {runs[backend]['frame'][-1]['total']:.2f} s, "
                f"scene {runs[backend]['scene'][-1]['total']:.2f} s")
    return runs


def medians(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def markdown(runs: dict[str, dict[str, list[dict[str, float]]]], frames: int, load: str) -> str:
    """The table: medians per backend and workload, parts, and the speed-up over the first backend."""
    head = "| workload | backend | median s | min s | " + " | ".join(f"{p} s" for p in PARTS) + " | vs " \
        + next(iter(runs)) + " |"
    lines = [f"load average (1, 5, 15 min) at the end: {load}", "", head,
             "|" + "---|" * (head.count("|") - 1)]
    first = next(iter(runs))
    for workload, label in (("frame", "1 key frame (+10 sweeps)"), ("scene", f"{frames}-frame scene")):
        base = medians(runs[first][workload])["total"]
        for backend, by_workload in runs.items():
            m = medians(by_workload[workload])
            lo = min(r["total"] for r in by_workload[workload])
            parts = " | ".join(f"{m[p]:.2f}" for p in PARTS)
            lines.append(f"| {label} | {backend} | {m['total']:.2f} | {lo:.2f} | {parts} | "
                         f"{base / m['total']:.2f}x |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backends", nargs="+", default=["numpy", "warp"])
    parser.add_argument("--frames", type=int, default=40, help="key frames of the scene workload")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="round r renders scene seed + r")
    parser.add_argument("--json", metavar="PATH", help="also write the raw timings as JSON")
    args = parser.parse_args()
    runs = measure(args.backends, args.frames, args.rounds, args.seed, lambda line: print(line, flush=True))
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print()
    print(markdown(runs, args.frames, load))
    if args.json:
        doc = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "cpu_count": os.cpu_count(), "load_average": os.getloadavg(), "frames": args.frames,
               "rounds": args.rounds, "seed": args.seed,
               "config": dataclasses.asdict(SceneConfig(num_frames=args.frames)), "runs": runs}
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main()
