"""A 32-beam spinning LiDAR (HDL-32E-like, as on nuScenes) rendered by ray casting against the world."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .prisms import Prisms
from .raycast import cast_fans
from .town import Town
from .ground_tables import GroundTables
from .materials import ground_intensity_table


@dataclass(frozen=True)
class LidarConfig:
    """Beam elevations span ``elevation_deg`` evenly; ``azimuth_steps`` firings per revolution; returns beyond
    ``max_range`` m are lost, a fraction ``dropout`` at random; range noise is Gaussian (σ ``noise_m``,
    clipped at 2σ)."""

    beams: int = 32
    elevation_deg: tuple[float, float] = (-30.67, 10.67)
    azimuth_steps: int = 1084
    max_range: float = 70.0
    noise_m: float = 0.015
    dropout: float = 0.02


def render_sweep(town: Town, prisms: Prisms, intensity: np.ndarray, lidar2global: np.ndarray,
                 rng: np.random.Generator, config: LidarConfig,
                 renderer: str = "numpy") -> tuple[np.ndarray, np.ndarray]:
    """One revolution from the pose ``lidar2global`` (level, z above the ground). ``intensity`` [N] is each
    prism's reflectivity. Returns points float32 [P, 4] (x, y, z, intensity) in this LiDAR's frame and the
    index of the prism each point hit (int64 [P], -1 for the ground). ``renderer``: the ray-cast backend
    (``raycast.RENDERERS``; bit-identical results)."""
    origin = lidar2global[:3, 3]
    yaw = np.arctan2(lidar2global[1, 0], lidar2global[0, 0])
    phi = (np.arange(config.azimuth_steps) + rng.random()) * (2 * np.pi / config.azimuth_steps) - np.pi
    slope = np.tan(np.deg2rad(np.linspace(*config.elevation_deg, config.beams)))
    hits = cast_fans(origin, phi + yaw, slope, prisms, config.max_range, renderer)

    r_scale = np.sqrt(1 + slope ** 2)[None]
    rng_m = hits.s * r_scale
    keep = (rng_m <= config.max_range) & (rng.random(hits.s.shape) >= config.dropout)
    n = int(np.count_nonzero(keep))
    noise = np.clip(rng.standard_normal(n, dtype=np.float32) * config.noise_m, -2 * config.noise_m,
                    2 * config.noise_m)
    jitter = rng.random((2, n), dtype=np.float32)
    if renderer == "warp":
        from .lidar_warp import sweep_returns
        return sweep_returns(GroundTables.of(town), origin, yaw, keep, hits.s, hits.prism, r_scale[0], phi, slope,
                             noise, jitter, intensity, config.max_range)
    flat = np.flatnonzero(keep)
    a_idx, k_idx = np.divmod(flat, config.beams)
    s = hits.s.ravel()[flat]
    r = rng_m.ravel()[flat]
    s = s * (r + noise) / r
    points = np.empty((r.size, 4), np.float32)
    sx, sy = s * np.cos(phi)[a_idx], s * np.sin(phi)[a_idx]
    points[:, 0], points[:, 1], points[:, 2] = sx, sy, s * slope[k_idx]

    prism = hits.prism.ravel()[flat]
    on_ground = np.flatnonzero(prism < 0)
    base = np.append(intensity, 0.0)[prism]  # ground rows (index -1: the appended 0) are set below
    if on_ground.size:
        gx, gy = sx[on_ground], sy[on_ground]
        code = GroundTables.of(town).code(origin[0] + np.cos(yaw) * gx - np.sin(yaw) * gy,
                                          origin[1] + np.sin(yaw) * gx + np.cos(yaw) * gy)
        surface_i, paint_i = ground_intensity_table()
        paint = (code >> 2) & 3
        base[on_ground] = np.where(paint > 0, paint_i[paint], surface_i[code & 3])
    value = base * (1.0 - 0.3 * r / config.max_range) * (0.8 + 0.4 * jitter[0]) + 3.0 * (jitter[1] - 0.5)
    points[:, 3] = np.clip(np.round(value), 0, 255)
    return points, prism
