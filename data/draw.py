"""Raster drawing on uint8 [H, W, 3] images with numpy alone (for ``unilion data preview``): lines, polylines,
filled polygons, dots, translucent masks, nearest-neighbour resizing. Coordinates are (x = column, y = row) floats
with pixel centres at integers; everything outside the image is clipped."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Color = Sequence[int]


def clip_segment(p0: np.ndarray, p1: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The part of segment p0–p1 inside [0, width - 1] × [0, height - 1] (the pixel centres; Liang–Barsky), or
    None."""
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    if not (np.isfinite(p0).all() and np.isfinite(p1).all()):
        return None
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for p, q in ((-d[0], p0[0]), (d[0], width - 1 - p0[0]), (-d[1], p0[1]), (d[1], height - 1 - p0[1])):
        if p == 0:
            if q < 0:
                return None
            continue
        t = q / p
        if p < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1:
            return None
    return p0 + t0 * d, p0 + t1 * d


def draw_line(image: np.ndarray, p0: Sequence[float], p1: Sequence[float], color: Color, thickness: int = 1) -> None:
    """Draw segment p0–p1 (one sample per pixel step along its major axis; ``thickness`` px square pen)."""
    h, w = image.shape[:2]
    clipped = clip_segment(np.asarray(p0), np.asarray(p1), w, h)
    if clipped is None:
        return
    a, b = clipped
    n = int(np.ceil(np.abs(b - a).max())) + 1
    t = np.linspace(0.0, 1.0, n)
    xs = np.floor(a[0] + t * (b[0] - a[0]) + 0.5).astype(np.int64)  # round half up: no gaps at .5 steps
    ys = np.floor(a[1] + t * (b[1] - a[1]) + 0.5).astype(np.int64)
    _stamp(image, xs, ys, color, thickness)


def draw_polyline(image: np.ndarray, points: np.ndarray, color: Color, thickness: int = 1,
                  closed: bool = False) -> None:
    """Draw the polyline through ``points`` [N, 2] (x, y); ``closed`` joins the last point to the first."""
    pts = np.asarray(points, np.float64)
    ends = len(pts) if closed else len(pts) - 1
    for i in range(max(ends, 0)):
        draw_line(image, pts[i], pts[(i + 1) % len(pts)], color, thickness)


def fill_polygon(image: np.ndarray, points: np.ndarray, color: Color, alpha: float = 1.0) -> None:
    """Fill the polygon ``points`` [N, 2] (x, y; even–odd rule on pixel centres), blended with ``alpha``."""
    pts = np.asarray(points, np.float64)
    h, w = image.shape[:2]
    x0, y0 = np.floor(pts.min(0)).astype(int)
    x1, y1 = np.ceil(pts.max(0)).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
    if x0 > x1 or y0 > y1:
        return
    ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    inside = np.zeros(xs.shape, bool)
    for (ax, ay), (bx, by) in zip(pts, np.roll(pts, -1, axis=0)):
        crosses = (ay > ys) != (by > ys)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = ax + (ys - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (xs < x_at)
    blend_mask(image[y0:y1 + 1, x0:x1 + 1], inside, color, alpha)


def draw_dots(image: np.ndarray, xs: np.ndarray, ys: np.ndarray, colors: np.ndarray | Color, size: int = 1) -> None:
    """Set the pixels at (``xs``, ``ys``) (rounded) to ``colors`` (one RGB, or [N, 3]); later dots win."""
    xi, yi = np.rint(xs).astype(np.int64), np.rint(ys).astype(np.int64)
    _stamp(image, xi, yi, colors, size)


def blend_mask(image: np.ndarray, mask: np.ndarray, color: Color, alpha: float) -> None:
    """Blend ``color`` over the pixels of ``image`` where ``mask`` [H, W] is True, with opacity ``alpha``."""
    if not mask.any():
        return
    if alpha >= 1.0:
        image[mask] = np.asarray(color, np.uint8)
        return
    old = image[mask].astype(np.float32)
    image[mask] = np.rint(old * (1.0 - alpha) + np.asarray(color, np.float32) * alpha).astype(np.uint8)


def resize_nearest(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``image`` [H, W, C] resampled to [height, width, C] by nearest neighbour (pixel centres aligned)."""
    h, w = image.shape[:2]
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return image[rows[:, None], cols[None, :]]


def _stamp(image: np.ndarray, xs: np.ndarray, ys: np.ndarray, colors: np.ndarray | Color, size: int) -> None:
    h, w = image.shape[:2]
    colors = np.asarray(colors, np.uint8)
    lo = -(size // 2)
    for dy in range(lo, lo + size):
        for dx in range(lo, lo + size):
            x, y = xs + dx, ys + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            image[y[ok], x[ok]] = colors[ok] if colors.ndim == 2 else colors
