"""``GroundTables.code`` as a Warp function over the tables bundled in one Warp struct (a kernel argument)."""

# No ``from __future__ import annotations``: Warp evaluates function annotations.
from .ground_tables import GroundTables
from .raycast_warp import warp_array, wp


@wp.struct
class GroundTablesWarp:
    """``GroundTables`` as Warp arrays."""

    extent: wp.float64
    scale: wp.float64
    state_x: wp.array(dtype=wp.uint8)
    state_y: wp.array(dtype=wp.uint8)
    block_x: wp.array(dtype=wp.int16)
    block_y: wp.array(dtype=wp.int16)
    block_kind: wp.array2d(dtype=wp.int8)
    rules: wp.array3d(dtype=wp.uint16)


@wp.func
def ground_code(x: wp.float64, y: wp.float64, g: GroundTablesWarp) -> int:
    """As ``GroundTables.code`` for one point (same float64 bin arithmetic, truncation, clamp)."""
    last = wp.int64(g.state_x.shape[0] - 1)
    ix = wp.clamp(wp.int64((x + g.extent) * g.scale), wp.int64(0), last)
    iy = wp.clamp(wp.int64((y + g.extent) * g.scale), wp.int64(0), last)
    kind = int(g.block_kind[int(g.block_x[int(ix)]), int(g.block_y[int(iy)])])
    return int(g.rules[int(g.state_x[int(ix)]), int(g.state_y[int(iy)]), kind])


def warp_tables(table: GroundTables) -> GroundTablesWarp:
    """The tables as one Warp kernel argument."""
    g = GroundTablesWarp()
    g.extent, g.scale = wp.float64(table.extent), wp.float64(table.scale)
    g.state_x, g.state_y = warp_array(table.state_x, wp.uint8), warp_array(table.state_y, wp.uint8)
    g.block_x, g.block_y = warp_array(table.block_x, wp.int16), warp_array(table.block_y, wp.int16)
    g.block_kind, g.rules = warp_array(table.block_kind, wp.int8), warp_array(table.rules, wp.uint16)
    return g
