"""Warp backend of the six-camera renderer: one fused kernel, one thread per pixel column of any camera, casts
the column's fan (``raycast_warp.resolve_fan``) and shades its pixels (ground paint and texture, prism faces
with windows and glass, sky) straight into the images and depth maps.

Same float64 inputs and operation order as ``camera._shade`` and no floating-point contraction: images and
depth are bit-identical to the numpy renderer's.
"""

# No ``from __future__ import annotations``: Warp evaluates kernel annotations.
import numpy as np

from . import materials as mat
from .camera import _SHADE_TABLE, CameraRays
from .ground_tables import GroundTables
from .ground_tables_warp import GroundTablesWarp, ground_code, warp_tables
from .prisms import Prisms
from .raycast import FACE_END, FACE_TOP, FanPairs
from .raycast_warp import resolve_fan, warp_array, wp
from .town import Town

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

END = wp.constant(FACE_END)
TOP = wp.constant(FACE_TOP)
BUILDING = wp.constant(mat.STYLE_BUILDING)
VEHICLE = wp.constant(mat.STYLE_VEHICLE)


@wp.func
def texture(x: wp.float64, y: wp.float64) -> wp.float64:
    """As ``camera._texture``."""
    ix = wp.int64(wp.floor(x * wp.float64(4.0)))
    iy = wp.int64(wp.floor(y * wp.float64(4.0)))
    h = (ix * wp.int64(73856093)) ^ (iy * wp.int64(19349663))
    return wp.float64(0.9) + wp.float64(0.2) * (wp.float64(h & wp.int64(1023)) / wp.float64(1023.0))


@wp.func
def frac(a: wp.float64) -> wp.float64:
    return a - wp.floor(a)


@wp.func
def to_u8(c: wp.float64) -> wp.uint8:
    """np.clip(c, 0, 255).astype(np.uint8)."""
    return wp.uint8(wp.int32(wp.clamp(c, wp.float64(0.0), wp.float64(255.0))))


@wp.kernel
def cameras_kernel(n_w: int, far: wp.float64, origin: wp.array2d(dtype=wp.float64),
                   max_s: wp.array(dtype=wp.float64), cos_az: wp.array(dtype=wp.float64),
                   sin_az: wp.array(dtype=wp.float64), norm: wp.array(dtype=wp.float64),
                   slope: wp.array2d(dtype=wp.float64), sky: wp.array3d(dtype=wp.uint8),
                   offsets: wp.array(dtype=wp.int64), s_in: wp.array(dtype=wp.float64),
                   s_out: wp.array(dtype=wp.float64), face: wp.array(dtype=wp.int8), z0: wp.array(dtype=wp.float64),
                   z1: wp.array(dtype=wp.float64), pair_prism: wp.array(dtype=wp.int64),
                   hit_s: wp.array2d(dtype=wp.float64), hit_prism: wp.array2d(dtype=wp.int64),
                   hit_face: wp.array2d(dtype=wp.int8), rgb: wp.array2d(dtype=wp.float64),
                   style: wp.array(dtype=wp.int64), height: wp.array(dtype=wp.float64),
                   shade: wp.array(dtype=wp.float64), glass: wp.vec3d, surface_rgb: wp.array2d(dtype=wp.float64),
                   paint_rgb: wp.array2d(dtype=wp.float64), ground: GroundTablesWarp,
                   images: wp.array4d(dtype=wp.uint8), depth: wp.array3d(dtype=wp.float32)):
    # one thread per column a = camera * W + u; fans are rows of slope / hit_* / sky ([6W, H])
    a = wp.tid()
    cam = a // n_w
    u = a - cam * n_w
    ox = origin[cam, 0]
    oy = origin[cam, 1]
    oz = origin[cam, 2]
    resolve_fan(a, oz, max_s[cam], slope, offsets, s_in, s_out, face, z0, z1, pair_prism, hit_s, hit_prism,
                hit_face)
    ca = cos_az[a]
    sa = sin_az[a]
    n = norm[a]
    n_h = slope.shape[1]
    v = int(0)
    while v < n_h:
        s = hit_s[a, v]
        z_cam = s / n
        if z_cam <= far:
            hx = ox + ca * s
            hy = oy + sa * s
            hz = oz + slope[a, v] * s
            p = int(hit_prism[a, v])
            col = wp.vec3d()
            if p < 0:
                code = ground_code(hx, hy, ground)
                paint = (code >> 2) & 3
                surface = code & 3
                tex = texture(hx, hy)
                for c in range(3):
                    if paint > 0:
                        col[c] = paint_rgb[paint, c] * tex
                    else:
                        col[c] = surface_rgb[surface, c] * tex
            else:
                f = int(hit_face[a, v])
                sh = shade[f]
                for c in range(3):
                    col[c] = rgb[p, c] * sh
                st = style[p]
                wall = f != TOP
                is_glass = False
                if st == wp.int64(BUILDING) and wall:
                    along = hx
                    if f == END:
                        along = hy
                    floor_z = frac(hz / wp.float64(3.2))
                    bay = frac(along / wp.float64(4.0))
                    if (floor_z > wp.float64(0.31) and floor_z < wp.float64(0.72) and bay > wp.float64(0.3)
                            and bay < wp.float64(0.75)):
                        is_glass = True
                if st == wp.int64(VEHICLE) and wall:
                    h = height[p]
                    if hz > wp.float64(0.55) * h and hz < wp.float64(0.9) * h:
                        is_glass = True
                if is_glass:
                    col = glass
            for c in range(3):
                images[cam, v, u, c] = to_u8(col[c])
            depth[cam, v, u] = wp.float32(z_cam)
        else:
            for c in range(3):
                images[cam, v, u, c] = sky[a, v, c]
            depth[cam, v, u] = wp.float32(wp.inf)
        v += 1


