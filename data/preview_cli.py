"""``unilion data preview``: pick a frame of the procedural world or of nuScenes and write its preview PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

from .schema import MAX_SWEEPS, Sample


def add_preview_command(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``preview`` to the ``unilion data`` sub-commands."""
    from .world.camera import CameraConfig
    from .world.scene import SceneConfig

    p = commands.add_parser(
        "preview", help="write a PNG of one frame (BEV + the six cameras)",
        description="Write a PNG of one frame: BEV with LiDAR points, boxes (class colours, velocity arrows), "
                    "map masks and the ego future, beside the six camera images with the boxes projected.")
    p.add_argument("--source", choices=("procedural", "nuscenes"), default="procedural",
                   help="procedural: the built-in world (default); nuscenes: a nuScenes data root")
    p.add_argument("--scene", type=int, default=0, help="scene number (procedural: within the split, from --seed; "
                                                        "nuScenes: in the scenes sorted by name) (default 0)")
    p.add_argument("--frame", type=int, default=0, help="key frame within the scene (default 0)")
    p.add_argument("--num-sweeps", type=int, default=MAX_SWEEPS, help=f"past LiDAR sweeps (default {MAX_SWEEPS})")
    world = p.add_argument_group("procedural world")
    world.add_argument("--split", choices=("train", "val"), default="train")
    world.add_argument("--seed", type=int, default=0, help="first scene seed of the split (default 0)")
    world.add_argument("--num-frames", type=int, default=SceneConfig.num_frames,
                       help=f"frames of the scene (default {SceneConfig.num_frames}, as the dataset; a shorter "
                            "scene renders faster but is a different scene)")
    world.add_argument("--camera-size", type=int, nargs=2, metavar=("W", "H"),
                       default=(CameraConfig.width, CameraConfig.height), help="rendered image size")
    nus = p.add_argument_group("nuScenes")
    nus.add_argument("--dataroot", help="nuScenes data root (with --source nuscenes)")
    nus.add_argument("--version", default="v1.0-mini", help="table folder (default v1.0-mini)")
    nus.add_argument("--scene-name", help="scene by name (instead of --scene), e.g. scene-0061")
    pic = p.add_argument_group("picture")
    pic.add_argument("--bev-size", type=int, default=800, help="BEV panel side in pixels (default 800)")
    pic.add_argument("--bev-range", type=float, default=54.0, help="BEV half-size in metres (default 54)")
    pic.add_argument("--camera-width", type=int, default=320, help="width of each camera panel (default 320)")
    pic.add_argument("--color", choices=("height", "intensity"), default="height", help="point colours")
    p.add_argument("--out", default="preview.png", help="PNG path to write (default preview.png)")
    p.set_defaults(run=lambda args: run_preview(args, p))
    return p


def load_sample(args: argparse.Namespace, parser: argparse.ArgumentParser) -> Sample:
    """The frame the options name."""
    if args.scene < 0 or args.frame < 0:
        parser.error("--scene and --frame must be >= 0")
    if not 0 <= args.num_sweeps <= MAX_SWEEPS:
        parser.error(f"--num-sweeps: expected 0..{MAX_SWEEPS}")
    if args.source == "procedural":
        from .world.camera import CameraConfig
        from .world.scene import SceneConfig
        from .world.source import ProceduralDataset

        if not 0 <= args.frame < args.num_frames:
            parser.error(f"--frame: expected 0..{args.num_frames - 1} (--num-frames {args.num_frames})")
        config = SceneConfig(num_frames=args.num_frames, num_sweeps=args.num_sweeps,
                             camera=CameraConfig(*args.camera_size))
        source = ProceduralDataset(None, args.split, num_scenes=args.scene + 1, config=config, first_seed=args.seed)
        return source[args.scene * args.num_frames + args.frame]
    from .nuscenes_loader import NuScenesSource

    if not args.dataroot:
        parser.error("--source nuscenes needs --dataroot")
    source = NuScenesSource(args.dataroot, args.version, max_sweeps=args.num_sweeps)
    infos = [source.frame_info(i) for i in range(len(source))]
    names = sorted({info.scene_id for info in infos})
    name = args.scene_name
    if name is None:
        if args.scene >= len(names):
            parser.error(f"--scene: {args.dataroot} has {len(names)} scenes")
        name = names[args.scene]
    for i, info in enumerate(infos):
        if info.scene_id == name and info.frame_index == args.frame:
            return source[i]
    parser.error(f"no frame {args.frame} of scene {name!r} in {args.dataroot}/{args.version}")
    raise AssertionError  # parser.error exits


def run_preview(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Render the preview of the chosen frame and write it to ``args.out``."""
    from .preview import render_preview
    from .world.png import encode_png

    if args.bev_size < 8 or args.camera_width < 0 or args.bev_range <= 0:
        parser.error("--bev-size must be >= 8, --camera-width >= 0, --bev-range > 0")
    sample = load_sample(args, parser)
    image = render_preview(sample, args.bev_size, args.camera_width, args.bev_range, args.color)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(encode_png(image))
    print(f"{out}: {image.shape[1]}x{image.shape[0]} px, {sample.scene_id} frame {sample.frame_index} "
          f"({len(sample.points)} points, {len(sample.boxes)} boxes)")
    return 0
