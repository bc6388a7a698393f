"""Front-end settings derived from a recorded log's own statistics.

    profile = sensor_profile(log)                  # range distribution, beams, scan spacing
    config = config_for_log(log)                   # FrontEndConfig with the derived values
    config = config_for_log(log, user_overrides)   # a user's YAML overrides only what it names

The built-in defaults suit the simulator's 720-beam lidars. A recorded log can be far
sparser (180 beams, scans up to a metre and 20° apart) and its sensor's nominal range far
beyond what it sees indoors (80 m written for "no return"); every value set here comes from
the log, with the reason beside it, so the same rule holds for logs never seen here.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from frontends.config import FrontEndConfig, merge_config
from frontends.sensor_log import SensorLog


@dataclass(frozen=True)
class SensorProfile:
    """What a log says about its lidar and its motion."""

    beams: int
    angular_resolution_rad: float  # median spacing of the beam angles
    valid_fraction: float  # share of beams with a return
    range_median_m: float
    range_p99_m: float  # 99th percentile of the valid returns
    range_min_m: float
    step_median_m: float | None  # scan-to-scan motion by the wheel prior (None without one)
    turn_median_rad: float | None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def sensor_profile(log: SensorLog) -> SensorProfile:
    """Range, beam and motion statistics of `log`."""
    ranges = log.ranges_m[np.isfinite(log.ranges_m)]
    if len(ranges) == 0:
        ranges = np.array([math.nan])
    angles = np.sort(np.asarray(log.angles_rad, dtype=np.float64))
    resolution = float(np.median(np.diff(angles))) if len(angles) > 1 else math.nan
    step = turn = None
    wheel = log.wheel_at_scans()
    if wheel is not None and len(wheel) > 1:
        from linslam.se2 import between_batch

        steps = between_batch(wheel[:-1], wheel[1:])
        step = float(np.median(np.hypot(steps[:, 0], steps[:, 1])))
        turn = float(np.median(np.abs(steps[:, 2])))
    return SensorProfile(
        beams=len(angles),
        angular_resolution_rad=resolution,
        valid_fraction=float(np.isfinite(log.ranges_m).mean()),
        range_median_m=float(np.median(ranges)),
        range_p99_m=float(np.percentile(ranges, 99)),
        range_min_m=float(np.min(ranges)),
        step_median_m=step,
        turn_median_rad=turn,
    )


def derived_settings(profile: SensorProfile, has_wheel: bool) -> dict[str, dict[str, Any]]:
    """The front-end values a log's profile sets, as nested sections of `FrontEndConfig`."""
    max_range = profile.range_p99_m
    odometry: dict[str, Any] = {
        # KISS-ICP's adaptive threshold scales a heading error by the max range and its local
        # map reaches that far: the range within which 99% of the returns fall, not the
        # sensor's nominal 80 m "no return" value
        "max_range_m": max_range,
        "min_range_m": 0.0,  # the reader already dropped non-returns
        # KISS-ICP's own rule (its config parser: voxel = max range / 100)
        "voxel_size_m": max_range / 100.0,
        # point-to-point on voxels is coarse against sparse scans; the point-to-line polish
        # is what the measured per-step errors need (docs/decisions.md)
        "point_to_line": True,
        # the polish's robust kernel at the scale of its own residuals (1.345 σ by their MAD)
        # and residuals to the map's local line fit, not to one noisy map point: a fixed 5 cm
        # kernel is 2-5x the residual σ these logs measure (docs/decisions.md)
        "line_huber_m": None,
        "line_anchor": "centroid",
        # the gate's scale is the log's own wheel-vs-registration disagreement; 5σ of it
        # (and a fit worse than the log's typical one) marks a failed registration
        "wheel_gate_sigmas": 5.0 if has_wheel else 0.0,
    }
    # loop closures: the inlier distance is what a wall sampled at the median range by this
    # beam spacing can be matched to (half the chord between neighbouring beams, at least the
    # polish's correspondence gate of 5 cm Huber), so sparse scans are not judged by the dense
    # simulator's 0.2 m
    chord = profile.range_median_m * profile.angular_resolution_rad
    loop_closure: dict[str, Any] = {
        "fine_voxel_m": max(max_range / 100.0, chord),
        # a place within the median range shares most of what the scan sees
        "radius_m": profile.range_median_m,
        # sparse scans far apart: the search must follow the odometry's uncertainty
        "wide_search": True,
    }
    # place recognition's cells and history scale with how far the sensor sees
    median = profile.range_median_m
    place_recognition: dict[str, Any] = (
        {"median_range_m": median} if math.isfinite(median) and median > 0 else {}
    )
    return {
        "odometry": odometry,
        "loop_closure": loop_closure,
        "place_recognition": place_recognition,
    }


def config_for_log(
    log: SensorLog, overrides: dict[str, Any] | None = None
) -> tuple[FrontEndConfig, SensorProfile]:
    """The front-end config for `log`: defaults, then the log's derived values, then the
    user's `overrides` (a nested mapping as in a front-end YAML; only what it names)."""
    profile = sensor_profile(log)
    derived = derived_settings(profile, log.wheel_poses is not None)
    config = merge_config(FrontEndConfig(), derived)
    if overrides:
        config = merge_config(config, overrides)
    return config, profile


def frontend_config_for_log(
    log: SensorLog, overrides: dict[str, Any] | None = None
) -> tuple[FrontEndConfig, SensorProfile]:
    """The front-end config a command uses for `log`, then the user's `overrides`.

    A log that states its lidar's range interval (a `linslam simulate` folder) keeps the
    built-in defaults, which were calibrated on the simulator, with the odometry's ranges
    set to the lidar's; any other log (CARMEN, imported) gets the values derived from it.
    """
    if log.min_range_m is not None and log.max_range_m is not None:
        config = FrontEndConfig().for_sensor(log.min_range_m, log.max_range_m)
        if overrides:
            config = merge_config(config, overrides)
        return config, sensor_profile(log)
    return config_for_log(log, overrides)
