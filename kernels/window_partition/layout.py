"""Window geometry shared by every backend (plain Python, no tensors).

Window index per axis = (coord + shift) // window, position inside = (coord + shift) % window, shift = window // 2
per axis when shifted. The X-order sort key is, most significant first,
(batch, wx, wy, wz, ix, iy, iz); the Y-order key is (batch, wy, wx, wz, iy, ix, iz).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class WindowLayout:
    window: tuple[int, int, int]  # (sx, sy, sz)
    shift: tuple[int, int, int]  # (dx, dy, dz)
    num_windows: tuple[int, int, int]  # windows per axis (x, y, z)

    @property
    def key_bound(self) -> int:
        """Keys of batch sample b lie in [b * key_bound, (b + 1) * key_bound)."""
        nx, ny, nz = self.num_windows
        sx, sy, sz = self.window
        return nx * ny * nz * sx * sy * sz


def window_layout(spatial_shape: tuple[int, int, int], window: tuple[int, int, int], shifted: bool) -> WindowLayout:
    z_size, y_size, x_size = spatial_shape
    shift = tuple(w // 2 for w in window) if shifted else (0, 0, 0)
    num = tuple((size - 1 + s) // w + 1 for size, s, w in zip((x_size, y_size, z_size), shift, window))
    return WindowLayout(window=tuple(window), shift=shift, num_windows=num)  # type: ignore[arg-type]


def padded_count(count: int, group_size: int) -> int:
    """Voxels of one sample after padding to a multiple of the group size."""
    return -(-count // group_size) * group_size
