"""`linslam frontend LOGDIR --out DIR`: run the front-end on a recorded log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def frontend(
    log_dir: Annotated[Path, typer.Argument(help="a log folder written by `linslam simulate`")],
    out: Annotated[Path, typer.Option("--out", help="output folder (created; must be empty)")],
    config: Annotated[
        Path | None, typer.Option("--config", help="front-end YAML (default: built-in)")
    ] = None,
    false_fraction: Annotated[
        float | None,
        typer.Option("--false-fraction", help="inject this fraction of false loop closures (§5)"),
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", help="seed of the false-closure injection")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite/--no-overwrite", help="replace a non-empty --out")
    ] = False,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """KISS-ICP odometry, keyframes and loop closures: writes graph.g2o, odometry.tum,
    loops.csv and metrics.json."""
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    from frontends.config import FalseLoopConfig, load_frontend_config
    from frontends.offline import process_log, read_sensor_log, write_outputs

    cfg = load_frontend_config(config)
    if config is None:  # the built-in ranges follow the recorded lidar, as in `linslam run`
        import numpy as np

        scans_path = log_dir / "scans.npz"
        if scans_path.is_file():
            with np.load(scans_path) as npz:
                if {"min_range_m", "max_range_m"} <= set(npz.files):
                    cfg = cfg.for_sensor(float(npz["min_range_m"]), float(npz["max_range_m"]))
    updates = {}
    if false_fraction is not None:
        updates["fraction"] = false_fraction
    if seed is not None:
        updates["seed"] = seed
    if updates:
        false_loops = FalseLoopConfig.model_validate({**cfg.false_loops.model_dump(), **updates})
        cfg = cfg.model_copy(update={"false_loops": false_loops})
    scans = len(read_sensor_log(log_dir).scan_times_s)
    with tqdm(total=scans, unit="scan", disable=not progress) as bar:
        _, result = process_log(log_dir, cfg, on_scan=lambda _s: bar.update())
    write_outputs(result, out, overwrite=overwrite)

    table = Table(title=f"front-end on {log_dir}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    shown = {k: v for k, v in result.metrics.items() if not isinstance(v, dict)}
    shown.update(
        {f"loops.{k}": v for k, v in result.metrics["loops"].items() if not isinstance(v, dict)}
    )
    for key, value in shown.items():
        table.add_row(
            key,
            "-" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value),
        )
    Console(stderr=True).print(table)
    typer.echo(str(out))
