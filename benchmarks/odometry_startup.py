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

from rich.console import Console
from rich.table import Table

from sim.harness.startup import first_scans, worst_startup_errors
from sim.world.config import load_world

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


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
        log, lidar = first_scans(WORLDS / f"{world}.yaml", route, args.seed, args.scans)
        cells = []
        for polish in (False, True):
            position, heading = worst_startup_errors(log, lidar, polish)
            cells.append(f"{position:.3f} / {1e3 * heading:.1f}")
        table.add_row(f"{world}/{route}", *cells)
    Console().print(table)


if __name__ == "__main__":
    main()
