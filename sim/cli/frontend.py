"""`linslam frontend LOG --out DIR`: run the front-end on a recorded log (a log folder
written by `linslam simulate` or `linslam import`, or a CARMEN .log/.log.gz)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def frontend(
    log_dir: Annotated[
        Path, typer.Argument(help="a log folder (`linslam simulate`/`import`) or a CARMEN log")
    ],
    out: Annotated[Path, typer.Option("--out", help="output folder (created; must be empty)")],
    config: Annotated[
        Path | None,
        typer.Option("--config", help="front-end YAML: overrides only what it names"),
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

    from frontends.config import read_frontend_overrides
    from frontends.offline import evaluate_log, write_outputs
    from frontends.recorded import read_recorded_log
    from frontends.sensor_profile import frontend_config_for_log

    log = read_recorded_log(log_dir)
    overrides = read_frontend_overrides(config) if config is not None else {}
    false_loops = {}
    if false_fraction is not None:
        false_loops["fraction"] = false_fraction
    if seed is not None:
        false_loops["seed"] = seed
    if false_loops:
        overrides = {
            **overrides,
            "false_loops": {**overrides.get("false_loops", {}), **false_loops},
        }
    # the sensor's values (its ranges, or those derived from the log) stay unless named
    cfg, _ = frontend_config_for_log(log, overrides)
    with tqdm(total=log.scans, unit="scan", disable=not progress) as bar:
        result = evaluate_log(log, cfg, on_scan=lambda _s: bar.update())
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
