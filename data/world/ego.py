"""The ego vehicle: its size, sensor mounting (nuScenes-like) and its route, which turns at junctions so
left, right and straight driving commands all occur."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .paths import LEFT, RIGHT, STRAIGHT, Lane, vehicle_route
from .town import LANE_WIDTH, Town

EGO_SIZE = (1.73, 4.08, 1.56)   # w, l, h (Renault Zoe), metres
EGO_CENTER_AHEAD = 1.3          # box centre ahead of the ego origin (rear axle, on the ground), metres
LIDAR_MOUNT = (0.94, 0.0, 1.84)  # LiDAR position in the ego frame, metres


def lidar2ego() -> np.ndarray:
    """float64 [4, 4]: LiDAR → ego. As on nuScenes' LIDAR_TOP, LiDAR x points right, y forward, z up."""
    t = np.eye(4)
    t[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = LIDAR_MOUNT
    return t


@dataclass
class EgoPlan:
    """The ego's route polyline [N, 2] (of its origin) and cruise speed (m/s)."""

    route: np.ndarray
    cruise: float


def plan_ego(town: Town, rng: np.random.Generator, horizon: float) -> EgoPlan:
    """A route starting 25–45 m before a junction near the origin, turning left or right there (the choice
    drawn from ``rng``), then straight / left / right at random at later junctions."""
    cruise = float(rng.uniform(7.0, 10.0))
    first = int(rng.choice([LEFT, RIGHT]))
    axis = int(rng.integers(2))
    lines, half = (town.road_x, town.half_x) if axis == 0 else (town.road_y, town.half_y)
    index = int(np.argmin(np.abs(lines)))
    sign = int(rng.choice([-1, 1]))
    lanes = int((town.lanes_x if axis == 0 else town.lanes_y)[index])
    cross_lines, cross_half = (town.road_y, town.half_y) if axis == 0 else (town.road_x, town.half_x)
    c = int(np.argmin(np.abs(cross_lines)))
    along = cross_lines[c] - sign * (cross_half[c] + rng.uniform(25.0, 45.0))

    def lane_offset(n: int, turn: int = STRAIGHT, current: float = 0.0) -> float:
        return (n - 0.5) * LANE_WIDTH if turn == RIGHT else 0.5 * LANE_WIDTH

    start = Lane(axis, index, sign, lane_offset(lanes, first), float(along))
    route = vehicle_route(town, start, cruise * horizon + 60.0,
                          lambda k: first if k == 0 else int(rng.choice([STRAIGHT, LEFT, RIGHT], p=[0.4, 0.3, 0.3])),
                          lane_offset)
    return EgoPlan(route=route, cruise=cruise)
