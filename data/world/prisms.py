"""Vertical box prisms: the solid geometry of the world (buildings, trees, agents) in the global frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Prisms:
    """N upright boxes. ``half`` = (half length along the heading, half width across it), metres; the box spans
    z0..z1 m; ``kind`` is the owner's code (a static kind, or a detection label for agents)."""

    center: np.ndarray  # float64 [N, 2] global xy
    half: np.ndarray    # float64 [N, 2]
    yaw: np.ndarray     # float64 [N] heading, radians from +x
    z0: np.ndarray      # float64 [N]
    z1: np.ndarray      # float64 [N]
    kind: np.ndarray    # int64 [N]

    def __len__(self) -> int:
        return int(self.center.shape[0])

    def select(self, index: np.ndarray) -> Prisms:
        """The prisms at ``index`` (bool mask or int indices)."""
        return Prisms(self.center[index], self.half[index], self.yaw[index], self.z0[index], self.z1[index],
                      self.kind[index])

    @staticmethod
    def concat(parts: list[Prisms]) -> Prisms:
        return Prisms(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                        ("center", "half", "yaw", "z0", "z1", "kind")))

    def corners_xy(self) -> np.ndarray:
        """Footprint corners, float64 [N, 4, 2], counter-clockwise."""
        sx = np.array([1.0, -1.0, -1.0, 1.0])
        sy = np.array([1.0, 1.0, -1.0, -1.0])
        lx = sx[None] * self.half[:, :1]
        ly = sy[None] * self.half[:, 1:]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        return np.stack([c * lx - s * ly + self.center[:, :1], s * lx + c * ly + self.center[:, 1:]], axis=-1)

    def radius(self) -> np.ndarray:
        """Footprint circumradius, float64 [N]."""
        return np.hypot(self.half[:, 0], self.half[:, 1])

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        """bool [P, N]: BEV point p (global xy [P, 2]) lies inside footprint n."""
        d = xy[:, None, :] - self.center[None]
        c, s = np.cos(self.yaw)[None], np.sin(self.yaw)[None]
        along = c * d[..., 0] + s * d[..., 1]
        across = -s * d[..., 0] + c * d[..., 1]
        return (np.abs(along) <= self.half[None, :, 0]) & (np.abs(across) <= self.half[None, :, 1])

    def overlaps(self, other: Prisms) -> np.ndarray:
        """bool [N, M]: footprints n and m intersect (separating-axis test on the 4 edge normals)."""
        def axes(p: Prisms) -> np.ndarray:  # [K, 2, 2] unit heading and its normal
            c, s = np.cos(p.yaw), np.sin(p.yaw)
            return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], axis=1)

        a, b = axes(self), axes(other)
        d = other.center[None] - self.center[:, None]                          # [N, M, 2]
        separated = np.zeros((len(self), len(other)), bool)
        for owner_is_self in (True, False):
            ax = a if owner_is_self else b
            for k in range(2):
                u = ax[:, None, k] if owner_is_self else ax[None, :, k]         # [N|1, M|1, 2]
                dist = np.abs(np.sum(d * u, axis=-1))
                ext_a = (self.half[:, None, 0] * np.abs(np.sum(a[:, None, 0] * u, -1))
                         + self.half[:, None, 1] * np.abs(np.sum(a[:, None, 1] * u, -1)))
                ext_b = (other.half[None, :, 0] * np.abs(np.sum(b[None, :, 0] * u, -1))
                         + other.half[None, :, 1] * np.abs(np.sum(b[None, :, 1] * u, -1)))
                separated |= dist > ext_a + ext_b
        return ~separated
