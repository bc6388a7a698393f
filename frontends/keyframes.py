"""Keyframe selection: a new keyframe when the robot moved or turned enough.

An in-place rotation moves less than `distance_m` but turns more than `turn_deg`, so it yields
keyframes with near-zero translation: the coincident nodes the back-end merges (§2.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from frontends.config import KeyframeConfig
from linslam.se2 import SE2


@dataclass(frozen=True, eq=False)
class Keyframe:
    """One keyframe: its pose in the odometry frame and its scan, kept for loop closure.

    `points_query`: `(Q, 3)` coarse points registered against other maps.
    `points_map`: `(P, 3)` finer points that other keyframes' scans are registered against.
    """

    index: int
    scan_index: int
    t_s: float
    T_odom_base: SE2
    points_query: NDArray[np.float64]
    points_map: NDArray[np.float64]
    confidence: float


class Keyframer:
    """Decides, scan by scan, whether the robot moved or turned enough for a new keyframe."""

    def __init__(self, config: KeyframeConfig):
        self.config = config
        self._last: SE2 | None = None

    def is_keyframe(self, T_odom_base: SE2) -> bool:
        """True for the first pose and whenever the motion since the last keyframe exceeds
        `distance_m` or `turn_deg`; the pose then becomes the last keyframe's."""
        if self._last is not None:
            step = self._last.inverse() @ T_odom_base
            moved = math.hypot(step.x, step.y) > self.config.distance_m
            turned = abs(step.theta) > self.config.turn_rad
            if not (moved or turned):
                return False
        self._last = T_odom_base
        return True
