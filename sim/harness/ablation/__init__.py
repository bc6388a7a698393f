"""Ablation sweeps: a grid of experiment cells, run in parallel, resumed, and summarised.

A *cell* is one experiment: a pure function of (world, route, seed, switches). The grid is

    worlds × routes × seed indices × gps × outliers × false_loops

- Routes: by default each world's default route (its first). Named routes apply to every
  world that defines them (`office.yaml`'s `loop` and `campus.yaml`'s `long_loop` can be
  swept together); a name that no world defines, or a world that defines none of the names,
  is an error.
- GPS: a world without a GPS receiver (`gps.enabled: false`) has only `gps off` cells; the
  switch would change nothing there, so the duplicate cells are not run.
- Seeds: one `np.random.SeedSequence(base_seed)`; seed index `i` takes the state of its
  `i`-th spawned child. A cell's seed depends on the seed index only, never on the switches,
  so the same index drives the same simulated world run (same sensor noise, same route) in
  every configuration: the configurations differ by their switches alone, which is what an
  ablation compares. Spawned children do not depend on how many are spawned, so a sweep
  widened from 3 to 5 seeds keeps its first 3 cells.

Every cell writes its own folder `OUT/cells/<world>.<route>.seed-<i>.gps-<on|off>.
outliers-<on|off>.false-loops-<f>`; the folder appears whole (it is built in
`OUT/cells/.staging` and renamed), with the cell's `metrics.json` and `cell.json` (its
parameters). A cell is done iff its folder holds `metrics.json`; done cells are never
redone, so a sweep that was stopped resumes where it stopped (an interrupt ends the running
cells, keeps the finished ones and still writes the results). A failing cell does not stop
the sweep: its error is kept in `OUT/errors/<cell>.json` and in the results, and it is
tried again by the next run.

Executors: a local process pool (`spawn` workers, one thread each: BLAS, KISS-ICP and ray
casting, so cells do not fight over cores) or Ray tasks (`num_cpus=1` each; local Ray, or
the cluster at `RAY_ADDRESS`). A Ray task returns its folder's files to the driver, which
writes them, so a cluster needs no shared file system for results; the world files must
be at the same path on every node, and linslam installed there. Both executors run the same
cell function on the same cells, hence give the same numbers.

Outputs (written whole or not at all): `OUT/results.csv` (one row per cell × method),
`OUT/results.md` (mean ± std of ATE per method and configuration, per world) and
`OUT/results.png` (grouped bars of the same).

    grid.py        AblationGrid, Cell: the cells, their seeds and folder names
    cells.py       cell functions: the real experiment, or a synthetic stand-in
    executors.py   a local process pool or Ray tasks
    sweep.py       run_ablation: resume, lock, record, then the results
    results.py     results.csv, results.md, results.png
"""

from sim.harness.ablation.cells import CellFunction, run_experiment_cell, synthetic_cell
from sim.harness.ablation.executors import EXECUTORS, SINGLE_THREAD_ENV, CellOutcome, Executor
from sim.harness.ablation.grid import (
    AblationError,
    AblationGrid,
    Cell,
    cell_dir,
    format_fraction,
    parse_fractions,
    parse_names,
    parse_switches,
)
from sim.harness.ablation.results import (
    ATE_METRICS,
    TIMING_COLUMN_PREFIXES,
    collect_results,
    results_markdown,
    write_results,
)
from sim.harness.ablation.sweep import AblationSummary, is_done, run_ablation

__all__ = [
    "ATE_METRICS",
    "EXECUTORS",
    "SINGLE_THREAD_ENV",
    "TIMING_COLUMN_PREFIXES",
    "AblationError",
    "AblationGrid",
    "AblationSummary",
    "Cell",
    "CellFunction",
    "CellOutcome",
    "Executor",
    "cell_dir",
    "collect_results",
    "format_fraction",
    "is_done",
    "parse_fractions",
    "parse_names",
    "parse_switches",
    "results_markdown",
    "run_ablation",
    "run_experiment_cell",
    "synthetic_cell",
    "write_results",
]
