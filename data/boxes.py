"""3D box convention of ``Sample.boxes`` and converters to the other conventions in use.

A box row is ``(x, y, z, w, l, h, yaw, vx, vy)``, float32, in the key frame's LiDAR frame:

- ``x, y, z``: the box's geometric centre in metres (``z`` is the centre, NOT the bottom: nuScenes-devkit
  ``Box.center`` and the mmdet3d info files use the centre; mmdet3d's in-memory ``LiDARInstance3DBoxes``
  use the bottom centre — convert with :func:`to_mmdet3d_lidar` / :func:`center_to_bottom`);
- ``w, l, h``: size in metres across the heading, along the heading and vertical (nuScenes ``wlh`` order);
- ``yaw``: heading (the direction of ``l``) in radians, counter-clockwise from +x towards +y seen from
  above, wrapped to [-π, π) (nuScenes-devkit yaw in the sensor frame; mmdet3d ≥ 1.0 LiDAR yaw);
- ``vx, vy``: velocity over the ground in m/s, expressed in the LiDAR axes (devkit ``box_velocity``
  rotated into the frame; 0 where unknown, never NaN).
"""

from __future__ import annotations

import numpy as np

BOX_DIM = 9


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap radians to [-π, π)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def center_to_bottom(boxes: np.ndarray) -> np.ndarray:
    """Copy of ``boxes`` [M, ≥6] with z moved from the centre to the bottom face (z - h/2)."""
    out = np.array(boxes, copy=True)
    out[:, 2] -= out[:, 5] / 2
    return out


def bottom_to_center(boxes: np.ndarray) -> np.ndarray:
    """Copy of ``boxes`` [M, ≥6] with z moved from the bottom face to the centre (z + h/2)."""
    out = np.array(boxes, copy=True)
    out[:, 2] += out[:, 5] / 2
    return out


def to_mmdet3d_lidar(boxes: np.ndarray) -> np.ndarray:
    """Our [M, 9] boxes → mmdet3d ≥ 1.0 ``LiDARInstance3DBoxes`` tensor layout
    ``(x, y, z_bottom, l, w, h, yaw, vx, vy)`` (origin (0.5, 0.5, 0), ``box_dim=9``)."""
    out = center_to_bottom(boxes)
    out[:, [3, 4]] = boxes[:, [4, 3]]
    return out


def from_mmdet3d_lidar(boxes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_mmdet3d_lidar`."""
    out = np.array(boxes, copy=True)
    out[:, [3, 4]] = boxes[:, [4, 3]]
    return bottom_to_center(out)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of ``boxes`` [M, ≥7] (our convention) as float64 [M, 8, 3].

    Corner k has local signs (±l/2, ±w/2, ±h/2) with bits (k & 1 → +l, k & 2 → +w, k & 4 → +h).
    """
    b = np.asarray(boxes, dtype=np.float64)
    k = np.arange(8)
    signs = np.stack([(k & 1) * 2 - 1, ((k >> 1) & 1) * 2 - 1, ((k >> 2) & 1) * 2 - 1], axis=-1) * 0.5
    local = signs[None] * b[:, None, [4, 3, 5]]
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + b[:, None, 0]
    y = s * local[..., 0] + c * local[..., 1] + b[:, None, 1]
    z = local[..., 2] + b[:, None, 2]
    return np.stack([x, y, z], axis=-1)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """bool [P, M]: point p (first 3 columns of ``points``, same frame) lies inside box m grown by ``margin`` m."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    b = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    # box-local coordinates of every point as two [P, 2] @ [2, M] products
    along = p[:, :2] @ np.stack([c, s]) - (c * b[:, 0] + s * b[:, 1])
    across = p[:, :2] @ np.stack([-s, c]) - (-s * b[:, 0] + c * b[:, 1])
    inside = np.abs(along) <= b[:, 4] / 2 + margin
    inside &= np.abs(across) <= b[:, 3] / 2 + margin
    inside &= np.abs(p[:, 2:3] - b[:, 2]) <= b[:, 5] / 2 + margin
    return inside


def transform_boxes(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Boxes [M, 9] moved by a rigid 4×4 ``transform`` whose rotation is about z (other tilts are ignored):
    centres are transformed, yaw gains the rotation's heading, velocities are rotated. float32 [M, 9]."""
    t = np.asarray(transform, dtype=np.float64)
    b = np.asarray(boxes, dtype=np.float64)
    out = b.copy()
    out[:, :3] = b[:, :3] @ t[:3, :3].T + t[:3, 3]
    out[:, 6] = wrap_angle(b[:, 6] + np.arctan2(t[1, 0], t[0, 0]))
    out[:, 7:9] = b[:, 7:9] @ t[:2, :2].T
    return out.astype(np.float32)
