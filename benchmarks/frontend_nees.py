"""The front-end's covariances against ground truth on every shipped world and route.

    .venv/bin/python -m benchmarks.frontend_nees [--routes world/route ...] [--seed 0] [--gps]
        [--config FRONTEND.yaml]

For each route, the whole pipeline in the loop (as `linslam run`, without the baselines):
`metrics.json`'s `nees` (mean NEES/3 of the odometry and of the true loop-closure
constraints at the true poses; 1 when the covariances are honest, the issue's band
[0.5, 2]), and per axis (x, y, θ) the odometry's mean e²/σ², beside the real-time factor.
With `--gps` the GPS worlds also run GPS off and on and print linslam's aligned ATE both
ways (GPS must not cost local accuracy: on/off ≤ 1.1). About 20 minutes in full on a
2-core machine (the campus long loop is most of it).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from frontends.config import read_frontend_overrides
from frontends.uncertainty import odometry_errors
from sim.harness.evaluation import compute_metrics
from sim.harness.loop import simulate_and_estimate
from sim.harness.run_data import ExperimentConfig
from sim.world.config import load_world

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def shipped_routes() -> list[tuple[str, str]]:
    """Every `(world, route)` of worlds/*.yaml."""
    return [
        (path.stem, route)
        for path in sorted(WORLDS.glob("*.yaml"))
        for route in load_world(path).routes
    ]


def measure(world: str, route: str, seed: int, gps: bool, overrides: dict | None = None) -> dict:
    start = time.perf_counter()
    data = simulate_and_estimate(
        ExperimentConfig(
            world=str(WORLDS / f"{world}.yaml"), route=route, seed=seed, gps=gps, baselines=False
        ),
        progress=False,
        overrides=overrides,
    )
    metrics = compute_metrics(data)
    frontend = data.frontend
    _, errors = odometry_errors(frontend.keyframe_odometry_poses, data.truth)
    covariances = np.array([o.covariance for o in frontend.odometry_constraints])
    per_axis = np.mean(errors**2 / np.diagonal(covariances, axis1=1, axis2=2), axis=0)
    return {
        "nees": metrics["nees"],
        "per_axis": per_axis,
        "ate": metrics["ate_m"]["linslam"],
        "ate_odometry": metrics["ate_m"]["odometry"],
        "rtf": metrics["realtime_factor"],
        "wall_s": time.perf_counter() - start,
        "gps_world": data.world.gps.enabled,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", nargs="*", help="world/route (default: every shipped one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gps", action="store_true", help="GPS worlds: off and on")
    parser.add_argument("--config", type=Path, help="a front-end YAML (as `linslam run --config`)")
    args = parser.parse_args()
    overrides = read_frontend_overrides(args.config) if args.config else None
    routes = [tuple(r.split("/", 1)) for r in args.routes] if args.routes else shipped_routes()
    console = Console()
    table = Table(title=f"front-end NEES/3 against ground truth (seed {args.seed})")
    for column in (
        "world/route", "odometry", "loops", "odo x", "odo y", "odo θ", "odometry ATE m",
        "linslam ATE m",
        "GPS on / off", "RTF",
    ):  # fmt: skip
        table.add_column(column, justify="right")
    for world, route in routes:
        off = measure(world, route, args.seed, gps=False, overrides=overrides)
        ratio = ""
        if args.gps and off["gps_world"]:
            on = measure(world, route, args.seed, gps=True, overrides=overrides)
            ratio = f"{on['ate'] / off['ate']:.2f} ({on['ate']:.4f} m)"
        nees = off["nees"]
        loops = "-" if nees["loops"] is None else f"{nees['loops']:.2f}"
        x, y, theta = off["per_axis"]
        table.add_row(
            f"{world}/{route}", f"{nees['odometry']:.2f}", loops, f"{x:.2f}", f"{y:.2f}",
            f"{theta:.2f}", f"{off['ate_odometry']:.4f}", f"{off['ate']:.4f}", ratio,
            f"{off['rtf']:.1f}",
        )  # fmt: skip
        console.print(
            f"{world}/{route}: odometry {nees['odometry']:.3f}, loops {loops} "
            f"({off['wall_s']:.0f} s)"
        )
    console.print(table)


if __name__ == "__main__":
    main()
