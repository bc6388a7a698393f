"""The odometry's start-up transient measured against the truth: a route's first scans and
the largest error of the odometry alone over them (`odometry.startup_polish` off or on).
Shared by `benchmarks.odometry_startup` and `tests/test_odometry_startup.py`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frontends.config import FrontEndConfig
from frontends.offline import interpolate_poses, sensor_log_from_events
from frontends.scan_registrar import odometry_over_log
from frontends.sensor_log import SensorLog
from linslam.se2 import SE2
from sim.world.config import LidarConfig, load_world
from sim.world.simulation import Simulation


def first_scans(
    world: str | Path, route: str, seed: int, scans: int
) -> tuple[SensorLog, LidarConfig]:
    """The log of a route's first `scans` scans (the events up to the scan after the last
    one used: the stream is lazy) and the route's lidar."""
    with Simulation(load_world(world), route=route, seed=seed) as sim:
        lidar = sim.world.lidar
        events, seen = [], 0
        for event in sim.run():
            seen += type(event).__name__ == "LidarScan"
            if seen > scans:
                break
            events.append(event)
    return sensor_log_from_events(events), lidar


def worst_startup_errors(
    log: SensorLog, lidar: LidarConfig, startup_polish: bool
) -> tuple[float, float]:
    """Largest position (m) and heading (rad) error of the odometry's poses against the
    truth, both taken relative to their first pose."""
    config = FrontEndConfig().for_sensor(lidar.min_range_m, lidar.max_range_m).odometry
    config = config.model_copy(update={"startup_polish": startup_polish})
    track = odometry_over_log(log, config)
    truth = interpolate_poses(log.truth_times_s, log.truth_poses, log.scan_times_s)
    T0_true, T0_odom = SE2.from_array(truth[0]), SE2.from_array(track.poses[0])
    worst = np.zeros(2)
    for true, odom in zip(truth, track.poses, strict=True):
        error = (T0_true.inverse() @ SE2.from_array(true)).inverse() @ (
            T0_odom.inverse() @ SE2.from_array(odom)
        )
        worst = np.maximum(worst, [np.hypot(error.x, error.y), abs(error.theta)])
    return float(worst[0]), float(worst[1])
