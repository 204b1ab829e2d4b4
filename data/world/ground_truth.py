"""Ground truth of a key frame, computed from the world's state: boxes with velocities, agent and ego futures,
BEV map masks, occupancy and its camera visibility."""

from __future__ import annotations

import numpy as np

from ..boxes import points_in_boxes, transform_boxes
from ..classes import OCC_CLASSES, OCC_FREE
from ..grids import MAP_GRID, OCC_GRID
from ..schema import FUTURE_STEPS
from .poses import rigid_inverse
from .prisms import Prisms
from .town import CARPARK, GRASS, ROAD, WALK, Town

SURFACE_TO_OCC = np.zeros(4, np.uint8)
"""Ground surface code → occupancy class of the ground layer."""
for _code, _name in ((ROAD, "driveable_surface"), (CARPARK, "driveable_surface"), (WALK, "sidewalk"),
                     (GRASS, "terrain")):
    SURFACE_TO_OCC[_code] = OCC_CLASSES.index(_name)
VISIBILITY_TOLERANCE = 0.3  # m of depth a voxel centre may lie behind the first surface and still count as seen


def boxes_in_frame(center: np.ndarray, yaw: np.ndarray, velocity: np.ndarray, size: np.ndarray,
                   lidar2global: np.ndarray) -> np.ndarray:
    """Boxes float32 [M, 9] in the LiDAR frame of ``lidar2global`` from global centres [M, 2] (objects stand on
    the ground), headings [M], velocities [M, 2] and sizes [M, 3] (w, l, h)."""
    b = np.zeros((center.shape[0], 9))
    b[:, :2] = center
    b[:, 2] = size[:, 2] / 2
    b[:, 3:6] = size
    b[:, 6] = yaw
    b[:, 7:9] = velocity
    return transform_boxes(b, rigid_inverse(lidar2global))


