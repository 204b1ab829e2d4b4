"""A picture of one frame for a person to check (``unilion data preview``).

Left: a bird's-eye view of the LiDAR frame (+x right, +y forward = up), ``bev_range`` m each way: map masks as
translucent colours (``MAP_COLORS``), LiDAR points coloured by height (or intensity), the ego vehicle and its future
(white), boxes outlined in their class colour (``CLASS_COLORS``) with a heading tick and a velocity arrow (1 s of
motion, in a lighter tint of the class colour). Right: the six camera images (front row FRONT_LEFT, FRONT,
FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT) with the boxes projected as 3D wireframes.
"""

from __future__ import annotations

import numpy as np

from .boxes import box_corners
from .classes import CAMERA_NAMES, DETECTION_CLASSES, MAP_CLASSES
from .draw import blend_mask, clip_segment, draw_dots, draw_line, draw_polyline, fill_polygon, resize_nearest
from .grids import MAP_GRID
from .schema import Sample

CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "car": (255, 158, 0), "truck": (255, 99, 71), "construction_vehicle": (233, 150, 70), "bus": (255, 69, 0),
    "trailer": (255, 140, 0), "barrier": (112, 128, 144), "motorcycle": (255, 61, 99), "bicycle": (220, 20, 60),
    "pedestrian": (0, 0, 230), "traffic_cone": (47, 79, 79),
}
"""Box colour per detection class (the nuScenes devkit's palette)."""
MAP_COLORS: dict[str, tuple[int, int, int]] = {
    "drivable_area": (90, 90, 110), "ped_crossing": (200, 200, 60), "walkway": (60, 130, 60),
    "stop_line": (200, 40, 40), "carpark_area": (60, 90, 160), "divider": (230, 230, 230),
}
MAP_ALPHA = 0.45
BACKGROUND = (18, 18, 18)
EGO_COLOR = (255, 255, 255)
CAMERA_LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
# box_corners numbering: bit 0 = +l, bit 1 = +w, bit 2 = +h; edges join corners one bit apart
_EDGES = [(k, k | bit) for bit in (1, 2, 4) for k in range(8) if not k & bit]
_FOOTPRINT = (0, 1, 3, 2)
_NEAR = 0.1  # m: wireframe edges are clipped to camera depth >= this


def class_color(label: int) -> tuple[int, int, int]:
    return CLASS_COLORS[DETECTION_CLASSES[int(label)]]


def bev_to_pixel(xy: np.ndarray, bev_size: int, bev_range: float) -> np.ndarray:
    """LiDAR-frame (x, y) m [..., 2] → BEV pixel (column, row) [..., 2] (float, centres at integers)."""
    xy = np.asarray(xy, np.float64)
    scale = bev_size / (2.0 * bev_range)
    return np.stack([(xy[..., 0] + bev_range) * scale - 0.5, (bev_range - xy[..., 1]) * scale - 0.5], axis=-1)


