"""`linslam run [WORLD]`: the whole pipeline in the loop, one run folder out."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

_DEFAULT_WORLD = Path("worlds/office.yaml")


def run(
    world: Annotated[
        Path, typer.Argument(help="World file (default: the office, its ~100 s loop).")
    ] = _DEFAULT_WORLD,
    route: Annotated[
        str | None, typer.Option(help="Route name (default: the world's first).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulator and of false closures.")] = 0,
    gps: Annotated[bool, typer.Option("--gps/--no-gps", help="GPS in the back-end.")] = True,
    outliers: Annotated[
        bool, typer.Option("--outliers/--no-outliers", help="The §5 outlier module.")
    ] = True,
    false_loops: Annotated[
        float, typer.Option(help="Fraction of verified closures with a false one injected.")
    ] = 0.0,
    refine: Annotated[str, typer.Option(help="none | linear | gauss-newton")] = "linear",
    baselines: Annotated[
        bool, typer.Option("--baselines/--no-baselines", help="Odometry, GTSAM LM/iSAM2/LAGO.")
    ] = True,
    out: Annotated[
        Path | None, typer.Option(help="Run folder (default runs/<world>-<route>-<seed>/).")
    ] = None,
    threads: Annotated[int, typer.Option(help="KISS-ICP and ray-casting threads.")] = 1,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Simulate a route with KISS-ICP and linslam in the loop, run the baselines on the same
    graph, and write trajectories, graph, metrics, plots and report.md into one folder."""
    import signal

    from rich.console import Console
    from rich.table import Table

    from sim.harness.experiment import METHODS, ExperimentConfig, default_run_dir, run_experiment
    from sim.world.config import load_world

    # SIGTERM unwinds like Ctrl-C, so the temporary run folder is removed on the way out.
    def _terminate(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    config = ExperimentConfig(
        world=str(world),
        route=route,
        seed=seed,
        gps=gps,
        outliers=outliers,
        false_loops=false_loops,
        refine=refine,
        baselines=baselines,
    )
    config.validate()
    out_dir = out if out is not None else default_run_dir(config, load_world(world))
    metrics = run_experiment(config, out_dir, progress=progress, threads=threads)

    table = Table(title=f"{metrics['world']}/{metrics['route']} seed {seed}")
    table.add_column("method")
    table.add_column("ATE [m]", justify="right")
    if "ate_enu_m" in metrics:
        table.add_column("ATE ENU [m]", justify="right")
    table.add_column("RPE [m]", justify="right")
    for method in METHODS:
        if method not in metrics["ate_m"]:
            continue
        row = [method, f"{metrics['ate_m'][method]:.4f}"]
        if "ate_enu_m" in metrics:
            enu = metrics["ate_enu_m"].get(method)
            row.append("-" if enu is None else f"{enu:.3f}")
        row.append(f"{metrics['rpe'][method]['translation_m']['rmse']:.4f}")
        table.add_row(*row)
    console = Console(stderr=True)
    console.print(table)
    loops = metrics["loops"]
    console.print(
        f"{metrics['keyframes']} keyframes, {metrics['coincident_sets']} coincident sets, "
        f"loops: {loops['accepted']}/{loops['candidates']} accepted, "
        f"{loops['rejected_by_outliers']} flagged, {loops['false_injected']} injected "
        f"({loops['false_accepted']} false in the solver); "
        f"real-time factor {metrics['realtime_factor']:.1f}x"
    )
    typer.echo(str(out_dir))