def shade_cameras(town: Town, prisms: Prisms, rgb: np.ndarray, style: np.ndarray, origin: np.ndarray,
                  azimuth: np.ndarray, pairs: list[FanPairs], rays: CameraRays,
                  far: float) -> tuple[np.ndarray, np.ndarray]:
    """Warp twin of the numpy path of ``camera.render_cameras`` after the pair search: ``origin`` float64
    [6, 3], fan ``azimuth`` float64 [6, W], per camera ``pairs``. Returns images uint8 [6, H, W, 3] and depth
    float32 [6, H, W]."""
    n_cam, n_w, n_h = rays.slope.shape
    n_fans = n_cam * n_w
    counts = [p.direction.size for p in pairs]
    shift = np.cumsum([0] + counts[:-1])
    offsets = np.concatenate([[0]] + [p.offsets[1:] + shift[i] for i, p in enumerate(pairs)]).astype(np.int64)
    pair_prism = np.concatenate([p.prism for p in pairs])
    table = GroundTables.of(town)
    surface_rgb, paint_rgb = mat.ground_rgb_table()
    images = np.empty((n_cam, n_h, n_w, 3), np.uint8)
    depth = np.empty((n_cam, n_h, n_w), np.float32)
    scratch = (np.empty((n_fans, n_h)), np.empty((n_fans, n_h), np.int64), np.empty((n_fans, n_h), np.int8))
    f64, f32, i64 = wp.float64, wp.float32, wp.int64
    wp.launch(cameras_kernel, dim=n_fans, device="cpu", inputs=[
        n_w, f64(far), warp_array(origin, f64), warp_array(rays.max_s, f64),
        warp_array(np.cos(azimuth).ravel(), f64), warp_array(np.sin(azimuth).ravel(), f64),
        warp_array(rays.norm.ravel(), f64), warp_array(rays.slope.reshape(n_fans, n_h), f64),
        warp_array(rays.sky.reshape(n_fans, n_h, 3), wp.uint8),
        warp_array(offsets, i64), warp_array(np.concatenate([p.s_in for p in pairs]), f64),
        warp_array(np.concatenate([p.s_out for p in pairs]), f64),
        warp_array(np.concatenate([p.face for p in pairs]), wp.int8),
        warp_array(prisms.z0[pair_prism], f64), warp_array(prisms.z1[pair_prism], f64),
        warp_array(pair_prism, i64), warp_array(scratch[0], f64), warp_array(scratch[1], i64),
        warp_array(scratch[2], wp.int8), warp_array(np.asarray(rgb, np.float64), f64),
        warp_array(np.asarray(style, np.int64), i64), warp_array(prisms.z1, f64), warp_array(_SHADE_TABLE, f64),
        wp.vec3d(*mat.GLASS_RGB), warp_array(surface_rgb, f64), warp_array(paint_rgb, f64), warp_tables(table),
        warp_array(images, wp.uint8), warp_array(depth, f32)])
    return images, depth
