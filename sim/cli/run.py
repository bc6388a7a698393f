"""`linslam run [WORLD]` or `linslam run --log PATH`: the whole pipeline in the loop (on a
simulated route or a recorded log), one run folder out.

Exit code 0 when the route was driven whole, 3 when the robot stopped before an obstacle
(the run folder is still written whole, with `collision` in metrics.json and report.md),
2 on bad input, 130 when interrupted (no folder is left behind).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sim.cli.console import ProgressOption

_DEFAULT_WORLD = Path("worlds/office.yaml")


def run(
    world: Annotated[
        Path,
        typer.Argument(
            help="World file (default: the office; its `loop` route is 119.5 s simulated)."
        ),
    ] = _DEFAULT_WORLD,
    route: Annotated[
        str | None, typer.Option(help="Route name (default: the world's first).")
    ] = None,
    seed: Annotated[
        int, typer.Option(min=0, help="Seed of the simulator and of false closures.")
    ] = 0,
    gps: Annotated[bool, typer.Option("--gps/--no-gps", help="GPS in the back-end.")] = True,
    outliers: Annotated[
        bool, typer.Option("--outliers/--no-outliers", help="The §5 outlier module.")
    ] = True,
    false_loops: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            metavar="FRACTION",
            help="Fraction of verified closures with a false one injected (§5), in [0, 1].",
        ),
    ] = 0.0,
    refine: Annotated[str, typer.Option(help="none | linear | gauss-newton")] = "linear",
    baselines: Annotated[
        bool, typer.Option("--baselines/--no-baselines", help="Odometry, GTSAM LM/iSAM2/LAGO.")
    ] = True,
    log: Annotated[
        Path | None,
        typer.Option(
            "--log",
            metavar="PATH",
            help="A recorded log instead of a world: a CARMEN .log/.log.gz or a log folder "
            "(`linslam simulate`/`import`).",
        ),
    ] = None,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config",
            metavar="YAML",
            help="A front-end YAML that overrides only what it names (a world's run or a log's).",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            metavar="DIR",
            help="Run folder (default: a new runs/<world>-<route>-<seed>-<date>-<time>/, "
            "or runs/<log>-<seed>-<date>-<time>/).",
        ),
    ] = None,
    overwrite: Annotated[
        bool, typer.Option(help="Replace --out if it holds a previous run.")
    ] = False,
    threads: Annotated[int, typer.Option(min=1, help="KISS-ICP and ray-casting threads.")] = 1,
    progress: ProgressOption = True,
) -> None:
    """Simulate a route (or replay a recorded log) with KISS-ICP and linslam in the loop, run
    the baselines on the same graph, and write trajectories, graph, metrics, plots and
    report.md into one folder."""
    import signal

    from frontends.config import read_frontend_overrides
    from linslam.cli import EXIT_COLLISION
    from linslam.errors import InputError
    from sim.cli.console import results_console
    from sim.harness.experiment import run_experiment
    from sim.harness.run_data import ExperimentConfig, default_run_dir
    from sim.harness.run_folder import check_replaceable
    from sim.world.config import load_world

    # SIGTERM unwinds like Ctrl-C, so the temporary run folder is removed on the way out.
    def _terminate(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    if log is not None and world != _DEFAULT_WORLD:
        raise InputError("give a world or --log, not both", world)
    if log is not None and route is not None:
        raise InputError("--route names a world's route; a log has one", log)
    config = ExperimentConfig(
        world=str(world),
        route=route,
        seed=seed,
        gps=gps,
        outliers=outliers,
        false_loops=false_loops,
        refine=refine,
        baselines=baselines,
        log=None if log is None else str(log),
    )
    config.validate()
    overrides = read_frontend_overrides(config_file) if config_file is not None else None
    if out is not None:
        out_dir = out
    else:
        out_dir = default_run_dir(config, None if log is not None else load_world(world))
    check_replaceable(out_dir, overwrite=overwrite)  # before the work, not after it
    metrics = run_experiment(
        config,
        out_dir,
        progress=progress,
        threads=threads,
        overwrite=overwrite,
        frontend_overrides=overrides,
    )
    console = results_console()
    if metrics["reference"]:
        console.print(results_table(metrics, seed))
    else:
        console.print("no reference trajectory in the log: no error metrics")
    loops = metrics["loops"]
    false = "?" if loops["false_accepted"] is None else loops["false_accepted"]
    console.print(
        f"{metrics['keyframes']} keyframes, {metrics['coincident_sets']} coincident sets, "
        f"loop closures: {loops['accepted']} of {loops['candidates']} candidates accepted, "
        f"{loops['rejected_by_outliers']} flagged by the outlier module, "
        f"{loops['false_injected']} injected ({false} false in the solver); "
        f"{metrics['scans_per_s']:.1f} scans/s, real-time factor "
        f"{metrics['realtime_factor']:.1f}x"
    )
    worse = metrics.get("worse_than_odometry") or []
    if worse:
        console.print(f"worse than odometry (ATE): {', '.join(worse)}")
    collision = metrics.get("collision")
    typer.echo(str(out_dir))
    if collision:
        typer.echo(
            f"linslam run: the route stopped early at t = {collision['t_s']:.1f} s before "
            f"hitting {collision['obstacle']}; the folder holds the run up to there",
            err=True,
        )
        raise typer.Exit(EXIT_COLLISION)


def results_table(metrics: dict, seed: int):
    """The console's table of a run: ATE, ATE in ENU (GPS worlds) and RPE per method."""
    from rich.table import Table

    from sim.harness.run_data import METHODS

    table = Table(title=f"{metrics['world']}/{metrics['route']} seed {seed}")
    table.add_column("method")
    table.add_column("ATE [m]", justify="right")
    if "ate_enu_m" in metrics:
        table.add_column("ATE ENU [m]", justify="right")
    table.add_column("RPE trans [m]", justify="right")
    table.add_column("RPE rot [deg]", justify="right")
    table.add_column("χ² (g2o)", justify="right")
    worse = set(metrics.get("worse_than_odometry") or [])
    for method in METHODS:
        if method not in metrics["ate_m"]:
            continue
        name = f"{method} (worse than odometry)" if method in worse else method
        row = [name, f"{metrics['ate_m'][method]:.4f}"]
        if "ate_enu_m" in metrics:
            enu = metrics["ate_enu_m"].get(method)
            row.append("-" if enu is None else f"{enu:.3f}")
        rpe = metrics["rpe"][method]
        row.append(f"{rpe['translation_m']['rmse']:.4f}")
        row.append(f"{rpe['rotation_deg']['rmse']:.3f}")
        chi2 = metrics.get("chi2", {}).get(method)
        row.append("-" if chi2 is None else f"{chi2:.5g}")
        table.add_row(*row)
    return table
