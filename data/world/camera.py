"""Six level pinhole cameras at nuScenes-like mounts, rendered by ray casting the world per pixel column
(exact projection and occlusion: each pixel shows the first surface its ray meets)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..classes import CAMERA_NAMES
from . import materials as mat
from .prisms import Prisms
from .ground_tables import GroundTables
from .raycast import (FACE_END, FACE_SIDE, FACE_TOP, RENDERERS, Hits, fan_pairs, ground_distance,
                      resolve_fans_numpy)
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


@dataclass(frozen=True)
class CameraRays:
    """The rig's rays, fixed to the ego (computed once per scene). Per camera i, pixel column u casts a vertical
    fan: ``atan_x[i, u]`` is its angle right of the optical axis, ``norm[i, u]`` = √(1 + x_c²) turns horizontal
    distance into camera depth, ``slope[i, u, v]`` is row v's dz/ds; ``sky`` is the uint8 image [6, W, H, 3]
    (column-major like the fans) where rays meet nothing; ``max_s`` the horizontal reach of the far plane."""

    atan_x: np.ndarray  # float64 [6, W]
    norm: np.ndarray    # float64 [6, W]
    slope: np.ndarray   # float64 [6, W, H]
    sky: np.ndarray     # uint8 [6, W, H, 3]
    max_s: np.ndarray   # float64 [6]

    @staticmethod
    def of(intrinsics: np.ndarray, config: CameraConfig) -> CameraRays:
        """The rays of cameras ``intrinsics`` [6, 3, 3] at ``config``'s size."""
        w, h = config.width, config.height
        atan_x, norm, slope, sky, max_s = [], [], [], [], []
        for i in range(intrinsics.shape[0]):
            fx, fy, cx, cy = intrinsics[i, 0, 0], intrinsics[i, 1, 1], intrinsics[i, 0, 2], intrinsics[i, 1, 2]
            xc = (np.arange(w) - cx) / fx
            yc = (np.arange(h) - cy) / fy
            n = np.sqrt(1 + xc ** 2)
            k = -yc[None, :] / n[:, None]                                  # [W, H]
            sky_t = np.clip(np.arctan(k) / 0.6, 0.0, 1.0)[..., None]
            colour = mat.SKY_HORIZON * (1 - sky_t) + mat.SKY_ZENITH * sky_t
            atan_x.append(np.arctan(xc))
            norm.append(n)
            slope.append(k)
            sky.append(np.clip(colour, 0, 255).astype(np.uint8))
            max_s.append(config.far * n.max())
        return CameraRays(np.stack(atan_x), np.stack(norm), np.stack(slope), np.stack(sky), np.array(max_s))


