"""The front-end's first stage: each scan registered by the lidar odometry, nothing else.

The odometry (`frontends.odometry.KissOdometry`) depends only on the scans and the wheel
odometry, never on keyframes, closures or the back-end's estimate, so it can run apart from
the rest of the front-end: in another process, ahead of it (`sim.harness.overlap`). A
`RegisteredScan` carries what the rest reads of the odometry after that scan (its step,
the wheel gate's σ, the typical fit, the fallbacks so far), so `FrontEnd.process_registered`
gives the same results whether the registration ran inline or elsewhere.

The keyframe decision reads only the odometry's poses too, and so does the keyframe step's
second registration (`frontends.uncertainty.step_fit`: the new keyframe's scan point-to-line
onto the previous one's, the step covariance's measurement); given the front-end's keyframe
settings the registrar makes both (`KeyframeStep`), in the same order as the front-end would.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from frontends.config import KeyframeConfig, OdometryConfig
from frontends.keyframes import Keyframer
from frontends.odometry import KissOdometry, OdometryStep, scan_to_points
from frontends.point_to_line import LineAlignment, line_map
from frontends.sensor_log import SensorLog
from frontends.uncertainty import step_fit
from linslam.errors import InputError
from linslam.se2 import SE2


@dataclass(frozen=True)
class KeyframeStep:
    """The keyframe decision for a scan and, for a keyframe after the first, whether its
    step's point-to-line fit onto the previous keyframe's scan was made here (`fitted`) and
    that fit (None where either scan has fewer than 3 points). Not `fitted`: the front-end
    makes it, the same computation (the registrar's `fit_here` decides where it runs)."""

    is_keyframe: bool
    step_fits: bool  # the registrar was told the front-end fits keyframe steps
    fitted: bool = False
    fit: LineAlignment | None = None


@dataclass(frozen=True)
class RegisteredScan:
    """One scan after the odometry: its step, and the odometry's state once it registered."""

    t_s: float
    step: OdometryStep
    wheel_sigma: tuple[float, float] | None  # `KissOdometry.wheel_sigma()` after this scan
    typical_fit: tuple[float, float, float] | None  # `KissOdometry.typical_fit()` after it
    fallbacks: int  # `KissOdometry.fallbacks` after it
    odometry_s: float  # wall seconds this registration took (and the keyframe step's fit)
    valid_beams: int  # the scan's returns within the odometry's range limits
    keyframe: KeyframeStep | None = None  # None: the registrar was given no keyframe settings


class ScanRegistrar:
    """Turns scans (ranges, angles, the wheel pose) into `RegisteredScan`s, in time order;
    with `keyframes`, each with its `KeyframeStep` (`step_fits`: the steps' fits too, as
    `UncertaintyConfig.from_registration` asks, at each keyframe where `fit_here()` says so;
    None: at every one)."""

    def __init__(
        self,
        config: OdometryConfig,
        keyframes: KeyframeConfig | None = None,
        step_fits: bool = False,
        fit_here: Callable[[], bool] | None = None,
    ) -> None:
        self.config = config
        self.odometry = KissOdometry(config)
        self._last_wheel: SE2 | None = None
        self._last_t_s: float | None = None
        self._keyframer = None if keyframes is None else Keyframer(keyframes)
        self._step_fits = step_fits
        self._fit_here = fit_here
        self._last_keyframe: SE2 | None = None
        self._last_scan: NDArray[np.float64] | None = None  # the last keyframe's scan (x, y)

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
        keyframe = None if self._keyframer is None else self._keyframe_step(step)
        seconds = time.perf_counter() - start
        self._last_t_s = t_s
        return RegisteredScan(
            t_s=float(t_s),
            step=step,
            wheel_sigma=self.odometry.wheel_sigma(),
            typical_fit=self.odometry.typical_fit(),
            fallbacks=self.odometry.fallbacks,
            odometry_s=seconds,
            valid_beams=len(points),
            keyframe=keyframe,
        )

    def _keyframe_step(self, step: OdometryStep) -> KeyframeStep:
        assert self._keyframer is not None
        if not self._keyframer.is_keyframe(step.T_odom_base):
            return KeyframeStep(False, self._step_fits)
        scan = step.points_map[:, :2]
        previous, self._last_scan = self._last_scan, scan
        last, self._last_keyframe = self._last_keyframe, step.T_odom_base
        if not self._step_fits or last is None or previous is None:
            return KeyframeStep(True, self._step_fits)
        if self._fit_here is not None and not self._fit_here():
            return KeyframeStep(True, True)
        if len(previous) < 3 or len(scan) < 3:
            return KeyframeStep(True, True, fitted=True)
        fit = step_fit(scan, line_map(previous), last.inverse() @ step.T_odom_base)
        return KeyframeStep(True, True, fitted=True, fit=fit)


@dataclass(frozen=True)
class OdometryTrack:
    """The odometry alone over a log: a pose per scan and what each registration saw."""

    poses: NDArray[np.float64]  # (S, 3) T_odom_base
    valid_beams: NDArray[np.intp]  # (S,)
    confidence: NDArray[np.float64]  # (S,) `scan_confidence`
    fallbacks: int


def odometry_over_log(
    log: SensorLog, config: OdometryConfig, scans: int | None = None
) -> OdometryTrack:
    """The `ScanRegistrar` over the first `scans` scans of `log` (all by default), each
    seeded with the wheel pose as `FrontEnd.process_scan` is: the front-end's odometry
    without keyframes, loop closure or back-end, to measure it alone."""
    registrar = ScanRegistrar(config)
    wheel = log.wheel_at_scans()
    count = log.scans if scans is None else min(int(scans), log.scans)
    poses = np.zeros((count, 3))
    valid = np.zeros(count, dtype=np.intp)
    confidence = np.zeros(count)
    for s in range(count):
        scan = registrar.register(
            float(log.scan_times_s[s]),
            log.ranges_m[s],
            log.angles_rad,
            None if wheel is None else wheel[s],
        )
        poses[s] = scan.step.T_odom_base.as_array()
        valid[s] = scan.valid_beams
        confidence[s] = scan.step.confidence
    return OdometryTrack(poses, valid, confidence, registrar.odometry.fallbacks)
