"""Routes through the town: lane-following vehicle routes with turns at junctions, and pedestrian routes along
walkways and over crossings; stored as polylines resampled every ``DS`` m of arc length."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .town import CROSSING_GAP, CROSSING_WIDTH, WALKWAY, Town

DS = 0.1
STRAIGHT, LEFT, RIGHT = 0, 1, 2
LATERAL_ACCEL = 2.0   # m/s², sets the speed limit in curves
BRAKE = 2.0           # m/s², comfortable deceleration ahead of curves


@dataclass
class Lane:
    """Where a route is: on road ``index`` of family ``axis`` (0: vertical roads, x = road_x[index], driving
    along y; 1: horizontal roads, driving along x), direction ``sign`` (±1 along the driving axis),
    ``offset`` m to the right of the centreline, at ``along`` (the driving-axis coordinate)."""

    axis: int
    index: int
    sign: int
    offset: float
    along: float


def _unit(axis: int, sign: int) -> np.ndarray:
    return np.array([0.0, float(sign)]) if axis == 0 else np.array([float(sign), 0.0])


def lane_point(town: Town, lane: Lane) -> np.ndarray:
    """Global xy of ``lane``'s current position."""
    h = _unit(lane.axis, lane.sign)
    r = np.array([h[1], -h[0]])
    centre = (np.array([town.road_x[lane.index], lane.along]) if lane.axis == 0
              else np.array([lane.along, town.road_y[lane.index]]))
    return centre + r * lane.offset


def vehicle_route(town: Town, lane: Lane, length: float, choose_turn, lane_offset) -> np.ndarray:
    """Polyline [N, 2] from ``lane`` over at least ``length`` m. At each junction ``choose_turn(k)`` (k = junction
    count) returns STRAIGHT / LEFT / RIGHT, and ``lane_offset(lanes, turn, offset)`` gives the offset on the
    road taken (``lanes`` per direction there)."""
    pts = [lane_point(town, lane)]
    travelled, k = 0.0, 0
    while travelled < length:
        h = _unit(lane.axis, lane.sign)
        r = np.array([h[1], -h[0]])
        cross_lines = town.road_y if lane.axis == 0 else town.road_x
        cross_half = town.half_y if lane.axis == 0 else town.half_x
        own_half = (town.half_x if lane.axis == 0 else town.half_y)[lane.index]
        entry_along = cross_lines - lane.sign * cross_half
        ahead = np.flatnonzero(lane.sign * (entry_along - lane.along) > 0.5)
        c = ahead[np.argmin(lane.sign * (entry_along[ahead] - lane.along))]
        node_along, hc = cross_lines[c], cross_half[c]
        node = (np.array([town.road_x[lane.index], node_along]) if lane.axis == 0
                else np.array([node_along, town.road_y[lane.index]]))
        entry = node + r * lane.offset - h * hc
        travelled += float(np.linalg.norm(entry - pts[-1]))
        pts.append(entry)
        turn = choose_turn(k)
        k += 1
        cross_lanes = int((town.lanes_y if lane.axis == 0 else town.lanes_x)[c])
        if turn == STRAIGHT:
            exit_ = node + r * lane.offset + h * hc
            travelled += 2 * hc
            pts.append(exit_)
            lane = Lane(lane.axis, lane.index, lane.sign, lane.offset, lane.along + lane.sign * 2 * hc)
            continue
        o_out = lane_offset(cross_lanes, turn, lane.offset)
        theta = np.linspace(0.0, np.pi / 2, 13)[1:, None]
        if turn == RIGHT:
            corner = node + r * own_half - h * hc
            a, b = own_half - lane.offset, hc - o_out
            arc = corner - r * a * np.cos(theta) + h * b * np.sin(theta)
            new_h = r
        else:
            corner = node - r * own_half - h * hc
            a, b = own_half + lane.offset, hc + o_out
            arc = corner + r * a * np.cos(theta) + h * b * np.sin(theta)
            new_h = -r
        travelled += float(np.sum(np.linalg.norm(np.diff(np.vstack([entry, arc]), axis=0), axis=1)))
        pts.extend(arc)
        new_axis = 1 if lane.axis == 0 else 0
        new_sign = int(np.sign(new_h[0] if new_axis == 1 else new_h[1]))
        end = arc[-1]
        lane = Lane(new_axis, c, new_sign, o_out, float(end[0] if new_axis == 1 else end[1]))
    return np.array(pts)


