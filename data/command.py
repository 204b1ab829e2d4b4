"""The driving command derived from the ego future, exactly as VAD's nuScenes converter derives it."""

from __future__ import annotations

import numpy as np

from .classes import COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT

COMMAND_THRESHOLD_M = 2.0


def driving_command(ego_future: np.ndarray, mask: np.ndarray) -> int:
    """Command from the ego future [6, 2] (LiDAR origin positions in the key frame's LiDAR frame, where
    +x is to the right) and its mask [6]: lateral offset of the last valid step ≥ 2 m → right (0),
    ≤ -2 m → left (1), else straight (2). VAD repeats the last valid pose past the scene end, so the last
    valid step stands in for the 3 s one; no valid step → straight."""
    valid = np.flatnonzero(np.asarray(mask, dtype=bool))
    if valid.size == 0:
        return COMMAND_STRAIGHT
    lateral = float(ego_future[valid[-1], 0])
    if lateral >= COMMAND_THRESHOLD_M:
        return COMMAND_RIGHT
    if lateral <= -COMMAND_THRESHOLD_M:
        return COMMAND_LEFT
    return COMMAND_STRAIGHT
