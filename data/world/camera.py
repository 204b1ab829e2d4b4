"""Six level pinhole cameras at nuScenes-like mounts, rendered by ray casting the world per pixel column
(exact projection and occlusion: each pixel shows the first surface its ray meets)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..classes import CAMERA_NAMES
from . import materials as mat
from .prisms import Prisms
from .raycast import FACE_END, FACE_SIDE, FACE_TOP, cast_fans
from .town import Town

NOMINAL_SIZE = (1600, 900)
# ego-frame mount (x, y, z) m, yaw deg (0 = forward, + = left), focal length at 1600 × 900 in pixels
MOUNTS = {
    "CAM_FRONT": ((1.70, 0.00, 1.51), 0.0, 1266.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 1266.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1266.0),
    "CAM_BACK": ((0.03, 0.00, 1.57), 180.0, 809.0),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1266.0),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), -110.0, 1266.0),
}
SHADE = {FACE_END: 0.82, FACE_SIDE: 0.68, FACE_TOP: 1.0}
_SHADE_TABLE = np.array([SHADE[FACE_END], SHADE[FACE_SIDE], SHADE[FACE_TOP]])


@dataclass(frozen=True)
class CameraConfig:
    """Image size (width, height) in pixels (1600 × 900 is nuScenes'; intrinsics scale with it) and the far
    plane in metres of depth."""

    width: int = 352
    height: int = 192
    far: float = 150.0


def camera_rig(config: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics float64 [6, 3, 3], cam2ego float64 [6, 4, 4]) in ``CAMERA_NAMES`` order. Camera frame: x right,
    y down, z forward (OpenCV); pixel (u, v) has its centre at integer coordinates; cameras are level."""
    sx, sy = config.width / NOMINAL_SIZE[0], config.height / NOMINAL_SIZE[1]
    k = np.zeros((6, 3, 3))
    t = np.tile(np.eye(4), (6, 1, 1))
    for i, name in enumerate(CAMERA_NAMES):
        pos, yaw_deg, f = MOUNTS[name]
        k[i] = [[f * sx, 0.0, (config.width - 1) / 2], [0.0, f * sy, (config.height - 1) / 2], [0.0, 0.0, 1.0]]
        yaw = np.deg2rad(yaw_deg)
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        t[i, :3, :3] = np.stack([right, [0.0, 0.0, -1.0], forward], axis=1)
        t[i, :3, 3] = pos
    return k, t


def render_cameras(town: Town, prisms: Prisms, rgb: np.ndarray, style: np.ndarray, ego2global: np.ndarray,
                   intrinsics: np.ndarray, cam2ego: np.ndarray, config: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Render all cameras. ``rgb`` [N, 3] colours the prisms, ``style`` [N] (``materials.STYLE_*``) adds
    building windows or vehicle glass. Returns images uint8 [6, H, W, 3] and depth float32 [6, H, W] (camera z in
    metres, inf where the ray meets nothing before the far plane)."""
    w, h = config.width, config.height
    images = np.zeros((6, h, w, 3), np.uint8)
    depth = np.zeros((6, h, w), np.float32)
    surface_rgb, paint_rgb = mat.ground_rgb_table()
    for i in range(6):
        cam2global = ego2global @ cam2ego[i]
        origin = cam2global[:3, 3]
        fwd = cam2global[:3, 2]
        yaw = np.arctan2(fwd[1], fwd[0])
        fx, fy, cx, cy = intrinsics[i, 0, 0], intrinsics[i, 1, 1], intrinsics[i, 0, 2], intrinsics[i, 1, 2]
        xc = (np.arange(w) - cx) / fx
        yc = (np.arange(h) - cy) / fy
        norm = np.sqrt(1 + xc ** 2)
        azimuth = yaw - np.arctan(xc)
        slope = -yc[None, :] / norm[:, None]                                  # [W, H]
        hits = cast_fans(origin, azimuth, slope, prisms, config.far * norm.max())
        s = hits.s
        z_cam = s / norm[:, None]
        s = np.where(z_cam <= config.far, s, np.inf)
        s_fin = np.where(np.isfinite(s), s, 0.0)
        hx = origin[0] + np.cos(azimuth)[:, None] * s_fin
        hy = origin[1] + np.sin(azimuth)[:, None] * s_fin
        hz = origin[2] + slope * s_fin

        elevation = np.arctan(slope)
        sky_t = np.clip(elevation / 0.6, 0.0, 1.0)[..., None]
        colour = mat.SKY_HORIZON * (1 - sky_t) + mat.SKY_ZENITH * sky_t

        ground = hits.ground & np.isfinite(s)
        if ground.any():
            g = town.ground(hx[ground], hy[ground])
            base = np.where((g.paint > 0)[:, None], paint_rgb[g.paint], surface_rgb[g.surface])
            colour[ground] = base * _texture(hx[ground], hy[ground])[:, None]

        solid = (hits.prism >= 0) & np.isfinite(s)
        if solid.any():
            p, face = hits.prism[solid], hits.face[solid]
            shade = _SHADE_TABLE[face]
            base = rgb[p] * shade[:, None]
            z = hz[solid]
            height = prisms.z1[p]
            is_building = style[p] == mat.STYLE_BUILDING
            along = np.where(face == FACE_END, hy[solid], hx[solid])
            floor_z = _frac(z / 3.2)
            bay = _frac(along / 4.0)
            window = (is_building & (face != FACE_TOP) & (floor_z > 0.31) & (floor_z < 0.72)
                      & (bay > 0.3) & (bay < 0.75))
            glass = ((style[p] == mat.STYLE_VEHICLE) & (face != FACE_TOP) & (z > 0.55 * height)
                     & (z < 0.9 * height))
            base[window | glass] = mat.GLASS_RGB
            colour[solid] = base
        images[i] = np.clip(colour, 0, 255).astype(np.uint8).transpose(1, 0, 2)
        depth[i] = np.where(np.isfinite(s), z_cam, np.inf).T
    return images, depth


def _frac(a: np.ndarray) -> np.ndarray:
    """a mod 1 (float ``%`` is several times slower)."""
    return a - np.floor(a)


def _texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Brightness factor in [0.9, 1.1] from a hash of the 0.25 m cell (gives the ground visible texture)."""
    ix = np.floor(x * 4).astype(np.int64)
    iy = np.floor(y * 4).astype(np.int64)
    hsh = (ix * 73856093) ^ (iy * 19349663)
    return 0.9 + 0.2 * ((hsh & 1023) / 1023.0)
