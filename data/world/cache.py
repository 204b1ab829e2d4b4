"""On-disk cache of rendered scenes; reading a frame back gives a Sample bit-identical to the fresh one.

Layout under ``root`` (every file is written to a temporary name and moved into place with ``os.replace``;
a scene is complete once its ``scene.json`` exists)::

    index.json                       {"format", "scenes": {scene_id: {"split", "num_frames"}}} (a listing;
                                     scene.json files are authoritative)
    <scene_id>/scene.json            {"format", "scene_id", "config", "classes" (the detection class names
                                     ``labels`` index; optional, default ``DETECTION_CLASSES``), "frames":
                                     [{"frame_index", "timestamp", "sample_token", "prev_token", "next_token",
                                     "command", "sweep_chunks"}]}
    <scene_id>/<kkk>.npz             frame k: every array field of Sample except ``points`` and ``images``
                                     (bool masks bit-packed as ``<name>__bits`` + original shape ``<name>__shape``;
                                     absent optional fields omitted), ``frame_sweeps`` int64 [S+1] (simulation
                                     steps of its sweeps, key first) and the sweeps this frame owns:
                                     ``sweep_steps`` int64 [n], ``sweep_offsets`` int64 [n+1], ``sweep_points``
                                     float32 [Σp, 4] (x, y, z, intensity in each sweep's own LiDAR frame),
                                     ``sweep_lidar2global`` float64 [n, 4, 4], ``sweep_timestamps`` int64 [n] (µs)
    <scene_id>/<kkk>_<CAMERA>.png    the 6 images, 8-bit RGB

A sweep is stored once, in the first frame that uses it; frame k's ``sweep_chunks`` lists the frames whose
sweeps it needs. Points are assembled with :func:`~unilion.data.world.sweeps.assemble_points`.

Reading checks the data and raises :class:`CacheDataError` (a :class:`~unilion.data.errors.SampleDataError`)
naming the file and the sample token for a truncated or corrupt ``.npz`` (unreadable, missing arrays,
non-finite or implausible points), a missing or corrupt PNG, a non-finite pose and a class name (or label)
that is not a detection class; the assembled Sample must pass :meth:`~unilion.data.schema.Sample.validate`.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..classes import CAMERA_NAMES, DETECTION_CLASSES
from ..errors import SampleDataError
from ..schema import Sample
from .png import decode_png, encode_png
from .scene import RenderedScene
from .sweeps import Sweep, assemble_points

FORMAT = "unilion-world-cache/1"
_META = ("frame_index", "timestamp", "sample_token", "prev_token", "next_token", "command")
_PACKED = ("agent_future_mask", "map_masks", "occupancy_camera_mask", "ego_future_mask")
_POSES = ("lidar2ego", "ego2global", "cam2ego", "cam_ego2global", "sweep_lidar2global")
_NPZ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)
MAX_ABS_COORD_M = 1000.0
"""A stored sweep point beyond this (its own LiDAR frame) is corrupt (the LiDAR reaches ``max_range``)."""


class CacheDataError(SampleDataError):
    """A bad file in the cache; the message names the file and the sample token."""


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def write_scene(root: str | os.PathLike, scene: RenderedScene, config: dict, split: str = "") -> Path:
    """Write ``scene`` (rendered with ``config``, a JSON-able dict) under ``root``; returns its folder."""
    folder = Path(root) / scene.scene_id
    folder.mkdir(parents=True, exist_ok=True)
    owner: dict[int, int] = {}
    for k, steps in enumerate(scene.frame_sweeps):
        for n in steps:
            owner.setdefault(n, k)
    frames_meta = []
    for k, frame in enumerate(scene.frames):
        arrays: dict[str, np.ndarray] = {}
        for name in Sample.array_fields():
            value = getattr(frame, name)
            if name in ("points", "images") or value is None:
                continue
            if name in _PACKED:
                arrays[name + "__bits"] = np.packbits(value.ravel())
                arrays[name + "__shape"] = np.array(value.shape, np.int64)
            else:
                arrays[name] = value
        own = sorted(n for n, o in owner.items() if o == k)
        pts = [scene.sweeps[n].points for n in own]
        arrays.update(
            frame_sweeps=np.array(scene.frame_sweeps[k], np.int64), sweep_steps=np.array(own, np.int64),
            sweep_offsets=np.cumsum([0] + [p.shape[0] for p in pts]).astype(np.int64),
            sweep_points=np.concatenate(pts) if pts else np.zeros((0, 4), np.float32),
            sweep_lidar2global=np.array([scene.sweeps[n].lidar2global for n in own]).reshape(-1, 4, 4),
            sweep_timestamps=np.array([scene.sweeps[n].timestamp for n in own], np.int64))
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        _atomic_write(folder / f"{k:03d}.npz", buf.getvalue())
        for c, cam in enumerate(CAMERA_NAMES):
            _atomic_write(folder / f"{k:03d}_{cam}.png", encode_png(frame.images[c]))
        meta = {name: getattr(frame, name) for name in _META}
        meta["sweep_chunks"] = sorted({owner[n] for n in scene.frame_sweeps[k]})
        frames_meta.append(meta)
    doc = {"format": FORMAT, "scene_id": scene.scene_id, "config": config, "classes": list(DETECTION_CLASSES),
           "frames": frames_meta}
    _atomic_write(folder / "scene.json", json.dumps(doc, indent=1).encode())
    _update_index(Path(root), scene.scene_id, split, len(scene.frames))
    return folder


def _update_index(root: Path, scene_id: str, split: str, num_frames: int) -> None:
    path = root / "index.json"
    index = {"format": FORMAT, "scenes": {}}
    if path.exists():
        index = json.loads(path.read_text())
    index["scenes"][scene_id] = {"split": split, "num_frames": num_frames}
    _atomic_write(path, json.dumps(index, indent=1, sort_keys=True).encode())


def scene_meta(root: str | os.PathLike, scene_id: str) -> dict | None:
    """The parsed ``scene.json`` of a complete cached scene, or None if it is not (completely) cached."""
    path = Path(root) / scene_id / "scene.json"
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CacheDataError(f"{path}: unreadable scene index of scene {scene_id} ({e})", path) from None
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: unknown cache format {doc.get('format')!r} (expected {FORMAT!r})")
    return doc


def read_sample(root: str | os.PathLike, scene_id: str, k: int, meta: dict | None = None) -> Sample:
    """Frame ``k`` of cached scene ``scene_id`` (``meta``: its already parsed scene.json)."""
    folder = Path(root) / scene_id
    meta = meta if meta is not None else scene_meta(root, scene_id)
    if meta is None:
        raise ValueError(f"{folder}: scene {scene_id} is not in the cache")
    fm = meta["frames"][k]
    token = fm["sample_token"]
    npz = folder / f"{k:03d}.npz"
    frame, sweeps = _read_frame(folder, k, token)
    for c in fm["sweep_chunks"]:
        if c != k:
            sweeps.update(_read_frame(folder, c, token)[1])
    steps = [int(n) for n in frame.pop("frame_sweeps")]
    missing = [n for n in steps if n not in sweeps]
    if missing:
        raise CacheDataError(f"{npz}: sweeps {missing} of sample {token} are missing", npz, token)
    frame["labels"] = _labels(frame["labels"], meta, npz, token)
    images = np.stack([_read_png(folder / f"{k:03d}_{cam}.png", token) for cam in CAMERA_NAMES])
    sample = Sample(scene_id=scene_id, points=np.zeros((0, 5), np.float32), images=images,
                    map_masks=frame.pop("map_masks", None), occupancy=frame.pop("occupancy", None),
                    occupancy_camera_mask=frame.pop("occupancy_camera_mask", None),
                    **{name: fm[name] for name in _META}, **frame)
    sample.points = assemble_points([sweeps[n] for n in steps], sample.lidar2global, sample.timestamp)
    try:
        sample.validate()
    except ValueError as e:
        raise CacheDataError(f"{npz}: sample {token} is invalid: {e}", npz, token) from None
    return sample


def read_labels(root: str | os.PathLike, scene_id: str, k: int, meta: dict | None = None) -> np.ndarray:
    """int64 [M] ``labels`` of cached frame ``k`` (reads only that array)."""
    path = Path(root) / scene_id / f"{k:03d}.npz"
    meta = meta if meta is not None else scene_meta(root, scene_id)
    token = meta["frames"][k]["sample_token"] if meta is not None else f"{scene_id} frame {k}"
    try:
        with np.load(path) as z:
            labels = z["labels"]
    except _NPZ_ERRORS as e:
        raise CacheDataError(f"{path}: unreadable frame file of sample {token} ({e})", path, token) from None
    return _labels(labels, meta or {}, path, token)


def _labels(labels: np.ndarray, meta: dict, path: Path, token: str) -> np.ndarray:
    """``labels`` as indices into ``DETECTION_CLASSES`` (mapped through the scene's class names if they differ)."""
    names = meta.get("classes", list(DETECTION_CLASSES))
    labels = np.asarray(labels)
    if labels.size and (labels.dtype.kind not in "iu" or labels.min() < 0 or labels.max() >= len(names)):
        raise CacheDataError(f"{path}: labels of sample {token} are not indices of its {len(names)} class names",
                             path, token)
    unknown = sorted({names[i] for i in labels.tolist()} - set(DETECTION_CLASSES))
    if unknown:
        raise CacheDataError(f"{path}: unknown class name(s) {unknown} in sample {token}", path, token)
    if list(names) == list(DETECTION_CLASSES):
        return labels.astype(np.int64)
    table = np.array([DETECTION_CLASSES.index(n) if n in DETECTION_CLASSES else -1 for n in names], np.int64)
    return table[labels]


def _read_frame(folder: Path, k: int, token: str) -> tuple[dict[str, np.ndarray], dict[int, Sweep]]:
    path = folder / f"{k:03d}.npz"
    try:
        with np.load(path) as z:
            data = {name: z[name] for name in z.files}
        for name in _PACKED:
            if name + "__bits" in data:
                shape = tuple(int(v) for v in data.pop(name + "__shape"))
                bits = data.pop(name + "__bits")
                data[name] = np.unpackbits(bits, count=int(np.prod(shape))).astype(bool).reshape(shape)
        steps, offsets = data.pop("sweep_steps"), data.pop("sweep_offsets")
        points, poses = data.pop("sweep_points"), data.pop("sweep_lidar2global")
        times = data.pop("sweep_timestamps")
        sweeps = {int(n): Sweep(points=points[offsets[i]:offsets[i + 1]], lidar2global=poses[i],
                                timestamp=int(times[i])) for i, n in enumerate(steps)}
    except (*_NPZ_ERRORS, IndexError, TypeError) as e:
        raise CacheDataError(f"{path}: unreadable frame file of sample {token} ({type(e).__name__}: {e})",
                             path, token) from None
    for name in _POSES:
        value = poses if name == "sweep_lidar2global" else data.get(name)
        if value is not None and not np.isfinite(value).all():
            raise CacheDataError(f"{path}: pose {name} of sample {token} contains NaN or Inf", path, token)
    if points.ndim != 2 or points.shape[1] != 4 or not np.isfinite(points).all() \
            or (np.abs(points[:, :3]) > MAX_ABS_COORD_M).any():
        raise CacheDataError(f"{path}: corrupt LiDAR points of sample {token} (non-finite, implausible or "
                             f"shape {points.shape})", path, token)
    return data, sweeps


def _read_png(path: Path, token: str) -> np.ndarray:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CacheDataError(f"{path}: missing image of sample {token} ({e.strerror})", path, token) from None
    try:
        return decode_png(data, str(path))
    except ValueError as e:
        raise CacheDataError(f"{e} (sample {token})", path, token) from None


def read_scene(root: str | os.PathLike, scene_id: str) -> list[Sample]:
    """All frames of cached scene ``scene_id``."""
    meta = scene_meta(root, scene_id)
    if meta is None:
        raise ValueError(f"{Path(root) / scene_id}: scene {scene_id} is not in the cache")
    return [read_sample(root, scene_id, k, meta) for k in range(len(meta["frames"]))]
