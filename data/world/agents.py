"""The agents: objects of all 10 detection classes with nuScenes-like sizes, placed around the ego's route —
vehicles and cyclists following lanes, pedestrians walking and crossing, parked vehicles, cones and barriers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..classes import DETECTION_CLASSES
from .paths import LEFT, RIGHT, STRAIGHT, Lane, lane_point, pedestrian_route, vehicle_route
from .prisms import Prisms
from .town import BLOCK_CARPARK, LANE_WIDTH, SHOULDER, Town

SIZES: dict[str, tuple[float, float, float]] = {  # mean (w, l, h) of nuScenes annotations, metres
    "car": (1.95, 4.62, 1.73), "truck": (2.51, 6.93, 2.84), "construction_vehicle": (2.85, 6.37, 3.19),
    "bus": (2.94, 11.19, 3.47), "trailer": (2.90, 12.29, 3.87), "barrier": (2.53, 0.50, 0.98),
    "motorcycle": (0.77, 2.11, 1.47), "bicycle": (0.60, 1.70, 1.28), "pedestrian": (0.67, 0.73, 1.77),
    "traffic_cone": (0.41, 0.41, 1.07),
}
CRUISE = {"car": (7.0, 12.0), "truck": (6.0, 10.0), "bus": (6.0, 9.0), "motorcycle": (8.0, 13.0),
          "bicycle": (3.5, 6.0), "pedestrian": (0.9, 1.6)}  # desired speed range, m/s

STATIC, VEHICLE, WALKER = 0, 1, 2  # how an agent moves: not at all, yielding along lanes, along walkways


@dataclass
class AgentCounts:
    """How many agents of each role a scene spawns near the ego's route."""

    moving: dict[str, int] = field(default_factory=lambda: {
        "car": 22, "truck": 3, "bus": 2, "motorcycle": 3, "bicycle": 4, "pedestrian": 22})
    parked: dict[str, int] = field(default_factory=lambda: {
        "car": 10, "truck": 1, "trailer": 3, "construction_vehicle": 2})
    carpark_cars: int = 12
    standing_pedestrians: int = 6
    cone_rows: int = 2
    barrier_rows: int = 2


@dataclass
class Agents:
    """A agents: label [A] (index into DETECTION_CLASSES), size [A, 3] (w, l, h), motion [A] (STATIC /
    VEHICLE / WALKER), path index [A] into ``polylines`` (-1 for static), start arc length s0 [A], cruise
    speed [A], static pose center [A, 2] / yaw [A], yielding priority [A]."""

    label: np.ndarray
    size: np.ndarray
    motion: np.ndarray
    path: np.ndarray
    s0: np.ndarray
    cruise: np.ndarray
    center: np.ndarray
    yaw: np.ndarray
    priority: np.ndarray
    polylines: list[np.ndarray]

    def __len__(self) -> int:
        return int(self.label.size)


