"""The front-end's first stage: each scan registered by the lidar odometry, nothing else.

The odometry (`frontends.odometry.KissOdometry`) depends only on the scans and the wheel
odometry, never on keyframes, closures or the back-end's estimate, so it can run apart from
the rest of the front-end: in another process, ahead of it (`sim.harness.overlap`). A
`RegisteredScan` carries what the rest reads of the odometry after that scan (its step,
the wheel gate's σ, the typical fit, the fallbacks so far), so `FrontEnd.process_registered`
gives the same results whether the registration ran inline or elsewhere.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from frontends.config import OdometryConfig
from frontends.odometry import KissOdometry, OdometryStep, scan_to_points
from linslam.errors import InputError
from linslam.se2 import SE2


@dataclass(frozen=True)
class RegisteredScan:
    """One scan after the odometry: its step, and the odometry's state once it registered."""

    t_s: float
    step: OdometryStep
    wheel_sigma: tuple[float, float] | None  # `KissOdometry.wheel_sigma()` after this scan
    typical_fit: tuple[float, float, float] | None  # `KissOdometry.typical_fit()` after it
    fallbacks: int  # `KissOdometry.fallbacks` after it
    odometry_s: float  # wall seconds this registration took


class ScanRegistrar:
    """Turns scans (ranges, angles, the wheel pose) into `RegisteredScan`s, in time order."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        self.odometry = KissOdometry(config)
        self._last_wheel: SE2 | None = None
        self._last_t_s: float | None = None

    def register(
        self,
        t_s: float,
        ranges_m: NDArray[np.floating],
        angles_rad: NDArray[np.floating],
        wheel_pose: NDArray[np.floating] | None = None,
    ) -> RegisteredScan:
        """Register one scan (arguments as `FrontEnd.process_scan`'s).

        Raises:
            InputError: time not increasing, mismatched ranges and angles.
        """
        if self._last_t_s is not None and not t_s > self._last_t_s:
            raise InputError(
                f"scan at t = {t_s} s is not after the previous one ({self._last_t_s} s)"
            )
        c = self.config
        points = scan_to_points(ranges_m, angles_rad, c.min_range_m, c.max_range_m)
        guess = None
        if wheel_pose is not None:
            wheel = SE2.from_array(wheel_pose)
            if self._last_wheel is not None and c.initial_guess == "wheel":
                guess = self._last_wheel.inverse() @ wheel
            self._last_wheel = wheel
        start = time.perf_counter()
        step = self.odometry.register_scan(points, guess)
        seconds = time.perf_counter() - start
        self._last_t_s = t_s
        return RegisteredScan(
            t_s=float(t_s),
            step=step,
            wheel_sigma=self.odometry.wheel_sigma(),
            typical_fit=self.odometry.typical_fit(),
            fallbacks=self.odometry.fallbacks,
            odometry_s=seconds,
        )
