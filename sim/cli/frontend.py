"""`linslam frontend LOG`: run the front-end on a recorded log (a log folder written by
`linslam simulate` or `linslam import`, or a CARMEN .log/.log.gz)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sim.cli.console import ProgressOption

#: The files every front-end output folder holds (`frontends.offline.write_outputs`).
FRONTEND_MARKERS = ("graph.g2o", "metrics.json", "frontend.yaml")

#: Units of the front-end's metrics in the console table (the key's suffix otherwise says).
_UNITS = {"_m": "m", "_s": "s", "_deg": "deg", "_pct": "%", "_per_100m": "deg/100 m"}


def frontend(
    log_dir: Annotated[
        Path, typer.Argument(help="a log folder (`linslam simulate`/`import`) or a CARMEN log")
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            metavar="DIR",
            help="output folder, written whole or not at all (default: a new "
            "runs/<log>-frontend-<date>-<time>/)",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option("--config", help="front-end YAML: overrides only what it names"),
    ] = None,
    false_loops: Annotated[
        float | None,
        typer.Option(
            "--false-loops",
            min=0.0,
            max=1.0,
            metavar="FRACTION",
            help="fraction of verified closures with a false one injected (§5), in [0, 1]",
        ),
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", min=0, help="seed of the false-closure injection")
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite/--no-overwrite", help="replace --out if it holds a previous output"
        ),
    ] = False,
    progress: ProgressOption = True,
) -> None:
    """KISS-ICP odometry, keyframes and loop closures: writes graph.g2o, odometry.tum,
    loops.csv and metrics.json."""
    from frontends.config import read_frontend_overrides
    from frontends.offline import evaluate_log, write_outputs
    from frontends.recorded import read_recorded_log
    from frontends.sensor_profile import frontend_config_for_log
    from sim.cli.console import results_console
    from sim.harness.outputs import check_output_folder, dated_folder
    from sim.harness.progress import Progress

    log = read_recorded_log(log_dir)  # refuses a missing or corrupt log before any work
    name = Path(log_dir).resolve().name.removesuffix(".gz").removesuffix(".log")
    out_dir = out if out is not None else dated_folder(f"{name}-frontend")
    check_output_folder(
        out_dir, overwrite=overwrite, markers=FRONTEND_MARKERS, kind="front-end output"
    )
    overrides = read_frontend_overrides(config) if config is not None else {}
    injection = {}
    if false_loops is not None:
        injection["fraction"] = false_loops
    if seed is not None:
        injection["seed"] = seed
    if injection:
        overrides = {
            **overrides,
            "false_loops": {**overrides.get("false_loops", {}), **injection},
        }
    # the sensor's values (its ranges, or those derived from the log) stay unless named
    cfg, _ = frontend_config_for_log(log, overrides)
    with Progress(log.scans, "scan", f"front-end {log_dir}", enabled=progress) as bar:
        result = evaluate_log(log, cfg, on_scan=lambda _s: bar.update())
    write_outputs(result, out_dir, overwrite=overwrite)

    from rich.table import Table

    table = Table(title=f"front-end on {log_dir}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("unit")
    shown = {k: v for k, v in result.metrics.items() if not isinstance(v, dict)}
    shown.update(
        {f"loops.{k}": v for k, v in result.metrics["loops"].items() if not isinstance(v, dict)}
    )
    for key, value in shown.items():
        table.add_row(
            key,
            "-" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value),
            _unit(key),
        )
    results_console().print(table)
    typer.echo(str(out_dir))


def _unit(key: str) -> str:
    for suffix, unit in _UNITS.items():
        if key.endswith(suffix):
            return unit
    return ""