def displacement_future(center: np.ndarray, n: int, step: int, last: int, lidar2global: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Future xy displacements float32 [M, 6, 2] in the LiDAR frame and mask [M, 6] of tracks ``center``
    [N, M, 2] (global) from step ``n``, at steps n + step·k (k = 1..6), known up to step ``last``."""
    k = n + step * np.arange(1, FUTURE_STEPS + 1)
    mask = k <= last
    fut = np.zeros((center.shape[1], FUTURE_STEPS, 2))
    d = center[k[mask]] - center[n][None]                  # [K, M, 2]
    fut[:, mask] = (d @ lidar2global[:2, :2]).transpose(1, 0, 2)  # rotate global → LiDAR (R^T)
    return fut.astype(np.float32), np.broadcast_to(mask, (center.shape[1], FUTURE_STEPS)).copy()


def ego_future(lidar_origin: np.ndarray, n: int, step: int, last: int, lidar2global: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Future LiDAR-origin positions float32 [6, 2] in the key LiDAR frame and mask [6], from global LiDAR
    origins ``lidar_origin`` [N, 3] per step."""
    k = n + step * np.arange(1, FUTURE_STEPS + 1)
    mask = k <= last
    fut = np.zeros((FUTURE_STEPS, 2))
    g2l = rigid_inverse(lidar2global)
    fut[mask] = (lidar_origin[k[mask]] @ g2l[:3, :3].T + g2l[:3, 3])[:, :2]
    return fut.astype(np.float32), mask


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray, cell: float = 4.0) -> np.ndarray:
    """int64 [M]: points [P, ≥3] inside each box [M, 9] (same frame), testing only the points in the BEV cells
    of ``cell`` m that each box's circumcircle touches."""
    counts = np.zeros(boxes.shape[0], np.int64)
    if points.shape[0] == 0 or boxes.shape[0] == 0:
        return counts
    key_xy = np.floor(points[:, :2] / cell).astype(np.int64)
    key = key_xy[:, 0] * 100_003 + key_xy[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    radius = np.hypot(boxes[:, 3], boxes[:, 4]) / 2
    for m in range(boxes.shape[0]):
        lo = np.floor((boxes[m, :2] - radius[m]) / cell).astype(np.int64)
        hi = np.floor((boxes[m, :2] + radius[m]) / cell).astype(np.int64)
        cand = []
        for cx in range(lo[0], hi[0] + 1):
            a = np.searchsorted(sorted_key, cx * 100_003 + lo[1], "left")
            b = np.searchsorted(sorted_key, cx * 100_003 + hi[1], "right")
            cand.append(order[a:b])
        idx = np.concatenate(cand)
        counts[m] = int(points_in_boxes(points[idx], boxes[m:m + 1]).sum())
    return counts


def map_masks(town: Town, lidar2global: np.ndarray) -> np.ndarray:
    """bool [6, 200, 200] indexed [class, iy, ix] on ``MAP_GRID`` in the LiDAR frame of ``lidar2global``."""
    x = MAP_GRID.centers(0)[None, :]
    y = MAP_GRID.centers(1)[:, None]
    gx = lidar2global[0, 0] * x + lidar2global[0, 1] * y + lidar2global[0, 3]
    gy = lidar2global[1, 0] * x + lidar2global[1, 1] * y + lidar2global[1, 3]
    return town.ground(gx, gy).layers.reshape(-1, *gx.shape)


def occupancy(town: Town, prisms: Prisms, occ_class: np.ndarray, ego2global: np.ndarray) -> np.ndarray:
    """uint8 [200, 200, 16] on ``OCC_GRID`` (ego frame of ``ego2global``, level): the ground layer takes its
    surface's class, voxels whose centre lies in a prism take ``occ_class`` [N] of that prism (and each prism
    at least the voxel holding its centre), the rest is free."""
    nx, ny, nz = OCC_GRID.shape
    occ = np.full((nx, ny, nz), OCC_FREE, np.uint8)
    xs, ys, zs = OCC_GRID.centers(0), OCC_GRID.centers(1), OCC_GRID.centers(2)
    gx = ego2global[0, 0] * xs[:, None] + ego2global[0, 1] * ys[None, :] + ego2global[0, 3]
    gy = ego2global[1, 0] * xs[:, None] + ego2global[1, 1] * ys[None, :] + ego2global[1, 3]
    ground_iz = int(np.floor((0.0 - OCC_GRID.low[2]) / OCC_GRID.step[2]))
    occ[:, :, ground_iz] = SURFACE_TO_OCC[town.ground(gx, gy).surface].reshape(nx, ny)

    ego_yaw = np.arctan2(ego2global[1, 0], ego2global[0, 0])
    rel = prisms.center - ego2global[:2, 3]
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    cx, cy = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
    yaw = prisms.yaw - ego_yaw
    radius = prisms.radius()
    step = OCC_GRID.step[0]
    for k in np.flatnonzero((np.abs(cx) < 40 + radius) & (np.abs(cy) < 40 + radius)):
        i0, i1 = (np.clip(np.floor((np.array([cx[k] - radius[k], cx[k] + radius[k]]) + 40) / step), 0, nx - 1)
                  .astype(int))
        j0, j1 = (np.clip(np.floor((np.array([cy[k] - radius[k], cy[k] + radius[k]]) + 40) / step), 0, ny - 1)
                  .astype(int))
        dx = xs[i0:i1 + 1, None] - cx[k]
        dy = ys[None, j0:j1 + 1] - cy[k]
        along = np.cos(yaw[k]) * dx + np.sin(yaw[k]) * dy
        across = -np.sin(yaw[k]) * dx + np.cos(yaw[k]) * dy
        inside = (np.abs(along) <= prisms.half[k, 0]) & (np.abs(across) <= prisms.half[k, 1])
        z_in = (zs >= prisms.z0[k]) & (zs <= prisms.z1[k])
        block = occ[i0:i1 + 1, j0:j1 + 1]
        block[inside[:, :, None] & z_in[None, None]] = occ_class[k]
        (ci, cj, cz), ok = OCC_GRID.index(np.array([cx[k], cy[k], (prisms.z0[k] + prisms.z1[k]) / 2]))
        if ok:
            occ[ci, cj, cz] = occ_class[k]
    return occ


class CameraVisibility:
    """Which occupancy voxels the cameras see, given their depth images. The voxel → pixel geometry depends only
    on the rig (cameras fixed to the ego), so it is computed once; each frame is one gather and compare."""

    def __init__(self, intrinsics: np.ndarray, cam2ego: np.ndarray, image_hw: tuple[int, int]) -> None:
        """``intrinsics`` [6, 3, 3], ``cam2ego`` [6, 4, 4] of level cameras (their y axis is the ego's -z)."""
        nx, ny, nz = OCC_GRID.shape
        h, w = image_hw
        xs, ys, zs = OCC_GRID.centers(0), OCC_GRID.centers(1), OCC_GRID.centers(2)
        col_x, col_y = np.meshgrid(xs, ys, indexing="ij")
        col = np.stack([col_x.ravel(), col_y.ravel()], axis=1)
        voxel, pixel, depth = [], [], []
        for i in range(cam2ego.shape[0]):
            ego2cam = rigid_inverse(cam2ego[i])
            if not np.allclose(ego2cam[1, :2], 0.0) or not np.isclose(ego2cam[1, 2], -1.0):
                raise ValueError("CameraVisibility: cameras must be level")
            xc = col @ ego2cam[0, :2] + ego2cam[0, 3]
            zc = col @ ego2cam[2, :2] + ego2cam[2, 3]
            u = np.rint(intrinsics[i, 0, 0] * xc / np.maximum(zc, 1e-6) + intrinsics[i, 0, 2]).astype(np.int64)
            cols = np.flatnonzero((zc > 0.1) & (u >= 0) & (u < w))
            yc = ego2cam[1, 3] - zs[None, :]
            v = np.rint(intrinsics[i, 1, 1] * yc / zc[cols, None] + intrinsics[i, 1, 2]).astype(np.int64)
            c_idx, z_idx = np.nonzero((v >= 0) & (v < h))
            voxel.append(cols[c_idx] * nz + z_idx)
            pixel.append((i * h + v[c_idx, z_idx]) * w + u[cols[c_idx]])
            depth.append(zc[cols[c_idx]])
        self._voxel = np.concatenate(voxel)
        self._pixel = np.concatenate(pixel)
        self._depth = np.concatenate(depth).astype(np.float32)

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        """bool [200, 200, 16]: the voxel centre is seen by some camera — inside its image, in front of it and at
        most ``VISIBILITY_TOLERANCE`` m behind the first surface on that pixel (``depth`` [6, H, W], camera z)."""
        seen = np.zeros(int(np.prod(OCC_GRID.shape)), bool)
        ok = self._depth <= depth.ravel()[self._pixel] + VISIBILITY_TOLERANCE
        seen[self._voxel[ok]] = True
        return seen.reshape(OCC_GRID.shape)
