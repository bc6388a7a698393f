"""The planar differential-drive robot: its motion limits and exact unicycle integration.

The robot is moved kinematically (no dynamics): a speed profile that respects the maximum
speed and acceleration decides how far it goes in each step, and the pose follows exactly.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def limited_step(
    remaining: float, speed: float, max_speed: float, max_accel: float, dt_s: float
) -> tuple[float, float, bool]:
    """One step of a trapezoidal profile towards a stop after `remaining` (m or rad, >= 0).

    Returns (distance covered this step, speed at its end, arrived). The speed rises by at
    most `max_accel * dt_s` per step and follows the braking curve `sqrt(2 a d)` down, so
    the robot decelerates at about `max_accel`; the last step lands exactly on the target
    (its residual speed is below `2 max_accel dt_s`, then zero).
    """
    target = min(max_speed, math.sqrt(2.0 * max_accel * remaining), speed + max_accel * dt_s)
    step = target * dt_s
    if step >= remaining:
        return remaining, 0.0, True
    return step, target, False


def integrate_arcs(
    start_pose: NDArray[np.float64],
    step_distance_m: NDArray[np.float64],
    step_turn_rad: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Poses (N+1, 3) of a unicycle that drives each step along a circular arc.

    Each step moves `step_distance_m[k]` along an arc turning by `step_turn_rad[k]`; the
    chord of that arc has length `d sinc(Δθ/2)` at heading `θ + Δθ/2` (exact, no Euler error).
    """
    theta = start_pose[2] + np.concatenate([[0.0], np.cumsum(step_turn_rad)])
    chord = step_distance_m * np.sinc(step_turn_rad / (2.0 * np.pi))
    mid = theta[:-1] + 0.5 * step_turn_rad
    x = start_pose[0] + np.concatenate([[0.0], np.cumsum(chord * np.cos(mid))])
    y = start_pose[1] + np.concatenate([[0.0], np.cumsum(chord * np.sin(mid))])
    return np.column_stack([x, y, theta])
