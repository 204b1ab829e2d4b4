"""``GroundTables.code`` as a Warp function, and the tables as Warp kernel arguments (in ``ground_code``'s
order after the point)."""

# No ``from __future__ import annotations``: Warp evaluates function annotations.
from typing import Any

from .ground_tables import GroundTables
from .raycast_warp import warp_array, wp


@wp.func
def ground_code(x: wp.float64, y: wp.float64, extent: wp.float64, scale: wp.float64,
                state_x: wp.array(dtype=wp.uint8), state_y: wp.array(dtype=wp.uint8),
                block_x: wp.array(dtype=wp.int16), block_y: wp.array(dtype=wp.int16),
                block_kind: wp.array2d(dtype=wp.int8), rules: wp.array3d(dtype=wp.uint16)) -> int:
    """As ``GroundTables.code`` for one point (same float64 bin arithmetic, truncation, clamp)."""
    last = wp.int64(state_x.shape[0] - 1)
    ix = wp.clamp(wp.int64((x + extent) * scale), wp.int64(0), last)
    iy = wp.clamp(wp.int64((y + extent) * scale), wp.int64(0), last)
    kind = int(block_kind[int(block_x[int(ix)]), int(block_y[int(iy)])])
    return int(rules[int(state_x[int(ix)]), int(state_y[int(iy)]), kind])


def table_arrays(table: GroundTables) -> list[Any]:
    """(extent, scale, state_x, state_y, block_x, block_y, block_kind, rules) as Warp kernel arguments."""
    return [wp.float64(table.extent), wp.float64(table.scale), warp_array(table.state_x, wp.uint8),
            warp_array(table.state_y, wp.uint8), warp_array(table.block_x, wp.int16),
            warp_array(table.block_y, wp.int16), warp_array(table.block_kind, wp.int8),
            warp_array(table.rules, wp.uint16)]
