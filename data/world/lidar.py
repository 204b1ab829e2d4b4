"""A 32-beam spinning LiDAR (HDL-32E-like, as on nuScenes) rendered by ray casting against the world."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .prisms import Prisms
from .raycast import cast_fans
from .town import Town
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
                 rng: np.random.Generator, config: LidarConfig) -> tuple[np.ndarray, np.ndarray]:
    """One revolution from the pose ``lidar2global`` (level, z above the ground). ``intensity`` [N] is each
    prism's reflectivity. Returns points float32 [P, 4] (x, y, z, intensity) in this LiDAR's frame and the
    index of the prism each point hit (int64 [P], -1 for the ground)."""
    origin = lidar2global[:3, 3]
    yaw = np.arctan2(lidar2global[1, 0], lidar2global[0, 0])
    phi = (np.arange(config.azimuth_steps) + rng.random()) * (2 * np.pi / config.azimuth_steps) - np.pi
    slope = np.tan(np.deg2rad(np.linspace(*config.elevation_deg, config.beams)))
    hits = cast_fans(origin, phi + yaw, slope, prisms, config.max_range)

    r_scale = np.sqrt(1 + slope ** 2)[None]
    rng_m = hits.s * r_scale
    keep = (rng_m <= config.max_range) & (rng.random(hits.s.shape) >= config.dropout)
    a_idx, k_idx = np.nonzero(keep)
    s = hits.s[a_idx, k_idx]
    r = rng_m[a_idx, k_idx]
    noise = np.clip(rng.standard_normal(r.size, dtype=np.float32) * config.noise_m, -2 * config.noise_m,
                    2 * config.noise_m)
    s = s * (r + noise) / r
    xyz = np.stack([s * np.cos(phi[a_idx]), s * np.sin(phi[a_idx]), s * slope[k_idx]], axis=1)

    prism = hits.prism[a_idx, k_idx]
    base = np.zeros(r.size)
    on_ground = prism < 0
    if on_ground.any():
        g = xyz[on_ground]
        gx = origin[0] + np.cos(yaw) * g[:, 0] - np.sin(yaw) * g[:, 1]
        gy = origin[1] + np.sin(yaw) * g[:, 0] + np.cos(yaw) * g[:, 1]
        ground = town.ground(gx, gy)
        surface_i, paint_i = ground_intensity_table()
        base[on_ground] = np.where(ground.paint > 0, paint_i[ground.paint], surface_i[ground.surface])
    base[~on_ground] = intensity[prism[~on_ground]]
    jitter = rng.random((2, r.size), dtype=np.float32)
    value = base * (1.0 - 0.3 * r / config.max_range) * (0.8 + 0.4 * jitter[0]) + 3.0 * (jitter[1] - 0.5)
    value = np.clip(np.round(value), 0, 255)
    points = np.concatenate([xyz, value[:, None]], axis=1).astype(np.float32)
    return points, prism
