"""`linslam ablate`: sweep worlds × routes × seeds × switches, resumable, in parallel.

    linslam ablate WORLD... --seeds N [--routes a,b] [--gps on,off] [--outliers on,off]
        [--false-loops 0,0.1] [--refine none,linear,gauss-newton] [--jobs K]
        [--executor local|ray] [--out DIR]

Cells already in DIR are not redone (an interrupted sweep resumes) unless their resolved
configuration changed (its hash is kept in each cell.json); failed cells are reported and
retried by the next run. Writes DIR/results.csv, results.md and results.png. Exit code 0
when every cell is done, 1 when some failed, 2 on bad arguments, 130 when interrupted
(Ctrl-C or SIGTERM: running cells are ended, finished ones kept, the results marked
partial with the missing cells named).
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Annotated

import typer

from sim.cli.console import ProgressOption


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def ablate(
    worlds: Annotated[
        list[Path], typer.Argument(metavar="WORLD...", help="World files (worlds/*.yaml).")
    ],
    seeds: Annotated[int, typer.Option(min=1, help="Seeds per configuration.")],
    routes: Annotated[
        str | None,
        typer.Option(
            metavar="A,B", help="Routes, each run on every world that has it (default: the first)."
        ),
    ] = None,
    gps: Annotated[str, typer.Option(metavar="on,off", help="GPS switch values.")] = "on",
    outliers: Annotated[
        str, typer.Option(metavar="on,off", help="Outlier rejection (§5) switch values.")
    ] = "on",
    false_loops: Annotated[
        str,
        typer.Option(
            metavar="F,G", help="Fractions of verified loop closures injected false, in [0, 1]."
        ),
    ] = "0",
    jobs: Annotated[
        int | None,
        typer.Option(min=1, metavar="K", help="Parallel cells (default: all cores)."),
    ] = None,
    executor: Annotated[
        str, typer.Option(metavar="local|ray", help="Process pool, or Ray (RAY_ADDRESS).")
    ] = "local",
    out: Annotated[Path, typer.Option(metavar="DIR", help="Sweep folder.")] = Path("runs/ablate"),
    base_seed: Annotated[
        int,
        typer.Option(min=0, help="Seed of the SeedSequence every cell's seed is spawned from."),
    ] = 0,
    refine: Annotated[
        str,
        typer.Option(
            metavar="A,B",
            help="linslam stages to sweep: none (the seed), linear, gauss-newton.",
        ),
    ] = "linear",
    baselines: Annotated[
        bool, typer.Option(help="Also run the GTSAM baselines in every cell.")
    ] = True,
    progress: ProgressOption = True,
) -> None:
    """Run an ablation grid of experiments and summarise ATE per method and configuration."""
    from linslam import REFINE_CHOICES
    from sim.harness.ablation import (
        AblationError,
        AblationGrid,
        CellOutcome,
        parse_fractions,
        parse_names,
        parse_switches,
        run_ablation,
    )
    from sim.harness.progress import Progress

    stages = parse_names(refine, "--refine")
    for stage in stages:
        if stage not in REFINE_CHOICES:
            raise AblationError(
                f"--refine must be one of {', '.join(REFINE_CHOICES)}, not {stage!r}"
            )
    grid = AblationGrid(
        worlds=tuple(str(w) for w in worlds),
        seeds=seeds,
        routes=None if routes is None else parse_names(routes, "--routes"),
        gps=parse_switches(gps, "--gps"),
        outliers=parse_switches(outliers, "--outliers"),
        false_loops=parse_fractions(false_loops, "--false-loops"),
        base_seed=base_seed,
        refine=stages,
        baselines=baselines,
    )
    bars: list[Progress] = []

    def start(to_run: int, done: int) -> None:
        if done:
            typer.echo(f"{done} cells already done in {out}; running the other {to_run}")
        if to_run:
            bars.append(Progress(to_run, "cell", "ablate", enabled=progress))

    def finished(outcome: CellOutcome) -> None:
        if not outcome.ok:
            bars[0].write(f"cell {outcome.name} failed: {outcome.error}")
        bars[0].update(1)

    # SIGTERM (a scheduler, `timeout`) stops the sweep like Ctrl-C: running cells are ended,
    # finished ones kept, the results written; the next run resumes.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        summary = run_ablation(
            grid,
            out,
            jobs=(os.cpu_count() or 1) if jobs is None else jobs,
            executor=executor,  # type: ignore[arg-type]
            on_start=start,
            on_cell=finished,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
        for bar in bars:
            bar.close()
    typer.echo(
        f"{summary.cells} cells: {summary.skipped} already done, {summary.computed} computed, "
        f"{len(summary.failed)} failed -> {summary.results_md}"
    )
    if summary.failed:
        typer.echo(f"failed cells are retried by the next run; errors in {out / 'errors'}")
        raise typer.Exit(1)