class _Builder:
    def __init__(self, town: Town, rng: np.random.Generator, anchors: np.ndarray, horizon: float) -> None:
        self.town, self.rng, self.anchors, self.horizon = town, rng, anchors, horizon
        self.rows: list[dict] = []
        self.polylines: list[np.ndarray] = []

    def size(self, name: str) -> np.ndarray:
        return np.array(SIZES[name]) * self.rng.uniform(0.9, 1.1, size=3)

    def near(self, radius: float = 55.0) -> np.ndarray:
        """A random point within ``radius`` m of a random point of the ego's route."""
        a = self.anchors[self.rng.integers(self.anchors.shape[0])]
        r, t = radius * np.sqrt(self.rng.random()), self.rng.uniform(0, 2 * np.pi)
        return a + r * np.array([np.cos(t), np.sin(t)])

    def lane_near(self, offset_of) -> Lane:
        """A lane position near the route, away from junctions; ``offset_of(lanes)`` picks the offset."""
        town = self.town
        p = self.near()
        _, dx, hx = town.nearest_road(p[:1], 0)
        _, dy, hy = town.nearest_road(p[1:], 1)
        axis = 0 if abs(dx[0]) - hx[0] < abs(dy[0]) - hy[0] else 1
        index = int(town.nearest_road(p[axis:axis + 1], axis)[0][0])
        along = float(p[1 - axis])
        cross_lines, cross_half = (town.road_y, town.half_y) if axis == 0 else (town.road_x, town.half_x)
        c = int(np.argmin(np.abs(cross_lines - along)))
        clear = cross_half[c] + 12.0
        if abs(along - cross_lines[c]) < clear:
            along = cross_lines[c] + np.copysign(clear, along - cross_lines[c])
        lanes = int((town.lanes_x if axis == 0 else town.lanes_y)[index])
        return Lane(axis, index, int(self.rng.choice([-1, 1])), offset_of(lanes), along)

    def add(self, name: str, motion: int, size: np.ndarray, center: np.ndarray, yaw: float,
            polyline: np.ndarray | None = None, s0: float = 0.0, cruise: float = 0.0) -> None:
        path = -1
        if polyline is not None:
            path = len(self.polylines)
            self.polylines.append(polyline)
        self.rows.append(dict(label=DETECTION_CLASSES.index(name), size=size, motion=motion, path=path, s0=s0,
                              cruise=cruise, center=center, yaw=yaw))

    def lane_mover(self, name: str) -> None:
        rng = self.rng
        cruise = rng.uniform(*CRUISE[name])
        cyclist = name == "bicycle"

        def offset_of(lanes: int, turn: int = STRAIGHT, current: float = 0.0) -> float:
            if cyclist:
                return (lanes - 0.5) * LANE_WIDTH + 1.4
            if turn == RIGHT:
                return (lanes - 0.5) * LANE_WIDTH
            if turn == LEFT:
                return 0.5 * LANE_WIDTH
            return (rng.integers(lanes) + 0.5) * LANE_WIDTH

        lane = self.lane_near(offset_of)
        line = vehicle_route(self.town, lane, cruise * self.horizon + 30.0,
                             lambda k: rng.choice([STRAIGHT, LEFT, RIGHT], p=[0.5, 0.25, 0.25]), offset_of)
        d = line[1] - line[0]
        self.add(name, VEHICLE, self.size(name), line[0], float(np.arctan2(d[1], d[0])), line, 0.0, cruise)

    def kerb_spot(self, margin: float = 0.0) -> tuple[np.ndarray, float, Lane]:
        """A shoulder position (parking strip) near the route and the heading of its lane."""
        lane = self.lane_near(lambda lanes: lanes * LANE_WIDTH + SHOULDER / 2 + margin)
        h = np.array([0.0, lane.sign]) if lane.axis == 0 else np.array([lane.sign, 0.0])
        return lane_point(self.town, lane), float(np.arctan2(h[1], h[0])), lane

    def walker(self, moving: bool) -> None:
        rng, town = self.rng, self.town
        p = self.near()
        i = int(town.nearest_road(p[:1], 0)[0][0])
        j = int(town.nearest_road(p[1:], 1)[0][0])
        sx, sy = (int(v) for v in rng.choice([-1, 1], size=2))
        cruise = rng.uniform(*CRUISE["pedestrian"]) if moving else 0.0
        line = pedestrian_route(town, rng, i, j, sx, sy, cruise * self.horizon + 40.0)
        s0 = rng.uniform(0.0, 30.0)
        seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
        k = int(np.searchsorted(np.cumsum(seg), s0))
        k = min(k, seg.size - 1)
        d = line[k + 1] - line[k]
        if moving:
            self.add("pedestrian", WALKER, self.size("pedestrian"), line[k], float(np.arctan2(d[1], d[0])),
                     line, s0, cruise)
        else:
            self.add("pedestrian", STATIC, self.size("pedestrian"), line[k] + rng.normal(0, 0.5, 2),
                     rng.uniform(-np.pi, np.pi))

    def carpark_cars(self, n: int) -> None:
        town, rng = self.town, self.rng
        blocks = np.argwhere(town.block_kind == BLOCK_CARPARK)
        if blocks.size == 0:
            return
        centres = np.stack([(town.road_x[blocks[:, 0]] + town.road_x[blocks[:, 0] + 1]) / 2,
                            (town.road_y[blocks[:, 1]] + town.road_y[blocks[:, 1] + 1]) / 2], axis=1)
        dist = np.min(np.linalg.norm(centres[:, None] - self.anchors[None], axis=2), axis=1)
        bi, bj = blocks[np.argmin(dist)]
        x0, x1, y0, y1 = town.block_interior(int(bi), int(bj))
        slots = [(x, y) for y in np.arange(y0 + 4.0, y1 - 3.0, 7.0) for x in np.arange(x0 + 2.0, x1 - 2.0, 2.8)]
        for k in rng.permutation(len(slots))[:n]:
            name = "trailer" if rng.random() < 0.08 else "car"
            yaw = np.pi / 2 + (np.pi if rng.random() < 0.5 else 0.0) + rng.normal(0, 0.05)
            if name == "trailer":
                yaw = 0.0
            self.add(name, STATIC, self.size(name), np.array(slots[k]), float(yaw))

    def row(self, name: str, count: int, spacing: float, margin: float, turn: float) -> None:
        """``count`` static objects in a line along a shoulder, ``turn`` rad from the lane heading."""
        p, yaw, lane = self.kerb_spot(margin)
        h = np.array([np.cos(yaw), np.sin(yaw)])
        for k in range(count):
            q = p + h * k * spacing + self.rng.normal(0, 0.05, 2)
            if self.town.near_junction(q, 2.0):
                break
            self.add(name, STATIC, self.size(name), q, float(yaw + turn + self.rng.normal(0, 0.05)))


