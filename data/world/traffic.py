"""Traffic: agents and the ego advance along their paths at 20 Hz; vehicles keep their desired speed, slow for
curves, and brake for whatever stands in their lane ahead (pedestrians included); pedestrians walk on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .agents import STATIC, VEHICLE, WALKER, Agents
from .paths import PathBank

DT = 0.05             # simulation step = LiDAR sweep period, seconds
ACCEL = 2.0           # m/s²
BRAKE_HARD = 6.0      # m/s², braking for obstacles
MIN_GAP = 2.5         # m kept to the obstacle ahead
LOOKAHEAD = 40.0      # m
LATERAL_CLEARANCE = 0.1  # m; a box ahead that leaves less room than this beside the follower blocks it


@dataclass
class Trajectories:
    """States at steps n = 0 … N-1 (time n·DT from the simulation start) of the A agents and, last, the ego:
    box centre [N, A+1, 2] (global xy), heading yaw [N, A+1], ground velocity [N, A+1, 2] (m/s).
    ``ego_origin`` [N, 2] is the ego's rear-axle point on the ground."""

    center: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    ego_origin: np.ndarray


def simulate(agents: Agents, ego_route: np.ndarray, ego_cruise: float, ego_size: tuple[float, float, float],
             ego_center_ahead: float, steps: int) -> Trajectories:
    """Run ``steps`` steps. The ego follows ``ego_route`` and has right of way over every agent."""
    a = len(agents)
    bank = PathBank.build(agents.polylines + [ego_route], np.concatenate(
        [agents.cruise[agents.path >= 0][np.argsort(agents.path[agents.path >= 0])], [ego_cruise]]))
    path = np.concatenate([agents.path, [len(agents.polylines)]])
    moving = path >= 0
    motion = np.concatenate([agents.motion, [VEHICLE]])
    yields = motion == VEHICLE
    size = np.vstack([agents.size, [ego_size]])          # w, l, h
    ahead_offset = np.zeros(a + 1)
    ahead_offset[a] = ego_center_ahead
    priority = np.concatenate([agents.priority, [a + 1]])
    # vehicles wait for non-vehicles and for the ego in any direction, for other vehicles only when following
    # them (within 30°): waiting on crossing or turning traffic can lock a junction up for good, so crossing
    # vehicles may pass through each other there
    blocking = np.ones(a + 1, bool)
    blocking[:a] = motion[:a] != VEHICLE
    s = np.concatenate([agents.s0, [0.0]])
    v = np.where(motion == WALKER, np.concatenate([agents.cruise, [0.0]]), 0.0)
    v[a] = ego_cruise
    end = np.full(a + 1, np.inf)
    end[moving] = bank.length()[path[moving]]

    center = np.zeros((steps, a + 1, 2))
    yaw = np.zeros((steps, a + 1))
    velocity = np.zeros((steps, a + 1, 2))
    ego_origin = np.zeros((steps, 2))
    static_xy = np.vstack([agents.center, [[0.0, 0.0]]])
    static_yaw = np.concatenate([agents.yaw, [0.0]])
    for n in range(steps):
        xy, h, vmax = static_xy.copy(), static_yaw.copy(), np.zeros(a + 1)
        if moving.any():
            xy[moving], h[moving], vmax[moving] = bank.at(path[moving], s[moving])
        ego_origin[n] = xy[a]
        heading = np.stack([np.cos(h), np.sin(h)], axis=1)
        c = xy + heading * ahead_offset[:, None]
        center[n], yaw[n] = c, h
        velocity[n] = heading * v[:, None]

        gap = _gap_ahead(c, heading, size, priority, blocking)
        v_safe = np.sqrt(np.maximum(2 * BRAKE_HARD * (gap - MIN_GAP), 0.0))
        target = np.minimum(vmax, v_safe)
        v_new = np.where(yields, np.minimum(v + ACCEL * DT, target), v)
        # static agents and movers at the end of their route stand still
        v_new = np.where((motion == STATIC) | (s >= end), 0.0, np.maximum(v_new, 0.0))
        s = s + v_new * DT
        v = v_new
    return Trajectories(center=center, yaw=np.unwrap(yaw, axis=0), velocity=velocity, ego_origin=ego_origin)


def _gap_ahead(c: np.ndarray, heading: np.ndarray, size: np.ndarray, priority: np.ndarray,
               blocking: np.ndarray) -> np.ndarray:
    """Free distance [A] from each box's front to the nearest box ahead in its lane (inf: none). Boxes flagged
    ``blocking`` count in any direction, the others only when heading within 30° of the follower's. Of two
    boxes ahead of each other, only the lower-priority one gives way, so they never wait on each other."""
    rel = c[None] - c[:, None]                                     # [i, j] = c_j - c_i
    along = np.sum(rel * heading[:, None], axis=-1)
    lat = rel[..., 0] * heading[:, None, 1] - rel[..., 1] * heading[:, None, 0]
    cos_signed = heading @ heading.T
    cos_d = np.abs(cos_signed)
    sin_d = np.sqrt(np.maximum(1 - cos_d ** 2, 0.0))
    w, l = size[:, 0], size[:, 1]
    width_j = l[None] * sin_d + w[None] * cos_d                  # j's extent across i's heading
    length_j = l[None] * cos_d + w[None] * sin_d
    ahead = (along > 0) & (along < LOOKAHEAD) & (np.abs(lat) < (w[:, None] + width_j) / 2 + LATERAL_CLEARANCE)
    ahead &= blocking[None] | (cos_signed > np.cos(np.deg2rad(30.0)))
    np.fill_diagonal(ahead, False)
    mutual = ahead & ahead.T
    ahead &= ~(mutual & (priority[:, None] > priority[None]))
    gap = np.where(ahead, along - l[:, None] / 2 - length_j / 2, np.inf)
    return gap.min(axis=1)
