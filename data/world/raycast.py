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
RENDERERS = ("numpy", "warp")
"""Ray-cast backends; both give bit-identical results."""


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


@dataclass
class FanPairs:
    """The (direction, prism) pairs of a fan cast whose horizontal ray enters the prism's footprint ahead of
    the origin and within ``max_s``, grouped by direction (stable: within a direction, in candidate order),
    with the BEV entry / exit distances and the entry wall's face code. Pairs of direction a are rows
    ``offsets[a]:offsets[a + 1]``."""

    direction: np.ndarray  # int64 [P], non-decreasing
    prism: np.ndarray      # int64 [P]
    s_in: np.ndarray       # float64 [P]
    s_out: np.ndarray      # float64 [P]
    face: np.ndarray       # int8 [P] FACE_END / FACE_SIDE
    offsets: np.ndarray    # int64 [A + 1]


def fan_pairs(origin_xy: np.ndarray, azimuth: np.ndarray, prisms: Prisms, max_s: float) -> FanPairs:
    """The pairs of rays in directions ``azimuth`` [A] (radians from +x) from ``origin_xy`` [2]; prisms
    containing the origin are ignored."""
    pair_az, pair_prism = _candidate_pairs(origin_xy, azimuth, prisms, max_s)
    s_in, s_out, face = _slab(origin_xy, azimuth[pair_az], prisms.select(pair_prism))
    ok = (s_in < s_out) & (s_in > 0) & (s_in < max_s)
    order = np.flatnonzero(ok)
    order = order[np.argsort(pair_az[order], kind="stable")]
    direction = pair_az[order]
    offsets = np.zeros(azimuth.size + 1, np.int64)
    np.cumsum(np.bincount(direction, minlength=azimuth.size), out=offsets[1:])
    return FanPairs(direction=direction, prism=pair_prism[order], s_in=s_in[order], s_out=s_out[order],
                    face=face[order], offsets=offsets)


def ground_distance(oz: float, slope: np.ndarray, max_s: float) -> np.ndarray:
    """float64, ``slope``'s shape: horizontal distance at which rays of ``slope`` from height ``oz`` meet the
    ground (inf: upward, level, or beyond ``max_s``)."""
    with np.errstate(divide="ignore"):
        s_ground = np.where(slope < 0, oz / -slope, np.inf)
    return np.where(s_ground <= max_s, s_ground, np.inf)


def cast_fans(origin: np.ndarray, azimuth: np.ndarray, slope: np.ndarray, prisms: Prisms, max_s: float,
              renderer: str = "numpy") -> Hits:
    """Cast rays from ``origin`` (global xyz, z > 0 above the ground) with horizontal directions ``azimuth``
    [A] (radians from +x, global) and slopes ``slope`` [A, K] or [K] (dz/ds). Hits beyond horizontal
    distance ``max_s`` are dropped. Prisms containing the origin are ignored. ``renderer`` 'numpy' or 'warp'
    (bit-identical results)."""
    azimuth = np.asarray(azimuth, dtype=np.float64)
    slope = np.broadcast_to(np.asarray(slope, dtype=np.float64), (azimuth.size, np.shape(slope)[-1]))
    if renderer not in RENDERERS:
        raise ValueError(f"renderer: expected one of {RENDERERS}, got {renderer!r}")
    pairs = fan_pairs(np.asarray(origin[:2], np.float64), azimuth, prisms, max_s)
    if renderer == "warp":
        from .raycast_warp import resolve_fans
        return resolve_fans(float(origin[2]), slope, max_s, pairs, prisms)
    return resolve_fans_numpy(float(origin[2]), slope, ground_distance(float(origin[2]), slope, max_s), pairs,
                              prisms)


def resolve_fans_numpy(oz: float, slope: np.ndarray, s_ground: np.ndarray, pairs: FanPairs,
                       prisms: Prisms) -> Hits:
    """First hits of the fans [A, K] (``slope`` float64 [A, K], ground distances ``s_ground`` [A, K]) given
    their pairs: each pair hits the prism's entry wall where the ray's height there lies in z0..z1, else its
    roof if the ray descends onto it before the exit; the nearest hit wins (ties: the ground loses, and among
    prisms the later pair wins)."""
    n_a, n_k = slope.shape
    best = s_ground.copy()
    prism_of = np.full((n_a, n_k), -1, np.int64)
    face_of = np.full((n_a, n_k), -1, np.int8)
    if pairs.direction.size == 0:
        return Hits(s=best, prism=prism_of, face=face_of)
    pair_az, pair_prism, s_in, s_out = pairs.direction, pairs.prism, pairs.s_in, pairs.s_out
    k = slope[pair_az]                                    # [P, K]
    z_in = oz + k * s_in[:, None]
    z0, z1 = prisms.z0[pair_prism][:, None], prisms.z1[pair_prism][:, None]
    wall = (z_in >= z0) & (z_in <= z1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_top = (z1 - oz) / k
    roof = (z_in > z1) & (k < 0) & (s_top <= s_out[:, None])
    s_hit = np.where(wall, s_in[:, None], np.where(roof, s_top, np.inf))
    starts = pairs.offsets[:-1]
    has = np.flatnonzero(pairs.offsets[1:] > starts)
    best[has] = np.minimum(best[has], np.minimum.reduceat(s_hit, starts[has], axis=0))
    win_p, win_k = np.nonzero(np.isfinite(s_hit) & (s_hit == best[pair_az]))
    # assignment in pair order: for repeated (direction, slope) the later pair's value stays
    prism_of[pair_az[win_p], win_k] = pair_prism[win_p]
    face_of[pair_az[win_p], win_k] = np.where(wall[win_p, win_k], pairs.face[win_p], FACE_TOP)
    return Hits(s=best, prism=prism_of, face=face_of)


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
