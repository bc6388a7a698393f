"""`linslam simulate`: drive a route headless and write a reusable sensor log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def simulate(
    world: Annotated[Path, typer.Argument(help="World file (worlds/*.yaml).")],
    out: Annotated[Path, typer.Option("--out", help="Log folder to create (whole or not at all).")],
    route: Annotated[str | None, typer.Option(help="Route name (default: the first).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of every noise source.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing log folder.")] = False,
) -> None:
    """Run a route headless: scans, GPS, wheel odometry and ground truth into --out."""
    from tqdm import tqdm

    from sim.world.config import load_world
    from sim.world.recording import record

    config = load_world(world)
    bars: list[tqdm] = []  # opened on the first scan, once the route's duration is known

    def advance(t_s: float, duration_s: float) -> None:
        if not bars:
            total = round(duration_s, 1)
            bars.append(tqdm(total=total, unit="sim s", desc=config.name, leave=False))
        bars[0].update(round(t_s, 1) - bars[0].n)

    try:
        summary = record(config, route, seed, out, progress=advance, overwrite=overwrite)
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
        f"{summary['scans']} scans, {summary['gps_fixes']} GPS fixes{stopped} -> {out}"
    )