def spawn_agents(town: Town, rng: np.random.Generator, ego_route: np.ndarray, horizon: float,
                 counts: AgentCounts, ego_box: Prisms) -> Agents:
    """Agents around ``ego_route`` (points of the ego's path over the scene) for a scene lasting ``horizon`` s;
    candidates overlapping the ego (``ego_box`` at the start) or an earlier agent are dropped."""
    b = _Builder(town, rng, ego_route, horizon)
    for name, n in counts.moving.items():
        for _ in range(n):
            if name == "pedestrian":
                b.walker(moving=True)
            else:
                b.lane_mover(name)
    for _ in range(counts.standing_pedestrians):
        b.walker(moving=False)
    for name, n in counts.parked.items():
        for _ in range(n):
            p, yaw, _ = b.kerb_spot()
            b.add(name, STATIC, b.size(name), p, yaw)
    b.carpark_cars(counts.carpark_cars)
    for _ in range(counts.cone_rows):
        b.row("traffic_cone", int(rng.integers(5, 9)), 3.0, -SHOULDER / 2 + 0.6, 0.0)
    for _ in range(counts.barrier_rows):
        b.row("barrier", int(rng.integers(3, 6)), 2.6, SHOULDER / 2 - 0.5, np.pi / 2)

    rows = b.rows
    size = np.array([r["size"] for r in rows])
    boxes = Prisms(center=np.array([r["center"] for r in rows]), half=size[:, [1, 0]] / 2,
                   yaw=np.array([r["yaw"] for r in rows]), z0=np.zeros(len(rows)), z1=size[:, 2],
                   kind=np.zeros(len(rows), np.int64))
    keep = _non_overlapping(boxes, ego_box)
    order = np.flatnonzero(keep)
    path_map = {}
    polylines = []
    for k in order:
        if rows[k]["path"] >= 0:
            path_map[rows[k]["path"]] = len(polylines)
            polylines.append(b.polylines[rows[k]["path"]])
    return Agents(
        label=np.array([rows[k]["label"] for k in order], np.int64), size=size[order],
        motion=np.array([rows[k]["motion"] for k in order], np.int64),
        path=np.array([path_map.get(rows[k]["path"], -1) for k in order], np.int64),
        s0=np.array([rows[k]["s0"] for k in order]), cruise=np.array([rows[k]["cruise"] for k in order]),
        center=boxes.center[order], yaw=boxes.yaw[order], priority=rng.permutation(order.size).astype(np.int64),
        polylines=polylines)


def _non_overlapping(boxes: Prisms, ego_box: Prisms, margin: float = 0.3) -> np.ndarray:
    """Greedy keep-mask: box k survives if it overlaps neither the ego nor any surviving earlier box."""
    grown = Prisms(boxes.center, boxes.half + margin, boxes.yaw, boxes.z0, boxes.z1, boxes.kind)
    hit_ego = grown.overlaps(ego_box)[:, 0]
    pair = grown.overlaps(grown)
    keep = np.zeros(len(boxes), bool)
    for k in range(len(boxes)):
        keep[k] = not hit_ego[k] and not pair[k, :k][keep[:k]].any()
    return keep
