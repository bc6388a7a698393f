"""What a simulation emits, in time order: sensor readings, ground truth, collisions.

Poses are (3,) float64 arrays x, y (m, world frame: ENU at the GPS origin) and θ (rad,
wrapped to [-π, π)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class GroundTruth:
    """The true pose of the robot base at every simulation step."""

    t_s: float
    pose: NDArray[np.float64]


@dataclass(frozen=True)
class LidarScan:
    """One scan: ranges (B,) in m, `inf` for no return; angles (B,) in the base frame."""

    t_s: float
    ranges_m: NDArray[np.float64]
    angles_rad: NDArray[np.float64]


@dataclass(frozen=True)
class GpsFix:
    """A WGS84 fix with its horizontal standard deviation per axis (m)."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    sigma_m: float


@dataclass(frozen=True)
class WheelOdometry:
    """The pose integrated from noisy wheel encoders, starting at the true start pose."""

    t_s: float
    pose: NDArray[np.float64]


@dataclass(frozen=True)
class Collision:
    """The route was stopped: the robot halted at `pose`, just before touching `obstacle`.

    It is the last event of the run; the rest of the route is not driven.
    """

    t_s: float
    pose: NDArray[np.float64]
    obstacle: str


Event = GroundTruth | LidarScan | GpsFix | WheelOdometry | Collision
