"""Ablation executors: one synthetic grid through the local pool (1 and 2 workers) and Ray.

    .venv/bin/python -m benchmarks.ablation_executors [--seeds 4] [--keyframes 300]

The same cells (campus world names, synthetic pose graphs, outliers on/off, 20 % false
closures, `--seeds` seeds) run four ways into fresh folders: the local spawn pool with one
worker (the baseline), with two, a local Ray of two CPUs, and a resume of the finished
local sweep (nothing to redo: the price of checking and re-aggregating). Times are wall
seconds with the ratio to the one-worker pool beside them; the last column says whether
each executor's results.csv equals the baseline's (timing columns excluded).
"""

from __future__ import annotations

import argparse
import csv
import functools
import os
import tempfile
import time
from pathlib import Path

WORLD = Path(__file__).resolve().parents[1] / "worlds" / "campus.yaml"


def _numbers(path: Path) -> list[dict[str, str]]:
    from sim.harness.ablation.sweep import TIMING_COLUMN_PREFIXES

    with open(path) as handle:
        return [
            {k: v for k, v in row.items() if not k.startswith(TIMING_COLUMN_PREFIXES)}
            for row in csv.DictReader(handle)
        ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4, help="seeds per configuration")
    parser.add_argument("--keyframes", type=int, default=1000, help="keyframes per graph")
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    from sim.harness.ablation.sweep import AblationGrid, run_ablation, synthetic_cell

    grid = AblationGrid(
        worlds=(str(WORLD),), seeds=args.seeds, gps=(False,), outliers=(True, False),
        false_loops=(0.2,),
    )  # fmt: skip
    cell = functools.partial(synthetic_cell, num_keyframes=args.keyframes)
    os.environ.pop("RAY_ADDRESS", None)
    runs = [
        ("local pool, 1 worker", "local", 1, "local1"),
        ("local pool, 2 workers", "local", 2, "local2"),
        ("local Ray, 2 CPUs", "ray", 2, "ray2"),
        ("resume (all done)", "local", 2, "local1"),
    ]
    table = Table(title=f"{len(grid.cells())} cells of {args.keyframes} keyframes")
    for column in ("executor", "wall s", "/ 1 worker", "computed", "same numbers"):
        table.add_column(column)
    with tempfile.TemporaryDirectory(prefix="ablation-bench-") as tmp:
        baseline_s = None
        for label, executor, jobs, folder in runs:
            start = time.perf_counter()
            summary = run_ablation(
                grid, Path(tmp) / folder, jobs=jobs, executor=executor,  # type: ignore[arg-type]
                cell_function=cell,
            )  # fmt: skip
            seconds = time.perf_counter() - start
            baseline_s = baseline_s or seconds
            same = _numbers(summary.results_csv) == _numbers(Path(tmp) / "local1" / "results.csv")
            table.add_row(
                label, f"{seconds:.1f}", f"{seconds / baseline_s:.2f}", str(summary.computed),
                "yes" if same else "NO",
            )  # fmt: skip
    table.caption = f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    Console().print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
