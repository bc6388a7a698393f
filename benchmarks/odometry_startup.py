"""The odometry's start-up transient on every shipped route, with and without the polish.

    .venv/bin/python -m benchmarks.odometry_startup [--routes world/route ...] [--seed 0]
        [--scans 40]

For each route, the odometry alone (`frontends.scan_registrar.odometry_over_log`, seeded
with the wheel as in the loop) over its first scans, with `odometry.startup_polish` off and on: the
largest position and heading error of its poses against the truth (both relative to their
first pose). KISS-ICP's point-to-point onto a map of a few scans under-reads the first
motion; the polish registers point-to-line until its map is full and rebuilds KISS-ICP's
map at the polished poses. A few seconds per route (40 scans: the first 4 s at 10 Hz,
where the transient is).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from frontends.config import FrontEndConfig
from frontends.offline import interpolate_poses, sensor_log_from_events
from frontends.scan_registrar import odometry_over_log
from linslam.se2 import SE2
from sim.world.config import load_world
from sim.world.simulation import Simulation

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def first_scans(world: str, route: str, seed: int, scans: int):
    """The log of a route's first `scans` scans and the route's lidar."""
    with Simulation(load_world(WORLDS / f"{world}.yaml"), route=route, seed=seed) as sim:
        lidar = sim.world.lidar
        events, seen = [], 0
        for event in sim.run():
            seen += type(event).__name__ == "LidarScan"
            if seen > scans:
                break
            events.append(event)
    return sensor_log_from_events(events), lidar


def worst_errors(log, lidar, startup_polish: bool) -> tuple[float, float]:
    """Largest position (m) and heading (rad) error of the odometry against the truth."""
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--routes", nargs="*", help="world/route (default: every shipped one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scans", type=int, default=40)
    args = parser.parse_args()
    if args.routes:
        routes = [tuple(r.split("/", 1)) for r in args.routes]
    else:
        routes = [
            (path.stem, route)
            for path in sorted(WORLDS.glob("*.yaml"))
            for route in load_world(path).routes
        ]
    table = Table(title=f"odometry over the first {args.scans} scans, seed {args.seed}")
    for column in ("route", "KISS-ICP alone: m / mrad", "with the start-up polish: m / mrad"):
        table.add_column(column)
    for world, route in routes:
        log, lidar = first_scans(world, route, args.seed, args.scans)
        cells = []
        for polish in (False, True):
            position, heading = worst_errors(log, lidar, polish)
            cells.append(f"{position:.3f} / {1e3 * heading:.1f}")
        table.add_row(f"{world}/{route}", *cells)
    Console().print(table)


if __name__ == "__main__":
    main()
