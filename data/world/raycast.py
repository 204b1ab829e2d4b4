"""First-hit ray casting against the flat ground and upright prisms, for sensors whose rays come in vertical fans.

A spinning LiDAR fires all its beams at one azimuth, and a level pinhole camera's pixel column lies in one
vertical plane; either way a set of rays shares a horizontal direction and differs only by slope
(dz per metre of horizontal distance). The BEV problem (ray direction × prism footprint) is solved once per
(direction, prism) pair, only for prisms whose angular extent covers the direction, and then each slope
of the fan picks the prism's front wall or its roof.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .prisms import Prisms

FACE_END, FACE_SIDE, FACE_TOP = 0, 1, 2  # wall across the heading (±l/2), wall along it (±w/2), roof


@dataclass
class Hits:
    """First hits of rays [A, K]: horizontal distance ``s`` (inf: no hit within ``max_s``), prism index
    (-1: ground or nothing), face code (FACE_*; -1 unless a prism was hit)."""

    s: np.ndarray       # float64 [A, K]
    prism: np.ndarray   # int64 [A, K]
    face: np.ndarray    # int8 [A, K]

    @property
    def ground(self) -> np.ndarray:
        """bool [A, K]: the ray ends on the ground."""
        return (self.prism < 0) & np.isfinite(self.s)


def cast_fans(origin: np.ndarray, azimuth: np.ndarray, slope: np.ndarray, prisms: Prisms, max_s: float) -> Hits:
    """Cast rays from ``origin`` (global xyz, z > 0 above the ground) with horizontal directions ``azimuth``
    [A] (radians from +x, global) and slopes ``slope`` [A, K] or [K] (dz/ds). Hits beyond horizontal
    distance ``max_s`` are dropped. Prisms containing the origin are ignored."""
    azimuth = np.asarray(azimuth, dtype=np.float64)
    slope = np.broadcast_to(np.asarray(slope, dtype=np.float64), (azimuth.size, np.shape(slope)[-1]))
    n_a, n_k = slope.shape
    oz = float(origin[2])
    with np.errstate(divide="ignore"):
        s_ground = np.where(slope < 0, oz / -slope, np.inf)
    best = np.where(s_ground <= max_s, s_ground, np.inf).ravel()
    prism_of = np.full(n_a * n_k, -1, np.int64)
    face_of = np.full(n_a * n_k, -1, np.int8)

    pair_az, pair_prism = _candidate_pairs(origin[:2], azimuth, prisms, max_s)
    if pair_az.size:
        s_in, s_out, face = _slab(origin[:2], azimuth[pair_az], prisms.select(pair_prism))
        ok = (s_in < s_out) & (s_in > 0) & (s_in < max_s)
        pair_az, pair_prism, s_in, s_out, face = pair_az[ok], pair_prism[ok], s_in[ok], s_out[ok], face[ok]
        k = slope[pair_az]                                    # [P, K]
        z_in = oz + k * s_in[:, None]
        z0, z1 = prisms.z0[pair_prism][:, None], prisms.z1[pair_prism][:, None]
        wall = (z_in >= z0) & (z_in <= z1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s_top = (z1 - oz) / k
        roof = (z_in > z1) & (k < 0) & (s_top <= s_out[:, None])
        s_hit = np.where(wall, s_in[:, None], np.where(roof, s_top, np.inf))
        hit_face = np.where(wall, face[:, None], FACE_TOP).astype(np.int8)
        key = (pair_az[:, None] * n_k + np.arange(n_k)[None]).ravel()
        s_hit = s_hit.ravel()
        np.minimum.at(best, key, s_hit)
        win = np.isfinite(s_hit) & (s_hit == best[key])
        prism_of[key[win]] = np.repeat(pair_prism, n_k)[win]
        face_of[key[win]] = hit_face.ravel()[win]
    return Hits(s=best.reshape(n_a, n_k), prism=prism_of.reshape(n_a, n_k), face=face_of.reshape(n_a, n_k))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _candidate_pairs(origin_xy: np.ndarray, azimuth: np.ndarray, prisms: Prisms,
                     max_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(direction index, prism index) pairs whose direction lies in the prism's angular extent."""
    if len(prisms) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rel = prisms.center - origin_xy
    dist = np.hypot(rel[:, 0], rel[:, 1])
    near = dist - prisms.radius() < max_s
    inside = prisms.contains_xy(origin_xy[None])[0]
    idx = np.flatnonzero(near & ~inside)
    corners = prisms.select(idx).corners_xy() - origin_xy
    centre_angle = np.arctan2(rel[idx, 1], rel[idx, 0])
    corner_rel = _wrap(np.arctan2(corners[..., 1], corners[..., 0]) - centre_angle[:, None])
    lo = _wrap(centre_angle + corner_rel.min(axis=1))
    hi = lo + (corner_rel.max(axis=1) - corner_rel.min(axis=1))

    order = np.argsort(_wrap(azimuth), kind="stable")
    sorted_az = _wrap(azimuth)[order]
    start1 = np.searchsorted(sorted_az, lo, "left")
    end1 = np.searchsorted(sorted_az, np.minimum(hi, np.pi), "right")
    end2 = np.where(hi >= np.pi, np.searchsorted(sorted_az, hi - 2 * np.pi, "right"), 0)
    starts = np.concatenate([start1, np.zeros_like(end2)])
    counts = np.concatenate([end1 - start1, end2])
    owner = np.concatenate([idx, idx])
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    pos = np.repeat(starts, counts) + (np.arange(total) - first)
    return order[pos], np.repeat(owner, counts)


def _slab(origin_xy: np.ndarray, azimuth: np.ndarray, prisms: Prisms) -> tuple[np.ndarray, ...]:
    """Per pair: entry / exit horizontal distance into the footprint and the entry wall's face code."""
    d = origin_xy - prisms.center
    c, s = np.cos(prisms.yaw), np.sin(prisms.yaw)
    ox, oy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    local = azimuth - prisms.yaw
    dx, dy = np.cos(local), np.sin(local)
    dx = np.where(np.abs(dx) < 1e-12, 1e-12, dx)
    dy = np.where(np.abs(dy) < 1e-12, 1e-12, dy)
    tx1, tx2 = (-prisms.half[:, 0] - ox) / dx, (prisms.half[:, 0] - ox) / dx
    ty1, ty2 = (-prisms.half[:, 1] - oy) / dy, (prisms.half[:, 1] - oy) / dy
    tx_in, ty_in = np.minimum(tx1, tx2), np.minimum(ty1, ty2)
    s_in = np.maximum(tx_in, ty_in)
    s_out = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    face = np.where(tx_in > ty_in, FACE_END, FACE_SIDE).astype(np.int8)
    return s_in, s_out, face