def _palette(values: np.ndarray) -> np.ndarray:
    """uint8 [N, 3] for values in [0, 1]: blue → cyan → green → yellow → red."""
    stops = np.array([[40, 60, 255], [0, 210, 255], [40, 230, 80], [255, 230, 0], [255, 40, 30]], np.float64)
    t = np.clip(values, 0.0, 1.0) * (len(stops) - 1)
    i = np.minimum(t.astype(np.int64), len(stops) - 2)
    f = (t - i)[:, None]
    return np.rint(stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


def render_bev(sample: Sample, bev_size: int = 800, bev_range: float = 54.0, color_by: str = "height") -> np.ndarray:
    """The BEV panel uint8 [bev_size, bev_size, 3]."""
    image = np.empty((bev_size, bev_size, 3), np.uint8)
    image[:] = BACKGROUND
    # map masks: sample the map grid at every pixel centre
    if sample.map_masks is not None:
        centres = (np.arange(bev_size) + 0.5) * (2.0 * bev_range / bev_size) - bev_range
        xy = np.stack(np.meshgrid(centres, centres[::-1]), axis=-1)  # row 0 is the largest y
        idx, inside = MAP_GRID.index(xy)
        ix, iy = np.clip(idx[..., 0], 0, MAP_GRID.shape[0] - 1), np.clip(idx[..., 1], 0, MAP_GRID.shape[1] - 1)
        for c, name in enumerate(MAP_CLASSES):
            blend_mask(image, inside & sample.map_masks[c][iy, ix], MAP_COLORS[name], MAP_ALPHA)
    # points, lowest first so the top surface shows
    pts = sample.points
    if len(pts):
        if color_by == "height":
            order = np.argsort(pts[:, 2], kind="stable")
            values = (pts[order, 2] + 2.5) / 5.0
        elif color_by == "intensity":
            order = np.argsort(pts[:, 3], kind="stable")
            values = np.sqrt(pts[order, 3] / 255.0)
        else:
            raise ValueError(f"color_by: expected 'height' or 'intensity', got {color_by!r}")
        uv = bev_to_pixel(pts[order, :2], bev_size, bev_range)
        draw_dots(image, uv[:, 0], uv[:, 1], _palette(values))
    # ego vehicle (about 1.9 x 4.6 m, LiDAR near its centre) and ego future
    ego = bev_to_pixel(np.array([[-0.95, -2.3], [0.95, -2.3], [0.95, 2.3], [-0.95, 2.3]]), bev_size, bev_range)
    draw_polyline(image, ego, EGO_COLOR, 1, closed=True)
    future = sample.ego_future[sample.ego_future_mask]
    if len(future):
        path = bev_to_pixel(np.vstack([[0.0, 0.0], future]), bev_size, bev_range)
        draw_polyline(image, path, EGO_COLOR, 2)
        draw_dots(image, path[1:, 0], path[1:, 1], EGO_COLOR, 4)
    # boxes last: outline, heading tick, velocity arrow
    thick = 2 if bev_size >= 400 else 1
    corners = box_corners(sample.boxes)[:, _FOOTPRINT, :2] if len(sample.boxes) else np.zeros((0, 4, 2))
    for box, label, quad in zip(sample.boxes, sample.labels, corners):
        color = class_color(label)
        px = bev_to_pixel(quad, bev_size, bev_range)
        fill_polygon(image, px, color, 0.25)
        draw_polyline(image, px, color, thick, closed=True)
        centre = bev_to_pixel(box[:2], bev_size, bev_range)
        draw_line(image, centre, (px[1] + px[2]) / 2, color, thick)  # towards the +l face
        speed = float(np.hypot(box[7], box[8]))
        if speed > 0.2:
            tint = tuple(int(c + (255 - c) * 0.55) for c in color)
            tip = bev_to_pixel(box[:2] + box[7:9], bev_size, bev_range)
            draw_line(image, centre, tip, tint, 1)
            d = (tip - centre) / max(np.hypot(*(tip - centre)), 1e-9)
            head = max(3.0, bev_size / 150)
            for side in (1.0, -1.0):
                back = tip - head * d + side * 0.6 * head * np.array([-d[1], d[0]])
                draw_line(image, tip, back, tint, 1)
    return image


def render_camera(sample: Sample, camera: int, width: int) -> np.ndarray:
    """Camera ``camera``'s image resized to ``width`` (aspect kept) with the boxes as 3D wireframes."""
    h0, w0 = sample.images.shape[1:3]
    height = max(1, int(round(width * h0 / w0)))
    image = resize_nearest(sample.images[camera], height, width).copy()
    sx, sy = width / w0, height / h0
    k = sample.cam_intrinsics[camera]
    lidar2cam = sample.lidar2cam()[camera]
    if not len(sample.boxes):
        return image
    corners = box_corners(sample.boxes)  # [M, 8, 3] LiDAR frame
    cam = corners @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    for m, label in enumerate(sample.labels):
        color = class_color(label)
        for a, b in _EDGES:
            pa, pb = cam[m, a], cam[m, b]
            if pa[2] < _NEAR and pb[2] < _NEAR:
                continue
            if pa[2] < _NEAR or pb[2] < _NEAR:  # clip to the near plane
                t = (_NEAR - pa[2]) / (pb[2] - pa[2])
                q = pa + t * (pb - pa)
                pa, pb = (q, pb) if pa[2] < _NEAR else (pa, q)
            uv = [((k @ p)[:2] / p[2] + 0.5) * (sx, sy) - 0.5 for p in (pa, pb)]
            if clip_segment(uv[0], uv[1], width, height) is not None:
                draw_line(image, uv[0], uv[1], color, 1)
    return image


def render_preview(sample: Sample, bev_size: int = 800, camera_width: int = 320, bev_range: float = 54.0,
                   color_by: str = "height") -> np.ndarray:
    """The whole picture uint8 [max(bev_size, 2 ch), bev_size + 3 camera_width, 3], ch = the resized camera height
    (no camera panels when the sample has no images)."""
    bev = render_bev(sample, bev_size, bev_range, color_by)
    if min(sample.images.shape[1:3]) == 0 or camera_width <= 0:
        return bev
    panels = [[render_camera(sample, CAMERA_NAMES.index(name), camera_width) for name in row] for row in CAMERA_LAYOUT]
    ch = panels[0][0].shape[0]
    out = np.empty((max(bev_size, 2 * ch), bev_size + 3 * camera_width, 3), np.uint8)
    out[:] = BACKGROUND
    out[:bev_size, :bev_size] = bev
    for r, row in enumerate(panels):
        for c, panel in enumerate(row):
            x = bev_size + c * camera_width
            out[r * ch:(r + 1) * ch, x:x + camera_width] = panel
    return out
