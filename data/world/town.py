"""The town: a Manhattan grid of two-way roads with lanes, dividers, crossings, stop lines, walkways, car parks,
buildings and trees, defined analytically in the global frame (flat ground at z = 0, metres).

Roads run along x (horizontal, at ``road_y``) and along y (vertical, at ``road_x``). A road has 1 or 2 lanes
per direction (right-hand traffic) plus a 2.5 m shoulder on each side (parking, cyclists), then a 3 m
walkway. Between roads lie blocks: buildings on grass, car parks, or parks with trees. Every ground query is
a vectorised function of (x, y), so the map, the LiDAR, the cameras and the occupancy all read one truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .prisms import Prisms

LANE_WIDTH = 3.5
SHOULDER = 2.5
WALKWAY = 3.0
CROSSING_GAP = 0.5    # from the intersection edge to the crossing
CROSSING_WIDTH = 3.0
STOP_LINE_GAP = 0.3   # from the crossing to the stop line
STOP_LINE_WIDTH = 0.5
PAINT_HALF = 0.08     # half width of painted lines
DIVIDER_MASK_HALF = 0.5  # half width of a divider in the BEV map mask (BEVFusion draws 2 px lines)
DASH, DASH_PERIOD = 3.0, 9.0
LUT_STEP = 0.01       # resolution of the per-axis ground tables, metres

# ground surface codes
ROAD, CARPARK, WALK, GRASS = 0, 1, 2, 3
# paint codes
NO_PAINT, WHITE, YELLOW = 0, 1, 2
# block kinds
BLOCK_BUILDINGS, BLOCK_CARPARK, BLOCK_PARK = 0, 1, 2
# static prism kinds
BUILDING, TREE = 0, 1

_FEATURES = ("on", "lanes", "walk", "neg", "cross", "stop", "free", "centre_paint", "lane_paint",
             "centre_mask", "lane_mask", "zebra", "dash")


@dataclass
class Ground:
    """Per-point result of :meth:`Town.ground`: surface, paint and map layers (all [N])."""

    surface: np.ndarray   # uint8 ROAD / CARPARK / WALK / GRASS
    paint: np.ndarray     # uint8 NO_PAINT / WHITE / YELLOW
    layers: np.ndarray    # bool [6, N] in MAP_CLASSES order


class Town:
    """A procedural town, deterministic by ``seed``; covers ``extent`` m around the origin with road lines
    and builds buildings / trees within ``static_radius`` m of the origin."""

    def __init__(self, seed: int, extent: float = 2000.0, static_radius: float = 450.0) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        self.road_x, self.lanes_x = _road_lines(rng, extent)
        self.road_y, self.lanes_y = _road_lines(rng, extent)
        self.half_x = self.lanes_x * LANE_WIDTH + SHOULDER
        self.half_y = self.lanes_y * LANE_WIDTH + SHOULDER
        self.extent = extent
        self._build_tables()
        self.block_kind = rng.choice([BLOCK_BUILDINGS, BLOCK_CARPARK, BLOCK_PARK], p=[0.6, 0.2, 0.2],
                                     size=(self.road_x.size - 1, self.road_y.size - 1)).astype(np.int8)
        self.static = self._static_prisms(rng, static_radius)

    # ---------------------------------------------------------------- geometry of the road grid
    def nearest_road(self, coord: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest road line across ``axis`` (0: vertical roads at x, 1: horizontal at y):
        (index int64, signed offset of ``coord`` from its centreline, half width)."""
        lines = self.road_x if axis == 0 else self.road_y
        half = self.half_x if axis == 0 else self.half_y
        i = np.clip(np.searchsorted(lines, coord), 1, lines.size - 1)
        i -= (coord - lines[i - 1]) < (lines[i] - coord)
        return i, coord - lines[i], half[i]

    def near_junction(self, xy: np.ndarray, margin: float) -> bool:
        """Whether global point ``xy`` [2] is within ``margin`` m of a junction or on its crossings / stop lines."""
        _, dx, hx = self.nearest_road(xy[:1], 0)
        _, dy, hy = self.nearest_road(xy[1:], 1)
        reach = CROSSING_GAP + CROSSING_WIDTH + STOP_LINE_GAP + STOP_LINE_WIDTH + margin
        return bool(abs(dx[0]) < hx[0] + reach and abs(dy[0]) < hy[0] + reach)

    def block_interior(self, i: int, j: int) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of block (i, j) inside its walkways."""
        return (self.road_x[i] + self.half_x[i] + WALKWAY, self.road_x[i + 1] - self.half_x[i + 1] - WALKWAY,
                self.road_y[j] + self.half_y[j] + WALKWAY, self.road_y[j + 1] - self.half_y[j + 1] - WALKWAY)

    # ---------------------------------------------------------------- ground query
    def ground(self, x: np.ndarray, y: np.ndarray) -> Ground:
        """Surface, paint and map layers at global points (x, y) (float arrays of one shape, flattened).

        The layout is separable: every rule is a function of per-axis features (distance to the nearest road
        line across x, across y) and the block kind, so both axes are tabulated at 1 cm and the rules once
        over all feature pairs; a query is a few table look-ups."""
        ix = self._bin(np.asarray(x, dtype=np.float64).ravel())
        iy = self._bin(np.asarray(y, dtype=np.float64).ravel())
        kind = self.block_kind[self._block[0][ix], self._block[1][iy]]
        code = self._rules[self._state[0][ix], self._state[1][iy], kind]
        layers = ((code[None] >> np.arange(4, 4 + 6, dtype=np.uint16)[:, None]) & 1).astype(bool)
        return Ground(surface=(code & 3).astype(np.uint8), paint=((code >> 2) & 3).astype(np.uint8),
                      layers=layers)

    def _bin(self, coord: np.ndarray) -> np.ndarray:
        return np.clip(((coord + self.extent) * (1.0 / LUT_STEP)).astype(np.int64), 0, self._state[0].size - 1)

    def _build_tables(self) -> None:
        """Per-axis feature states and block indices at ``LUT_STEP`` bins, and the rule table over state pairs."""
        coord = -self.extent + (np.arange(int(round(2 * self.extent / LUT_STEP))) + 0.5) * LUT_STEP
        feats, blocks = [], []
        for axis, (lines, lanes) in enumerate(((self.road_x, self.lanes_x), (self.road_y, self.lanes_y))):
            feats.append(self._axis_features(coord, axis))
            blocks.append(np.clip(np.searchsorted(lines, coord) - 1, 0, lines.size - 2).astype(np.int16))
        bits = 1 << np.arange(len(_FEATURES), dtype=np.int64)
        packed = np.concatenate(feats) @ bits
        combos, inverse = np.unique(packed, return_inverse=True)
        inverse = inverse.ravel().astype(np.uint8)
        self._state = (inverse[:coord.size], inverse[coord.size:])
        self._block = tuple(blocks)
        n = combos.size
        unpacked = (combos[:, None] & bits[None]) != 0          # [n, features]
        gx, gy, kind = np.meshgrid(np.arange(n), np.arange(n), np.arange(3), indexing="ij")
        self._rules = _rules(unpacked[gx.ravel()].T, unpacked[gy.ravel()].T, kind.ravel()).reshape(n, n, 3)

    def _axis_features(self, coord: np.ndarray, axis: int) -> np.ndarray:
        """bool [N, len(_FEATURES)] features of positions ``coord`` across the road lines of ``axis``."""
        lanes = self.lanes_x if axis == 0 else self.lanes_y
        i, d, h = self.nearest_road(coord, axis)
        a = np.abs(d)
        along = a - h  # distance from the junction edge when this axis' road is the crossing one
        cross_hi = CROSSING_GAP + CROSSING_WIDTH
        stop_lo = cross_hi + STOP_LINE_GAP
        two = lanes[i] == 2
        f = {
            "on": a < h, "lanes": a < h - SHOULDER, "walk": a < h + WALKWAY, "neg": d < 0,
            "cross": (along >= CROSSING_GAP) & (along < cross_hi),
            "stop": (along >= stop_lo) & (along < stop_lo + STOP_LINE_WIDTH),
            "free": along >= stop_lo + STOP_LINE_WIDTH,
            "centre_paint": a < PAINT_HALF, "lane_paint": two & (np.abs(a - LANE_WIDTH) < PAINT_HALF),
            "centre_mask": a < DIVIDER_MASK_HALF, "lane_mask": two & (np.abs(a - LANE_WIDTH) < DIVIDER_MASK_HALF),
            "zebra": (d - np.floor(d)) < 0.5,
            "dash": (coord / DASH_PERIOD - np.floor(coord / DASH_PERIOD)) < DASH / DASH_PERIOD,
        }
        return np.stack([f[name] for name in _FEATURES], axis=1)

    # ---------------------------------------------------------------- buildings and trees
    def _static_prisms(self, rng: np.random.Generator, radius: float) -> Prisms:
        boxes: list[tuple[float, float, float, float, float, int]] = []  # cx, cy, lx, ly, height, kind
        ni, nj = self.block_kind.shape
        for i in range(ni):
            for j in range(nj):
                x0, x1, y0, y1 = self.block_interior(i, j)
                if min(abs(x0), abs(x1)) > radius or min(abs(y0), abs(y1)) > radius or x1 - x0 < 8 or y1 - y0 < 8:
                    continue
                kind = self.block_kind[i, j]
                if kind == BLOCK_BUILDINGS:
                    boxes += _buildings(rng, x0, x1, y0, y1)
                    boxes += _trees_along(rng, x0, x1, y0, y1)
                elif kind == BLOCK_PARK:
                    n = rng.integers(4, 12)
                    for _ in range(n):
                        boxes.append((rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2),
                                      *(rng.uniform(1.5, 3.0),) * 2, rng.uniform(4.0, 9.0), TREE))
        a = np.array(boxes, dtype=np.float64).reshape(-1, 6)
        return Prisms(center=a[:, :2], half=a[:, 2:4] / 2, yaw=np.zeros(len(a)),
                      z0=np.zeros(len(a)), z1=a[:, 4], kind=a[:, 5].astype(np.int64))


def _rules(fx: np.ndarray, fy: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """The ground rules on per-axis features (rows of ``fx`` / ``fy`` in ``_FEATURES`` order) and block kind:
    uint16 code = surface | paint << 2 | map layer c << (4 + c)."""
    x = dict(zip(_FEATURES, fx))
    y = dict(zip(_FEATURES, fy))
    on_v, on_h = x["on"], y["on"]
    road = on_v | on_h
    walk = ~road & (x["walk"] | y["walk"])
    carpark = ~road & ~walk & (kind == BLOCK_CARPARK)
    arm_v, arm_h = on_v & ~on_h, on_h & ~on_v  # on a vertical / horizontal road, off the junction
    crossing = (arm_v & y["cross"]) | (arm_h & x["cross"])
    # right-hand traffic: incoming lanes of a vertical arm have dx·dy < 0, of a horizontal arm dx·dy > 0
    opposite = x["neg"] != y["neg"]
    stop = (arm_v & x["lanes"] & opposite & y["stop"]) | (arm_h & y["lanes"] & ~opposite & x["stop"])
    free_v, free_h = arm_v & y["free"], arm_h & x["free"]  # divider lines stop before stop lines
    centre_paint = (free_v & x["centre_paint"]) | (free_h & y["centre_paint"])
    lane_paint = ((free_v & x["lane_paint"] & y["dash"]) | (free_h & y["lane_paint"] & x["dash"]))
    divider = ((free_v & (x["centre_mask"] | x["lane_mask"])) | (free_h & (y["centre_mask"] | y["lane_mask"])))
    zebra = crossing & ((arm_v & x["zebra"]) | (arm_h & y["zebra"]))

    paint = np.full(road.shape, NO_PAINT, np.uint16)
    paint[zebra | stop | lane_paint] = WHITE
    paint[centre_paint] = YELLOW
    surface = np.full(road.shape, GRASS, np.uint16)
    surface[road] = ROAD
    surface[carpark] = CARPARK
    surface[walk] = WALK
    code = surface | (paint << 2)
    for c, layer in enumerate((road | carpark, crossing, walk, stop, carpark, divider)):
        code |= layer.astype(np.uint16) << (4 + c)
    return code


def _road_lines(rng: np.random.Generator, extent: float) -> tuple[np.ndarray, np.ndarray]:
    """Sorted road centreline positions covering [-extent, extent] and their lanes per direction."""
    offset = rng.uniform(-40.0, 40.0)
    gaps = rng.uniform(70.0, 120.0, size=int(2 * extent / 70.0) + 2)
    lines = offset - extent + np.cumsum(gaps)
    lines = lines[lines < extent]
    lanes = np.where(rng.random(lines.size) < 0.35, 2, 1)
    return lines, lanes


def _buildings(rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float) -> list:
    """1–3 × 1–2 buildings set back 2–5 m from the walkway."""
    out = []
    setback = rng.uniform(2.0, 5.0)
    x0, x1, y0, y1 = x0 + setback, x1 - setback, y0 + setback, y1 - setback
    nx, ny = rng.integers(1, 4), rng.integers(1, 3)
    xs = np.linspace(x0, x1, nx + 1)
    ys = np.linspace(y0, y1, ny + 1)
    for a, b in zip(xs[:-1], xs[1:]):
        for c, d in zip(ys[:-1], ys[1:]):
            gap = rng.uniform(1.5, 4.0)
            lx, ly = b - a - gap, d - c - gap
            if lx > 4 and ly > 4:
                out.append(((a + b) / 2, (c + d) / 2, lx, ly, rng.uniform(6.0, 30.0), BUILDING))
    return out


def _trees_along(rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float) -> list:
    """Trees in the front-yard strip of a building block, about every 12 m."""
    out = []
    for along, fixed, horizontal in ((np.arange(x0 + 4, x1 - 4, 12.0), (y0 + 1.2, y1 - 1.2), True),
                                     (np.arange(y0 + 4, y1 - 4, 12.0), (x0 + 1.2, x1 - 1.2), False)):
        for p in along:
            for f in fixed:
                if rng.random() < 0.5:
                    size = rng.uniform(1.2, 2.0)
                    cx, cy = (p, f) if horizontal else (f, p)
                    out.append((cx, cy, size, size, rng.uniform(4.0, 8.0), TREE))
    return out
