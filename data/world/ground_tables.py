"""The town's ground look-up tables as flat arrays, for sensors that need only a hit's surface and paint: one
look-up per point (no map layers), in numpy or in a Warp kernel, with the same result as ``Town.ground``.

``Town.ground`` bins x and y at ``LUT_STEP``, reads each axis' feature state and block index and then the rule
code of (state x, state y, block kind); this module reads the same tables (``Town._state``, ``_block``,
``_rules``, ``block_kind``), so both always agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .town import LUT_STEP, Town


@dataclass(frozen=True)
class GroundTables:
    """Per axis (x, y): feature state uint8 [B] and block index int16 [B] per bin; block kind int8 [I, J]; rule
    code uint16 [S, S, 3] (surface | paint << 2 | layers << 4); bins start at ``-extent`` with ``1 / scale`` m."""

    state_x: np.ndarray
    state_y: np.ndarray
    block_x: np.ndarray
    block_y: np.ndarray
    block_kind: np.ndarray
    rules: np.ndarray
    extent: float
    scale: float

    @staticmethod
    def of(town: Town) -> GroundTables:
        """The tables of ``town`` (views, no copies)."""
        return GroundTables(state_x=town._state[0], state_y=town._state[1], block_x=town._block[0],
                            block_y=town._block[1], block_kind=town.block_kind, rules=town._rules,
                            extent=float(town.extent), scale=1.0 / LUT_STEP)

    def code(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """uint16 rule codes at global points (x, y) (float64 arrays of one shape [N]); ``code & 3`` is the
        surface, ``(code >> 2) & 3`` the paint."""
        last = self.state_x.size - 1
        ix = np.clip(((x + self.extent) * self.scale).astype(np.int64), 0, last)
        iy = np.clip(((y + self.extent) * self.scale).astype(np.int64), 0, last)
        kind = self.block_kind[self.block_x[ix], self.block_y[iy]]
        return self.rules[self.state_x[ix], self.state_y[iy], kind]