def pedestrian_route(town: Town, rng: np.random.Generator, i: int, j: int, sx: int, sy: int,
                     length: float) -> np.ndarray:
    """Polyline [N, 2] from the walkway corner (sx, sy) ∈ {±1}² of junction (i, j), a random walk along walkways
    and over crossings for at least ``length`` m."""
    def corner(i: int, j: int, sx: int, sy: int) -> np.ndarray:
        return np.array([town.road_x[i] + sx * (town.half_x[i] + WALKWAY / 2),
                         town.road_y[j] + sy * (town.half_y[j] + WALKWAY / 2)])

    mid = CROSSING_GAP + CROSSING_WIDTH / 2
    pts = [corner(i, j, sx, sy)]
    travelled = 0.0
    while travelled < length:
        move = rng.choice(4, p=[0.3, 0.3, 0.2, 0.2])
        if move == 0:    # cross the vertical road i on the crossing at this corner's side
            y = town.road_y[j] + sy * (town.half_y[j] + mid)
            leg = [np.array([pts[-1][0], y]), np.array([town.road_x[i] - sx * (town.half_x[i] + WALKWAY / 2), y])]
            sx = -sx
        elif move == 1:  # cross the horizontal road j
            x = town.road_x[i] + sx * (town.half_x[i] + mid)
            leg = [np.array([x, pts[-1][1]]), np.array([x, town.road_y[j] - sy * (town.half_y[j] + WALKWAY / 2)])]
            sy = -sy
        elif move == 2:  # walk along y to the next junction on this side
            j = int(np.clip(j + sy, 0, town.road_y.size - 1))
            sy = -sy
            leg = []
        else:            # walk along x
            i = int(np.clip(i + sx, 0, town.road_x.size - 1))
            sx = -sx
            leg = []
        leg.append(corner(i, j, sx, sy))
        for p in leg:
            travelled += float(np.linalg.norm(p - pts[-1]))
            pts.append(p)
    return np.array(pts)


@dataclass
class PathBank:
    """Paths resampled every ``DS`` m, packed: path a owns samples ``offset[a]:offset[a+1]``."""

    xy: np.ndarray       # float64 [N, 2]
    yaw: np.ndarray      # float64 [N], unwrapped along each path
    vmax: np.ndarray     # float64 [N] speed limit from curvature and braking ahead, m/s
    offset: np.ndarray   # int64 [A + 1]

    @staticmethod
    def build(polylines: list[np.ndarray], cruise: np.ndarray) -> PathBank:
        """Resample ``polylines`` (each [n ≥ 1, 2]); speed limits from curvature, capped at ``cruise`` [A]."""
        xy, yaw, vmax, offset = [], [], [], [0]
        for line, v_cruise in zip(polylines, cruise):
            p, h = resample_polyline(line)
            kappa = np.abs(np.gradient(h, DS)) if p.shape[0] > 1 else np.zeros(1)
            with np.errstate(divide="ignore"):
                v = np.minimum(v_cruise, np.sqrt(LATERAL_ACCEL / np.maximum(kappa, 1e-9)))
            s = np.arange(p.shape[0]) * DS
            # v(s)² ≤ v(s')² + 2·BRAKE·(s' − s) for every s' ≥ s: a reverse running minimum
            u = np.minimum.accumulate((v ** 2 + 2 * BRAKE * s)[::-1])[::-1]
            xy.append(p)
            yaw.append(h)
            vmax.append(np.sqrt(np.maximum(u - 2 * BRAKE * s, 0.0)))
            offset.append(offset[-1] + p.shape[0])
        return PathBank(np.concatenate(xy), np.concatenate(yaw), np.concatenate(vmax), np.array(offset))

    def length(self) -> np.ndarray:
        """float64 [A] arc length of each path."""
        return (np.diff(self.offset) - 1) * DS

    def at(self, path: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position [B, 2], heading [B] and speed limit [B] of paths ``path`` [B] at arc lengths ``s`` [B]
        (clamped to the path)."""
        n = np.diff(self.offset)[path]
        f = np.clip(s / DS, 0.0, np.maximum(n - 1, 0).astype(np.float64))
        i0 = np.minimum(np.floor(f).astype(np.int64), np.maximum(n - 2, 0))
        w = np.clip(f - i0, 0.0, 1.0)
        a = self.offset[path] + i0
        b = np.minimum(a + 1, self.offset[path] + n - 1)
        xy = self.xy[a] * (1 - w)[:, None] + self.xy[b] * w[:, None]
        yaw = self.yaw[a] * (1 - w) + self.yaw[b] * w
        return xy, yaw, np.minimum(self.vmax[a], self.vmax[b])


def resample_polyline(line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points every DS m along ``line`` and the unwrapped heading there."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    line = line[keep]
    if line.shape[0] < 2:
        return line[:1].copy(), np.zeros(1)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.arange(0.0, cum[-1], DS)
    p = np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], axis=1)
    seg_idx = np.clip(np.searchsorted(cum, s, "right") - 1, 0, line.shape[0] - 2)
    d = line[seg_idx + 1] - line[seg_idx]
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # headings of the polyline's segments, smoothed over ±1 m so arcs of 12 chords curve continuously
    k = int(1.0 / DS)
    padded = np.concatenate([np.full(k, heading[0]), heading, np.full(k, heading[-1])])
    smooth = np.convolve(padded, np.ones(2 * k + 1) / (2 * k + 1), mode="valid")
    return p, smooth