def render_cameras(town: Town, prisms: Prisms, rgb: np.ndarray, style: np.ndarray, ego2global: np.ndarray,
                   intrinsics: np.ndarray, cam2ego: np.ndarray, config: CameraConfig, renderer: str = "numpy",
                   rays: CameraRays | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render all cameras. ``rgb`` [N, 3] colours the prisms, ``style`` [N] (``materials.STYLE_*``) adds
    building windows or vehicle glass. Returns images uint8 [6, H, W, 3] and depth float32 [6, H, W] (camera z in
    metres, inf where the ray meets nothing before the far plane). ``renderer``: ``raycast.RENDERERS`` (the
    backends agree bit for bit); ``rays``: ``CameraRays.of(intrinsics, config)``, precomputed."""
    if renderer not in RENDERERS:
        raise ValueError(f"renderer: expected one of {RENDERERS}, got {renderer!r}")
    rays = CameraRays.of(intrinsics, config) if rays is None else rays
    origin = np.empty((6, 3))
    azimuth = np.empty((6, config.width))
    for i in range(6):
        cam2global = ego2global @ cam2ego[i]
        origin[i] = cam2global[:3, 3]
        fwd = cam2global[:3, 2]
        azimuth[i] = np.arctan2(fwd[1], fwd[0]) - rays.atan_x[i]
    pairs = [fan_pairs(origin[i, :2], azimuth[i], prisms, float(rays.max_s[i])) for i in range(6)]
    if renderer == "warp":
        from .camera_warp import shade_cameras
        return shade_cameras(town, prisms, rgb, style, origin, azimuth, pairs, rays, config.far)
    images = np.empty((6, config.height, config.width, 3), np.uint8)
    depth = np.empty((6, config.height, config.width), np.float32)
    for i in range(6):
        hits = resolve_fans_numpy(origin[i, 2], rays.slope[i], ground_distance(origin[i, 2], rays.slope[i],
                                  float(rays.max_s[i])), pairs[i], prisms)
        image, depth_wh = _shade(town, prisms, rgb, style, origin[i], azimuth[i], hits, rays, i, config.far)
        images[i] = image.transpose(1, 0, 2)
        depth[i] = depth_wh.T
    return images, depth


def _shade(town: Town, prisms: Prisms, rgb: np.ndarray, style: np.ndarray, origin: np.ndarray,
           azimuth: np.ndarray, hits: Hits, rays: CameraRays, i: int, far: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera ``i``'s image uint8 [W, H, 3] and depth float32 [W, H] (column-major, as the fans) from its hits:
    ground texture and paint, shaded prism faces with windows and glass, sky where nothing is hit."""
    n_h = hits.s.shape[1]
    z_cam = hits.s / rays.norm[i][:, None]
    hit = z_cam <= far                                                 # False for inf
    idx = np.flatnonzero(hit)
    s = hits.s.ravel()[idx]
    col = idx // n_h
    hx = origin[0] + np.cos(azimuth)[col] * s
    hy = origin[1] + np.sin(azimuth)[col] * s
    hz = origin[2] + rays.slope[i].ravel()[idx] * s
    prism = hits.prism.ravel()[idx]
    image = rays.sky[i].copy()
    pixels = image.reshape(-1, 3)

    ground = np.flatnonzero(prism < 0)
    if ground.size:
        gx, gy = hx[ground], hy[ground]
        code = GroundTables.of(town).code(gx, gy)
        paint = (code >> 2) & 3
        # one table: surface colours (rows 0-3), then paint colours (rows 4 + paint)
        base = np.vstack(mat.ground_rgb_table())[np.where(paint > 0, 4 + paint, code & 3)]
        pixels[idx[ground]] = np.clip(base * _texture(gx, gy)[:, None], 0, 255).astype(np.uint8)

    solid = np.flatnonzero(prism >= 0)
    if solid.size:
        p, face = prism[solid], hits.face.ravel()[idx[solid]]
        used = np.unique(p)  # shade only the prisms in view: [U, 3 faces, 3]
        shaded = rgb[used][:, None, :] * _SHADE_TABLE[None, :, None]
        base = shaded[np.searchsorted(used, p), face]
        z = hz[solid]
        st = style[p]
        wall = face != FACE_TOP
        glass = (st == mat.STYLE_VEHICLE) & wall
        if glass.any():
            height = prisms.z1[p[glass]]
            glass[glass] = (z[glass] > 0.55 * height) & (z[glass] < 0.9 * height)
        building = np.flatnonzero((st == mat.STYLE_BUILDING) & wall)
        if building.size:
            b_face = face[building]
            along = np.where(b_face == FACE_END, hy[solid[building]], hx[solid[building]])
            floor_z = _frac(z[building] / 3.2)
            bay = _frac(along / 4.0)
            glass[building] = (floor_z > 0.31) & (floor_z < 0.72) & (bay > 0.3) & (bay < 0.75)
        base[glass] = mat.GLASS_RGB
        pixels[idx[solid]] = np.clip(base, 0, 255).astype(np.uint8)
    depth = np.full(z_cam.shape, np.inf, np.float32)
    depth.ravel()[idx] = z_cam.ravel()[idx]
    return image, depth


def _frac(a: np.ndarray) -> np.ndarray:
    """a mod 1 (float ``%`` is several times slower)."""
    return a - np.floor(a)


def _texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Brightness factor in [0.9, 1.1] from a hash of the 0.25 m cell (gives the ground visible texture)."""
    ix = np.floor(x * 4).astype(np.int64)
    iy = np.floor(y * 4).astype(np.int64)
    hsh = (ix * 73856093) ^ (iy * 19349663)
    return 0.9 + 0.2 * ((hsh & 1023) / 1023.0)
