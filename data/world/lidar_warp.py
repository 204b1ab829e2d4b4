"""Warp backend of a LiDAR sweep's returns: one thread per fan (azimuth) walks its kept returns, applies the
range noise, places each point, looks up the ground's reflectivity (or the prism's) and writes its intensity.

The random draws stay in numpy (``lidar.render_sweep`` makes them in the same order for either backend);
float64 and float32 steps follow numpy's (``0.4 * jitter`` is a float32 product there, as here), rounding is
half to even (``np.round``) and contraction is off: points are bit-identical to the numpy path's.
"""

# No ``from __future__ import annotations``: Warp evaluates kernel annotations.
import numpy as np

from .ground_tables import GroundTables
from .ground_tables_warp import GroundTablesWarp, ground_code, warp_tables
from .materials import ground_intensity_table
from .raycast_warp import warp_array, wp

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.kernel
def returns_kernel(n_k: int, max_range: wp.float64, origin: wp.vec3d, cos_yaw: wp.float64, sin_yaw: wp.float64,
                   start: wp.array(dtype=wp.int64), keep: wp.array2d(dtype=wp.uint8),
                   hit_s: wp.array2d(dtype=wp.float64), hit_prism: wp.array2d(dtype=wp.int64),
                   r_scale: wp.array(dtype=wp.float64), cos_phi: wp.array(dtype=wp.float64),
                   sin_phi: wp.array(dtype=wp.float64), slope: wp.array(dtype=wp.float64),
                   noise: wp.array(dtype=wp.float32), jitter: wp.array2d(dtype=wp.float32),
                   intensity: wp.array(dtype=wp.float64), surface_i: wp.array(dtype=wp.float64),
                   paint_i: wp.array(dtype=wp.float64), ground: GroundTablesWarp,
                   points: wp.array2d(dtype=wp.float32), prism_out: wp.array(dtype=wp.int64)):
    # one thread per fan a; its kept returns (in beam order) are points start[a]...
    a = wp.tid()
    i = int(start[a])
    cp = cos_phi[a]
    sp = sin_phi[a]
    k = int(0)
    while k < n_k:
        if keep[a, k] != wp.uint8(0):
            s = hit_s[a, k]
            r = s * r_scale[k]
            s = s * (r + wp.float64(noise[i])) / r
            sx = s * cp
            sy = s * sp
            points[i, 0] = wp.float32(sx)
            points[i, 1] = wp.float32(sy)
            points[i, 2] = wp.float32(s * slope[k])
            p = hit_prism[a, k]
            prism_out[i] = p
            base = wp.float64(0.0)
            if p >= wp.int64(0):
                base = intensity[p]
            else:
                code = ground_code(origin[0] + cos_yaw * sx - sin_yaw * sy,
                               origin[1] + sin_yaw * sx + cos_yaw * sy, ground)
                paint = (code >> 2) & 3
                if paint > 0:
                    base = paint_i[paint]
                else:
                    base = surface_i[code & 3]
            gain = wp.float32(0.8) + wp.float32(0.4) * jitter[0, i]
            offset = wp.float32(3.0) * (jitter[1, i] - wp.float32(0.5))
            value = (base * (wp.float64(1.0) - wp.float64(0.3) * r / max_range) * wp.float64(gain)
                     + wp.float64(offset))
            points[i, 3] = wp.float32(wp.clamp(wp.rint(value), wp.float64(0.0), wp.float64(255.0)))
            i += 1
        k += 1


def sweep_returns(table: GroundTables, origin: np.ndarray, yaw: float, keep: np.ndarray, hit_s: np.ndarray,
                  hit_prism: np.ndarray, r_scale: np.ndarray, phi: np.ndarray, slope: np.ndarray, noise: np.ndarray,
                  jitter: np.ndarray, intensity: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Warp twin of the returns part of ``lidar.render_sweep``: the kept rays ``keep`` (bool [A, K]) of the
    hits ``hit_s`` / ``hit_prism`` [A, K], points in row-major order of ``keep``; the draws ``noise`` float32
    [P] (clipped) and ``jitter`` float32 [2, P]. Returns points float32 [P, 4] and the hit prism per point
    int64 [P]."""
    n = noise.size
    points = np.empty((n, 4), np.float32)
    prism = np.empty(n, np.int64)
    if n:
        start = np.zeros(keep.shape[0], np.int64)
        np.cumsum(keep.sum(axis=1)[:-1], out=start[1:])
        surface_i, paint_i = ground_intensity_table()
        f64 = wp.float64
        wp.launch(returns_kernel, dim=keep.shape[0], device="cpu", inputs=[
            keep.shape[1], f64(max_range), wp.vec3d(*origin), f64(np.cos(yaw)), f64(np.sin(yaw)),
            warp_array(start, wp.int64), warp_array(keep.view(np.uint8), wp.uint8), warp_array(hit_s, f64),
            warp_array(hit_prism, wp.int64), warp_array(r_scale, f64), warp_array(np.cos(phi), f64),
            warp_array(np.sin(phi), f64), warp_array(slope, f64), warp_array(noise, wp.float32),
            warp_array(jitter, wp.float32), warp_array(np.asarray(intensity, np.float64), f64),
            warp_array(surface_i, f64), warp_array(paint_i, f64), warp_tables(table),
            warp_array(points, wp.float32), warp_array(prism, wp.int64)])
    return points, prism
