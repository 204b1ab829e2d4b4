"""Ground-truth database sampling ("copy-paste", mmdet3d's ObjectSample with DataBaseSampler), LiDAR only.

A database holds, per detection class, objects cut out of training samples: the box (in its own sample's
LiDAR frame) and the points inside it (all sweeps, xyz relative to the box centre). Pasting tops each class
up to a target count per frame with random entries placed where they were recorded, drops candidates whose
BEV footprint overlaps an existing or already accepted box, removes the frame's points inside the accepted
boxes and adds the entries' points. Pasted objects have no track: future masks are False, instance ids are
``PASTED_ID_BASE + entry`` (distinct from the source's). Off by default; it breaks image consistency, so use
it for LiDAR-only training stages.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .boxes import box_corners, points_in_boxes
from .classes import DETECTION_CLASSES
from .schema import FUTURE_STEPS, Sample

PASTED_ID_BASE = 1 << 40

DEFAULT_SAMPLE_GROUPS: dict[str, int] = {
    "car": 2, "truck": 3, "construction_vehicle": 7, "bus": 4, "trailer": 6, "barrier": 2,
    "motorcycle": 6, "bicycle": 6, "pedestrian": 2, "traffic_cone": 2,
}
"""Target objects per class per frame (mmdet3d CenterPoint nuScenes ``db_sampler.sample_groups``)."""


@dataclass(frozen=True)
class GtSamplingConfig:
    """sample_groups: class → target count per frame; min_points: entries with fewer points are not used."""

    sample_groups: Mapping[str, int] = field(default_factory=lambda: dict(DEFAULT_SAMPLE_GROUPS))
    min_points: int = 5


@dataclass
class GtDatabase:
    """Cut-out objects: boxes float32 [E, 9], labels int64 [E], points float32 [ΣK, 5] (xyz relative to
    the box centre), offsets int64 [E + 1] (entry e's points are ``points[offsets[e]:offsets[e+1]]``)."""

    boxes: np.ndarray
    labels: np.ndarray
    points: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    def entry_points(self, e: int) -> np.ndarray:
        """float32 [K, 5] points of entry e, xyz relative to its box centre."""
        return self.points[self.offsets[e]:self.offsets[e + 1]]

    @classmethod
    def build(cls, samples: Iterable[Sample]) -> GtDatabase:
        """Cut every object out of ``samples`` (points of all sweeps inside its box)."""
        boxes, labels, chunks, counts = [], [], [], []
        for sample in samples:
            if not len(sample.boxes):
                continue
            inside = points_in_boxes(sample.points, sample.boxes)
            for m in range(len(sample.boxes)):
                pts = sample.points[inside[:, m]].copy()
                pts[:, :3] -= sample.boxes[m, :3]
                boxes.append(sample.boxes[m])
                labels.append(sample.labels[m])
                chunks.append(pts)
                counts.append(len(pts))
        offsets = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)
        return cls(np.asarray(boxes, np.float32).reshape(-1, 9), np.asarray(labels, np.int64),
                   np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((0, 5), np.float32),
                   offsets)

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, boxes=self.boxes, labels=self.labels, points=self.points, offsets=self.offsets)

    @classmethod
    def load(cls, path: str | Path) -> GtDatabase:
        with np.load(path) as z:
            return cls(z["boxes"], z["labels"], z["points"], z["offsets"])


def bev_overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """bool [N, M]: BEV footprints of boxes ``a`` [N, ≥7] and ``b`` [M, ≥7] intersect (separating axes)."""
    ca = box_corners(a)[:, [0, 1, 3, 2], :2]  # [N, 4, 2] in order around the rectangle (z = -h/2 face)
    cb = box_corners(b)[:, [0, 1, 3, 2], :2]
    if not len(ca) or not len(cb):
        return np.zeros((len(ca), len(cb)), dtype=bool)

    def axes(c: np.ndarray) -> np.ndarray:  # [K, 2, 2] the two edge normals
        e = np.stack([c[:, 1] - c[:, 0], c[:, 3] - c[:, 0]], axis=1)
        return np.stack([-e[..., 1], e[..., 0]], axis=-1)

    all_axes = np.concatenate([np.broadcast_to(axes(ca)[:, None], (len(ca), len(cb), 2, 2)),
                               np.broadcast_to(axes(cb)[None], (len(ca), len(cb), 2, 2))], axis=2)  # [N, M, 4, 2]
    pa = np.einsum("nmkd,npd->nmkp", all_axes, ca)  # projections of a's corners
    pb = np.einsum("nmkd,mpd->nmkp", all_axes, cb)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


def paste_objects(sample: Sample, database: GtDatabase, config: GtSamplingConfig,
                  rng: np.random.Generator) -> Sample:
    """``sample`` with database objects pasted in (see the module docstring)."""
    counts = np.array([database.offsets[e + 1] - database.offsets[e] for e in range(len(database))])
    candidates = []
    for name, target in config.sample_groups.items():
        label = DETECTION_CLASSES.index(name)
        need = int(target) - int((sample.labels == label).sum())
        pool = np.flatnonzero((database.labels == label) & (counts >= config.min_points))
        if need > 0 and len(pool):
            candidates.extend(rng.choice(pool, size=min(need, len(pool)), replace=False).tolist())
    if not candidates:
        return sample
    cand_boxes = database.boxes[candidates]
    accepted: list[int] = []
    existing = sample.boxes
    for i, e in enumerate(candidates):
        placed = np.concatenate([existing, database.boxes[[candidates[j] for j in accepted]]])
        if not bev_overlaps(cand_boxes[i:i + 1], placed).any():
            accepted.append(i)
    if not accepted:
        return sample
    entries = [candidates[i] for i in accepted]
    new_boxes = database.boxes[entries]
    keep = ~points_in_boxes(sample.points, new_boxes).any(axis=1)
    pasted = []
    for e, box in zip(entries, new_boxes):
        pts = database.entry_points(e).copy()
        pts[:, :3] += box[:3]
        pasted.append(pts)
    n = len(entries)
    return dataclasses.replace(
        sample,
        points=np.concatenate([sample.points[keep], *pasted]).astype(np.float32),
        boxes=np.concatenate([sample.boxes, new_boxes]).astype(np.float32),
        labels=np.concatenate([sample.labels, database.labels[entries]]),
        instance_ids=np.concatenate([sample.instance_ids, PASTED_ID_BASE + np.asarray(entries, np.int64)]),
        num_lidar_points=np.concatenate([sample.num_lidar_points,
                                         [int((p[:, 4] == 0).sum()) for p in pasted]]).astype(np.int64),
        agent_future=np.concatenate([sample.agent_future, np.zeros((n, FUTURE_STEPS, 2), np.float32)]),
        agent_future_mask=np.concatenate([sample.agent_future_mask, np.zeros((n, FUTURE_STEPS), bool)]))
