"""Range filters and point shuffling (mmdet3d's PointsRangeFilter, ObjectRangeFilter, PointShuffle).

Ranges are half-open ``[low, high)`` per axis, the convention of :func:`unilion.autograd.voxelize`, so every
point the filter keeps gets a voxel.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .schema import Sample

POINT_RANGE: tuple[float, ...] = (-54.0, -54.0, -3.0, 54.0, 54.0, 5.0)
"""Default point range (x0, y0, z0, x1, y1, z1), metres, LiDAR frame (SPEC §1)."""


def points_in_range(points: np.ndarray, point_range: Sequence[float]) -> np.ndarray:
    """bool [P]: xyz of ``points`` [P, ≥3] inside the half-open box ``point_range`` (x0, y0, z0, x1, y1, z1)."""
    low, high = np.asarray(point_range[:3]), np.asarray(point_range[3:])
    xyz = points[:, :3]
    return np.all((xyz >= low) & (xyz < high), axis=1)


def boxes_in_bev_range(boxes: np.ndarray, bev_range: Sequence[float]) -> np.ndarray:
    """bool [M]: box centre (x, y) inside the half-open rectangle (x0, y0, x1, y1); z is not checked (mmdet3d)."""
    x0, y0, x1, y1 = bev_range
    x, y = boxes[:, 0], boxes[:, 1]
    return (x >= x0) & (x < x1) & (y >= y0) & (y < y1)


def select_objects(sample: Sample, keep: np.ndarray) -> Sample:
    """``sample`` with only the objects (boxes, labels, ids, point counts, futures) where ``keep`` [M] is True."""
    return dataclasses.replace(
        sample, boxes=sample.boxes[keep], labels=sample.labels[keep], instance_ids=sample.instance_ids[keep],
        num_lidar_points=sample.num_lidar_points[keep], agent_future=sample.agent_future[keep],
        agent_future_mask=sample.agent_future_mask[keep])


def filter_range(sample: Sample, point_range: Sequence[float] | None,
                 box_range: Sequence[float] | None) -> Sample:
    """Drop points outside ``point_range`` and objects whose centre is outside ``box_range`` (None: keep)."""
    if point_range is not None:
        sample = dataclasses.replace(sample, points=sample.points[points_in_range(sample.points, point_range)])
    if box_range is not None:
        sample = select_objects(sample, boxes_in_bev_range(sample.boxes, box_range))
    return sample


def shuffle_points(sample: Sample, rng: np.random.Generator) -> Sample:
    """``sample`` with its points in a random order."""
    return dataclasses.replace(sample, points=sample.points[rng.permutation(len(sample.points))])
