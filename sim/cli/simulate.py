"""`linslam simulate WORLD`: drive a route headless and write a reusable sensor log.

Exit code 0 when the route was driven whole, 3 when the robot stopped before an obstacle
(the log is still written, `collision` in its summary.json), 2 on bad input, 130 when
interrupted (no folder is left behind).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sim.cli.console import ProgressOption

#: The files every log folder holds (`sim.world.recording`).
LOG_MARKERS = ("scans.npz", "summary.json")


def simulate(
    world: Annotated[Path, typer.Argument(help="World file (worlds/*.yaml).")],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            metavar="DIR",
            help="Log folder, written whole or not at all (default: a new "
            "runs/<world>-<route>-<seed>-log-<date>-<time>/).",
        ),
    ] = None,
    route: Annotated[str | None, typer.Option(help="Route name (default: the first).")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of every noise source.")] = 0,
    overwrite: Annotated[
        bool, typer.Option(help="Replace --out if it holds a previous log.")
    ] = False,
    progress: ProgressOption = True,
) -> None:
    """Run a route headless: scans, GPS, wheel odometry and ground truth into one folder."""
    import signal

    from linslam.cli import EXIT_COLLISION
    from sim.errors import ConfigError
    from sim.harness.outputs import check_output_folder, dated_folder
    from sim.harness.progress import Progress
    from sim.world.config import load_world
    from sim.world.recording import record

    def _terminate(signum, frame):  # SIGTERM unwinds like Ctrl-C: no half-written log
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    config = load_world(world)
    if route is not None and route not in config.routes:
        raise ConfigError(f"{world}: no route {route!r} (routes: {', '.join(config.routes)})")
    route_name = config.default_route if route is None else route
    out_dir = out if out is not None else dated_folder(f"{config.name}-{route_name}-{seed}-log")
    check_output_folder(out_dir, overwrite=overwrite, markers=LOG_MARKERS, kind="log folder")
    bars: list[Progress] = []  # opened on the first scan, once the route's duration is known

    def advance(t_s: float, duration_s: float) -> None:
        if not bars:
            bars.append(Progress(round(duration_s, 1), "sim s", config.name, enabled=progress))
        bars[0].update_to(round(t_s, 1))

    try:
        summary = record(config, route, seed, out_dir, progress=advance, overwrite=overwrite)
    finally:
        for bar in bars:
            bar.close()
    collision = summary["collision"]
    stopped = ""
    if collision:
        stopped = f", STOPPED at t={collision['t_s']:.1f} s before hitting {collision['obstacle']}"
    typer.echo(
        f"{summary['world']}/{summary['route']} seed {seed}: "
        f"{summary['sim_seconds']:.1f} s simulated in {summary['wall_seconds']:.1f} s "
        f"({summary['realtime_factor']}x real time), {summary['distance_m']:.0f} m, "
        f"{summary['scans']} scans, {summary['gps_fixes']} GPS fixes{stopped} -> {out_dir}"
    )
    if collision:
        raise typer.Exit(EXIT_COLLISION)
