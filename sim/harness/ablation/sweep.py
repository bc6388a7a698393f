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
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import io
import json
import logging
import math
import multiprocessing
import os
import re
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from linslam.formats import atomic_write
from sim.errors import SimError

logger = logging.getLogger(__name__)

Executor = Literal["local", "ray"]
EXECUTORS: tuple[str, ...] = ("local", "ray")

# One thread per worker for every library that would start a pool of its own. Set in the
# environment the workers start with, so it is in force before numpy loads its BLAS.
SINGLE_THREAD_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

# Columns of results.csv that measure the machine, not the method: they differ between runs.
TIMING_COLUMN_PREFIXES: tuple[str, ...] = ("timing_s", "realtime_factor", "cell_seconds")

_KEY_COLUMNS = ("world", "route", "seed_index", "seed", "gps", "outliers", "false_loops")

# The ATE figures summarised in results.md, when the cells have them (see sim.harness.experiment).
ATE_METRICS: dict[str, str] = {
    "ate_m": "after the best rigid alignment to ground truth",
    "ate_enu_m": "each method's output as it is, in the ENU frame (GPS on)",
    "ate_georeferenced_m": "after a rigid fit of the keyframes to their GPS fixes (GPS on)",
}


class AblationError(SimError):
    """A sweep that cannot run as asked: bad grid values, a foreign or locked output folder."""


# --- the grid ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One experiment of the grid: what `run_experiment` needs, plus its place in the grid.

    Attributes:
        world: path of the world YAML file (absolute, so that any worker can read it).
        world_name: the world's name in folder names and results (the file's stem).
        route: the route's name in the world file.
        seed_index: index of the seed in the sweep (0 .. seeds-1).
        seed: the seed of the whole experiment, spawned from the sweep's base seed.
    """

    world: str
    world_name: str
    route: str
    seed_index: int
    seed: int
    gps: bool
    outliers: bool
    false_loops: float
    refine: str = "linear"
    baselines: bool = True

    @property
    def name(self) -> str:
        """The cell's folder name: stable, readable, unique within a sweep."""
        return ".".join(
            [
                _safe_name(self.world_name),
                _safe_name(self.route),
                f"seed-{self.seed_index}",
                f"gps-{_on_off(self.gps)}",
                f"outliers-{_on_off(self.outliers)}",
                f"false-loops-{format_fraction(self.false_loops)}",
            ]
        )

    def parameters(self) -> dict[str, Any]:
        """Everything the cell's result depends on (compared when a sweep resumes)."""
        return {
            "world_name": self.world_name,
            "route": self.route,
            "seed_index": self.seed_index,
            "seed": self.seed,
            "gps": self.gps,
            "outliers": self.outliers,
            "false_loops": self.false_loops,
            "refine": self.refine,
            "baselines": self.baselines,
        }


@dataclass(frozen=True)
class AblationGrid:
    """What to sweep. Validated on construction (`AblationError` names the bad value).

    Attributes:
        worlds: world YAML paths.
        seeds: number of seed indices per configuration (>= 1).
        routes: route names (see the module docstring), or None for each world's default.
        gps, outliers: the switch values to sweep.
        false_loops: fractions of verified loop closures turned false on purpose, in [0, 1].
        base_seed: seed of the `SeedSequence` that every cell's seed is spawned from.
        refine, baselines: passed to every experiment unchanged.
    """

    worlds: tuple[str, ...]
    seeds: int
    routes: tuple[str, ...] | None = None
    gps: tuple[bool, ...] = (True,)
    outliers: tuple[bool, ...] = (True,)
    false_loops: tuple[float, ...] = (0.0,)
    base_seed: int = 0
    refine: str = "linear"
    baselines: bool = True

    def __post_init__(self) -> None:
        if not self.worlds:
            raise AblationError("give at least one world file")
        if not (isinstance(self.seeds, int) and self.seeds >= 1):
            raise AblationError(f"--seeds must be a whole number >= 1, not {self.seeds!r}")
        if not (isinstance(self.base_seed, int) and self.base_seed >= 0):
            raise AblationError(f"--base-seed must be a whole number >= 0, not {self.base_seed!r}")
        for option, values in (
            ("--routes", self.routes),
            ("--gps", self.gps),
            ("--outliers", self.outliers),
            ("--false-loops", self.false_loops),
            ("WORLD", self.worlds),
        ):
            if values is None:
                continue
            if len(values) == 0:
                raise AblationError(f"{option}: give at least one value")
            if len(set(values)) != len(values):
                raise AblationError(f"{option}: a value is listed twice in {list(values)}")
        for fraction in self.false_loops:
            if not (math.isfinite(fraction) and 0.0 <= fraction <= 1.0):
                raise AblationError(
                    f"--false-loops: {fraction!r} is not a fraction of loop closures in [0, 1]"
                )

    def cell_seeds(self) -> list[int]:
        """The experiment seed of each seed index: spawned from one `SeedSequence`."""
        children = np.random.SeedSequence(self.base_seed).spawn(self.seeds)
        return [int(child.generate_state(1, np.uint32)[0]) for child in children]

    def cells(self) -> list[Cell]:
        """Every cell, in grid order (world, route, seed, gps, outliers, false_loops).

        Raises:
            AblationError: an unreadable world, unknown routes, two worlds of one name.
            ConfigError: a world file that is not valid.
        """
        from sim.world.config import load_world

        worlds = []
        for path in self.worlds:
            if not Path(path).is_file():
                raise AblationError(f"{path}: no such world file")
            worlds.append((str(Path(path).resolve()), load_world(path)))
        names = [_safe_name(w.name) for _, w in worlds]
        for name in names:
            if names.count(name) > 1:
                raise AblationError(
                    f"two worlds are named {name!r} (file stems); rename one of the files"
                )
        if self.routes is not None:
            known = {route for _, w in worlds for route in w.routes}
            unknown = [route for route in self.routes if route not in known]
            if unknown:
                raise AblationError(
                    f"--routes: no world defines {', '.join(unknown)} "
                    f"(routes: {', '.join(sorted(known))})"
                )
        seeds = self.cell_seeds()
        cells = []
        for path, world in worlds:
            if self.routes is None:
                routes = [world.default_route]
            else:
                routes = [route for route in self.routes if route in world.routes]
                if not routes:
                    raise AblationError(
                        f"{path}: defines none of --routes {', '.join(self.routes)} "
                        f"(it has {', '.join(world.routes)})"
                    )
            # Without a receiver the GPS switch changes nothing: sweep it only where it can.
            gps_values = self.gps if world.gps.enabled else (False,)
            for route in routes:
                for seed_index, seed in enumerate(seeds):
                    for gps in gps_values:
                        for outliers in self.outliers:
                            for fraction in self.false_loops:
                                cells.append(
                                    Cell(
                                        world=path,
                                        world_name=world.name,
                                        route=route,
                                        seed_index=seed_index,
                                        seed=seed,
                                        gps=gps,
                                        outliers=outliers,
                                        false_loops=float(fraction),
                                        refine=self.refine,
                                        baselines=self.baselines,
                                    )
                                )
        cell_names = [cell.name for cell in cells]
        if len(set(cell_names)) != len(cell_names):
            raise AblationError("two cells would share a folder name; rename a world or route")
        return cells


def format_fraction(value: float) -> str:
    """`0.1 -> "0.1"`, `0.0 -> "0"`: the shortest text that reads back as the same float."""
    return np.format_float_positional(value, trim="-")


def parse_switches(text: str, option: str) -> tuple[bool, ...]:
    """`"on,off" -> (True, False)`; anything but on/off is an `AblationError`."""
    values = []
    for item in _split_list(text, option):
        if item.lower() not in ("on", "off"):
            raise AblationError(f"{option}: {item!r} is not on or off (example: {option} on,off)")
        values.append(item.lower() == "on")
    return tuple(values)


def parse_fractions(text: str, option: str) -> tuple[float, ...]:
    """`"0,0.1" -> (0.0, 0.1)`; each must be a number (range checked by the grid)."""
    values = []
    for item in _split_list(text, option):
        try:
            values.append(float(item))
        except ValueError:
            raise AblationError(
                f"{option}: {item!r} is not a number (example: {option} 0,0.1)"
            ) from None
    return tuple(values)


def parse_names(text: str, option: str) -> tuple[str, ...]:
    """`"loop,tour" -> ("loop", "tour")`."""
    return tuple(_split_list(text, option))


def _split_list(text: str, option: str) -> list[str]:
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise AblationError(f"{option}: expected a comma-separated list, got {text!r}")
    return items


def _on_off(value: bool) -> str:
    return "on" if value else "off"


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-") or "unnamed"


# --- cell functions ---------------------------------------------------------------------------

# A cell function runs one cell into `out_dir` (which does not exist yet) and returns its
# metrics (the metrics.json dict). It must be importable by name (a module-level function or
# a functools.partial of one) so that spawned workers and Ray tasks can load it.
CellFunction = Callable[[Cell, Path], Mapping[str, Any]]


def run_experiment_cell(cell: Cell, out_dir: Path) -> dict[str, Any]:
    """The default cell: the real experiment (simulator, KISS-ICP, linslam, baselines)."""
    from sim.harness.experiment import ExperimentConfig, run_experiment

    config = ExperimentConfig(
        world=cell.world,
        route=cell.route,
        seed=cell.seed,
        gps=cell.gps,
        outliers=cell.outliers,
        false_loops=cell.false_loops,
        refine=cell.refine,
        baselines=cell.baselines,
    )
    return run_experiment(config, out_dir, progress=False, threads=1)


def synthetic_cell(cell: Cell, out_dir: Path, num_keyframes: int = 80) -> dict[str, Any]:
    """A cell on a synthetic pose graph instead of the simulator: fast, for tests and demos.

    Uses the cell's seed and switches, not its world: a noisy random trajectory with loop
    closures (`linslam.synthetic`), `round(false_loops × loops)` false closures injected,
    the outlier test (§5) when `outliers`, GPS fixes (σ 0.5 m, every 4th keyframe, in the
    truth frame) when `gps`, then `linslam.solve`. Writes `out_dir/metrics.json`.
    """
    from linslam import EdgeKind, solve
    from linslam.gps import GpsMeasurements
    from linslam.injection import inject_false_loops
    from linslam.outliers import admitted_graph, detect_outliers
    from linslam.se2 import compose_batch
    from linslam.synthetic import synthetic_graph

    graph_seq, loops_seq, gps_seq = np.random.SeedSequence(cell.seed).spawn(3)
    truth = synthetic_graph(
        num_keyframes, int(graph_seq.generate_state(1)[0]), noise=True, max_loops=20
    )
    graph, true_poses = truth.graph, truth.true_poses
    num_loops = int(np.sum(graph.kind == EdgeKind.LOOP))
    num_false = round(cell.false_loops * num_loops)
    graph, injected = inject_false_loops(graph, num_false, int(loops_seq.generate_state(1)[0]))

    start = time.perf_counter()
    rejected = np.zeros(graph.num_edges, bool)
    if cell.outliers:
        report = detect_outliers(graph)
        rejected = report.flagged_mask
        graph = admitted_graph(graph, report)
    gps = None
    if cell.gps:
        rng = np.random.default_rng(gps_seq)
        keyframes = np.arange(0, num_keyframes, 4)
        enu_m = true_poses[keyframes, :2] + rng.normal(0.0, 0.5, (len(keyframes), 2))
        gps = GpsMeasurements(keyframes, enu_m, np.full(len(keyframes), 0.5))
    solution = solve(graph, refine=cell.refine, gps=gps)  # type: ignore[arg-type]
    seconds = time.perf_counter() - start

    steps = np.zeros((num_keyframes, 3))
    chain = (truth.graph.kind == EdgeKind.ODOMETRY) & (truth.graph.edge_k == truth.graph.edge_i + 1)
    steps[truth.graph.edge_k[chain]] = truth.graph.T_ik[chain]
    odometry = np.zeros((num_keyframes, 3))
    for n in range(1, num_keyframes):
        odometry[n] = compose_batch(odometry[n - 1], steps[n])
    metrics: dict[str, Any] = {
        "ate_m": {
            "odometry": _aligned_ate_m(odometry[:, :2], true_poses[:, :2]),
            "linslam": _aligned_ate_m(solution.poses[:, :2], true_poses[:, :2]),
        },
        "keyframes": num_keyframes,
        "coincident_sets": len(solution.coincident_sets),
        "loops": {
            "verified": num_loops,
            "injected": num_false,
            "rejected": int(rejected.sum()),
            "injected_rejected": int(np.sum(rejected & injected)),
        },
        "gps_fixes": 0 if gps is None else len(gps),
        "timing_s": {"linslam": seconds},
    }
    if gps is not None:
        error = solution.poses[:, :2] - true_poses[:, :2]
        metrics["ate_enu_m"] = {"linslam": float(np.sqrt(np.mean(np.sum(error**2, axis=1))))}
    out_dir.mkdir(parents=True)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def _aligned_ate_m(xy_estimate: np.ndarray, xy_true: np.ndarray) -> float:
    """RMS position error after the best rigid 2D alignment (Kabsch) of estimate to truth."""
    a = xy_estimate - xy_estimate.mean(axis=0)
    b = xy_true - xy_true.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1.0, d]) @ vt
    return float(np.sqrt(np.mean(np.sum((a @ R - b) ** 2, axis=1))))


# --- running cells ----------------------------------------------------------------------------


@dataclass(frozen=True)
class CellOutcome:
    """What running one cell gave: its metrics, or the error that stopped it."""

    name: str
    ok: bool
    seconds: float
    metrics: dict[str, Any] | None = None
    error: str | None = None  # one line: "ExceptionType: message"
    traceback: str | None = None
    run_dir: str | None = None  # the folder the cell wrote (local executor)


def _execute_cell(function: CellFunction, cell: Cell, run_dir: Path) -> CellOutcome:
    """Run one cell into `run_dir`, catching its error (a failing cell does not stop a sweep)."""
    start = time.perf_counter()
    try:
        metrics = dict(function(cell, run_dir))
        if not (run_dir / "metrics.json").is_file():
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    except Exception as error:
        line = " ".join(f"{type(error).__name__}: {error}".split())
        return CellOutcome(
            cell.name,
            False,
            time.perf_counter() - start,
            error=line,
            traceback=traceback.format_exc(),
        )
    return CellOutcome(
        cell.name, True, time.perf_counter() - start, metrics=metrics, run_dir=str(run_dir)
    )


def _execute_cell_in_staging(function: CellFunction, cell: Cell, staging: str) -> CellOutcome:
    """Local worker: the cell writes into a fresh folder under `staging`, renamed by the driver."""
    run_dir = Path(tempfile.mkdtemp(prefix=f"{cell.name}.", dir=staging)) / "run"
    return _execute_cell(function, cell, run_dir)


def _execute_cell_packed(
    function: CellFunction, cell: Cell
) -> tuple[CellOutcome, dict[str, bytes]]:
    """Ray task: run into a local temporary folder and send the files back to the driver."""
    with tempfile.TemporaryDirectory(prefix="linslam-ablate-") as tmp:
        run_dir = Path(tmp) / "run"
        outcome = _execute_cell(function, cell, run_dir)
        files: dict[str, bytes] = {}
        if outcome.ok:
            for path in sorted(run_dir.rglob("*")):
                if path.is_file():
                    files[path.relative_to(run_dir).as_posix()] = path.read_bytes()
    return CellOutcome(**{**asdict(outcome), "run_dir": None}), files


def _init_worker() -> None:
    """Worker start-up: single-threaded libraries (the environment already says so)."""
    os.environ.update(SINGLE_THREAD_ENV)


@contextlib.contextmanager
def _single_threaded_environment() -> Iterator[None]:
    """Set SINGLE_THREAD_ENV for the processes started inside the block, then restore."""
    saved = {key: os.environ.get(key) for key in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _run_local(
    function: CellFunction, cells: Sequence[Cell], jobs: int, staging: Path
) -> Iterator[CellOutcome]:
    """Run cells in a pool of `jobs` spawned processes; yield outcomes as they finish.

    `spawn`, not `fork`: the driver may hold threads (tqdm, TBB from KISS-ICP, a pybullet
    client in tests) that a forked child would inherit in an undefined state.
    """
    if not cells:
        return
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_init_worker)
    try:
        with _single_threaded_environment():  # workers are started by the submits
            futures = {
                pool.submit(_execute_cell_in_staging, function, cell, str(staging)): cell
                for cell in cells
            }
        for future in as_completed(futures):
            cell = futures[future]
            try:
                yield future.result()
            except BrokenProcessPool as error:
                yield CellOutcome(cell.name, False, 0.0, error=f"worker process died: {error}")
    except BaseException:
        # Interrupted (or the generator closed early): end the running cells too, so that
        # no worker writes into the staging folder while the driver cleans it up.
        workers = list((pool._processes or {}).values())  # no public handle on them
        pool.shutdown(wait=False, cancel_futures=True)
        for worker in workers:
            worker.terminate()
        for worker in workers:
            worker.join(timeout=10)
        raise
    pool.shutdown(wait=True)


def _run_ray(
    function: CellFunction, cells: Sequence[Cell], jobs: int, staging: Path
) -> Iterator[CellOutcome]:
    """Run cells as Ray tasks (`num_cpus=1`): on the Ray already initialised in this process,
    else on the cluster at `RAY_ADDRESS`, else on a local Ray of `jobs` CPUs (loopback only).
    """
    if not cells:
        return  # a finished sweep starts no Ray
    try:
        import ray
    except ImportError:
        raise AblationError(
            "--executor ray needs the ray package: pip install 'linslam[ray]'"
        ) from None
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no phoning home from CI
    started = False
    if not ray.is_initialized():
        options: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        if os.environ.get("RAY_ADDRESS"):
            ray.init(address=os.environ["RAY_ADDRESS"], **options)
        else:
            ray.init(num_cpus=jobs, _node_ip_address="127.0.0.1", **options)
        started = True
    pending: list[Any] = []
    interrupted = True  # until every outcome has been handed over
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_execute_cell_packed).options(
            runtime_env={"env_vars": SINGLE_THREAD_ENV}
        )
        references = {task.remote(function, cell): cell for cell in cells}
        pending = list(references)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for reference in done:
                cell = references[reference]
                try:
                    outcome, files = ray.get(reference)
                except ray.exceptions.RayError as error:
                    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))  # Ray colours its errors
                    line = " ".join(text.split())[:500]
                    yield CellOutcome(cell.name, False, 0.0, error=f"Ray task failed: {line}")
                    continue
                if outcome.ok:
                    run_dir = Path(tempfile.mkdtemp(prefix=f"{cell.name}.", dir=staging)) / "run"
                    for relative, data in files.items():
                        target = run_dir / relative
                        target.parent.mkdir(parents=True, exist_ok=True)
                        target.write_bytes(data)
                    outcome = CellOutcome(**{**asdict(outcome), "run_dir": str(run_dir)})
                yield outcome
        interrupted = False
    finally:
        if started:
            ray.shutdown()
        elif interrupted:  # someone else's Ray: stop our tasks only
            for reference in pending:
                ray.cancel(reference, force=True)


# --- the sweep --------------------------------------------------------------------------------


@dataclass(frozen=True)
class AblationSummary:
    """What a sweep did: cells in the grid, found done, computed now, failed (name, error)."""

    out_dir: Path
    cells: int
    skipped: int
    computed: int
    failed: tuple[tuple[str, str], ...]
    results_csv: Path
    results_md: Path
    results_png: Path
    computed_names: tuple[str, ...] = field(default=())


def cell_dir(out_dir: Path, cell: Cell) -> Path:
    """The folder of a cell's results."""
    return Path(out_dir) / "cells" / cell.name


def is_done(out_dir: Path, cell: Cell) -> bool:
    """A cell is done iff its folder holds metrics.json (folders appear whole)."""
    return (cell_dir(out_dir, cell) / "metrics.json").is_file()


def run_ablation(
    grid: AblationGrid,
    out_dir: str | Path,
    *,
    jobs: int = 1,
    executor: Executor = "local",
    cell_function: CellFunction = run_experiment_cell,
    on_start: Callable[[int, int], None] | None = None,
    on_cell: Callable[[CellOutcome], None] | None = None,
) -> AblationSummary:
    """Run every cell of `grid` that is not done yet, then write the results.

    Args:
        grid: the sweep.
        out_dir: the sweep's folder (created); cells in `out_dir/cells`.
        jobs: parallel cells (local pool size; CPUs of a local Ray).
        executor: "local" (process pool) or "ray".
        cell_function: runs one cell (default: the real experiment). Workers load it by
            name: with Ray its module must be installed on the workers (or registered with
            `ray.cloudpickle.register_pickle_by_value`).
        on_start: called with (cells to run, cells already done) before the first cell.
        on_cell: called with each outcome as it arrives (for a progress bar).

    Raises:
        AblationError: bad jobs/executor, a locked or foreign output folder, a done cell
            computed with other parameters.
    """
    if executor not in EXECUTORS:
        raise AblationError(f"--executor must be one of {', '.join(EXECUTORS)}, not {executor!r}")
    if not (isinstance(jobs, int) and jobs >= 1):
        raise AblationError(f"--jobs must be a whole number >= 1, not {jobs!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise AblationError(f"--out {out_dir} is a file, not a folder")
    cells = grid.cells()
    with _locked(out_dir):
        staging = out_dir / "cells" / ".staging"
        shutil.rmtree(staging, ignore_errors=True)  # leftovers of a killed sweep
        staging.mkdir(parents=True)
        todo = [cell for cell in cells if not _check_done(out_dir, cell)]
        if on_start is not None:
            on_start(len(todo), len(cells) - len(todo))
        by_name = {cell.name: cell for cell in todo}
        run = _run_local if executor == "local" else _run_ray
        failed: list[tuple[str, str]] = []
        computed: list[str] = []
        try:
            # closing(): an interrupt in this loop still stops the pool or Ray at once.
            with contextlib.closing(run(cell_function, todo, jobs, staging)) as outcomes:
                for outcome in outcomes:
                    _record(out_dir, by_name[outcome.name], outcome)
                    if outcome.ok:
                        computed.append(outcome.name)
                    else:
                        failed.append((outcome.name, outcome.error or "unknown error"))
                        logger.warning("cell %s failed: %s", outcome.name, outcome.error)
                    if on_cell is not None:
                        on_cell(outcome)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
            rows = collect_results(out_dir, cells)
            paths = write_results(out_dir, rows)
    return AblationSummary(
        out_dir=out_dir,
        cells=len(cells),
        skipped=len(cells) - len(todo),
        computed=len(computed),
        failed=tuple(failed),
        results_csv=paths[0],
        results_md=paths[1],
        results_png=paths[2],
        computed_names=tuple(computed),
    )


@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    """One sweep at a time per output folder (two would redo and clobber each other's cells)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise AblationError(
                f"{out_dir}: another `linslam ablate` is running on this folder; wait for it "
                "or choose another --out"
            ) from None
        yield


def _check_done(out_dir: Path, cell: Cell) -> bool:
    """Is the cell done? Refuses a done folder that was computed with other parameters."""
    folder = cell_dir(out_dir, cell)
    if not folder.exists():
        return False
    if not (folder / "metrics.json").is_file():
        raise AblationError(
            f"{folder}: a cell folder without metrics.json (not written by ablate); delete it"
        )
    try:
        record = json.loads((folder / "cell.json").read_text())
        recorded = record["parameters"]
    except (OSError, ValueError, KeyError):
        raise AblationError(
            f"{folder}/cell.json is missing or unreadable; delete the folder to recompute it"
        ) from None
    wanted = cell.parameters()
    differ = [key for key in wanted if recorded.get(key) != wanted[key]]
    if differ:
        detail = ", ".join(f"{k}={recorded.get(k)!r} not {wanted[k]!r}" for k in differ)
        raise AblationError(
            f"{folder} was computed with other settings ({detail}); use another --out"
        )
    if record.get("world_sha256") not in (None, _world_sha256(cell.world)):
        # Kept, not refused: an edited comment should not cost a sweep. Said, though.
        logger.warning("%s: the world file changed since this cell was computed", folder)
    return True


def _world_sha256(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _record(out_dir: Path, cell: Cell, outcome: CellOutcome) -> None:
    """Make a finished cell's folder appear whole, or keep its error for the results."""
    error_file = out_dir / "errors" / f"{cell.name}.json"
    if not outcome.ok:
        with atomic_write(error_file) as handle:
            json.dump(
                {
                    "parameters": cell.parameters(),
                    "error": outcome.error,
                    "traceback": outcome.traceback,
                },
                handle,
                indent=2,
            )
        return
    run_dir = Path(outcome.run_dir or "")
    record = {
        "parameters": cell.parameters(),
        "world_file": cell.world,
        "world_sha256": _world_sha256(cell.world),
        "cell_seconds": outcome.seconds,
    }
    (run_dir / "cell.json").write_text(json.dumps(record, indent=2) + "\n")
    os.replace(run_dir, cell_dir(out_dir, cell))
    error_file.unlink(missing_ok=True)


# --- results ----------------------------------------------------------------------------------


def collect_results(out_dir: str | Path, cells: Iterable[Cell]) -> list[dict[str, Any]]:
    """One row per cell × method, from the cells' metrics.json; one row per failed cell.

    Per-method metrics (a dict keyed by the methods of `ate_m`) give that method's value;
    everything else is the cell's and repeats on each of its rows. Nested dicts are
    flattened with dots (`loops.verified`, `rpe.trans_m`). A cell neither done nor failed
    (not run yet) has no row.
    """
    out_dir = Path(out_dir)
    rows: list[dict[str, Any]] = []
    for cell in cells:
        key = {
            "world": cell.world_name,
            "route": cell.route,
            "seed_index": cell.seed_index,
            "seed": cell.seed,
            "gps": _on_off(cell.gps),
            "outliers": _on_off(cell.outliers),
            "false_loops": cell.false_loops,
        }
        folder = cell_dir(out_dir, cell)
        if (folder / "metrics.json").is_file():
            metrics = json.loads((folder / "metrics.json").read_text())
            record = json.loads((folder / "cell.json").read_text())
            rows.extend(_metric_rows(key, metrics, record.get("cell_seconds")))
            continue
        error_file = out_dir / "errors" / f"{cell.name}.json"
        if error_file.is_file():
            error = json.loads(error_file.read_text()).get("error")
            rows.append({**key, "method": "", "status": "failed", "error": error})
    return rows


def _metric_rows(
    key: dict[str, Any], metrics: Mapping[str, Any], cell_seconds: float | None
) -> list[dict[str, Any]]:
    ate = metrics.get("ate_m")
    methods = list(ate) if isinstance(ate, Mapping) else []
    shared: dict[str, Any] = {}
    per_method: dict[str, dict[str, Any]] = {m: {} for m in methods}
    for name, value in metrics.items():
        # Per-method iff every key is a method: timing_s has an "odometry" key too (the
        # front-end's time), which is not the odometry method's.
        if isinstance(value, Mapping) and value and set(value) <= set(methods):
            for method, method_value in value.items():
                per_method[method].update(_flatten(name, method_value))
        else:
            shared.update(_flatten(name, value))
    if cell_seconds is not None:
        shared["cell_seconds"] = cell_seconds
    # The cell's own parameters win over metrics of the same name (metrics.json repeats
    # world, route and seed).
    if not methods:
        return [{**shared, **key, "method": "", "status": "ok"}]
    return [
        {**per_method[method], **shared, **key, "method": method, "status": "ok"}
        for method in methods
    ]


def _flatten(prefix: str, value: Any) -> dict[str, Any]:
    if isinstance(value, Mapping):
        flat: dict[str, Any] = {}
        for sub, sub_value in value.items():
            flat.update(_flatten(f"{prefix}.{sub}", sub_value))
        return flat
    if isinstance(value, list | tuple):
        return {prefix: json.dumps(value)}
    return {prefix: value}


def _columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Key columns, method, status, ATE first; then the rest in order of appearance."""
    first = [*_KEY_COLUMNS, "method", "status", *ATE_METRICS]
    seen: dict[str, None] = {}
    for row in rows:
        for column in row:
            seen.setdefault(column, None)
    rest = [c for c in seen if c not in first and c != "error"]
    return [c for c in first if c in seen or c in ("ate_m",)] + rest + ["error"]


def write_results(
    out_dir: str | Path, rows: Sequence[Mapping[str, Any]]
) -> tuple[Path, Path, Path]:
    """Write results.csv, results.md and results.png into `out_dir` (each whole or not at all)."""
    out_dir = Path(out_dir)
    csv_path, md_path, png_path = (out_dir / f"results.{ext}" for ext in ("csv", "md", "png"))
    columns = _columns(rows)
    with atomic_write(csv_path) as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: _csv_value(row.get(c)) for c in columns})
    with atomic_write(md_path) as handle:
        handle.write(results_markdown(rows))
    _plot_results(rows, png_path)
    return csv_path, md_path, png_path


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # full precision: the CSV is data, not a report
    return value


def _configuration(row: Mapping[str, Any]) -> tuple[str, str, str, float]:
    return (row["route"], row["gps"], row["outliers"], float(row["false_loops"]))


def _summaries(
    rows: Sequence[Mapping[str, Any]], metric: str
) -> dict[str, dict[tuple, dict[str, tuple[float, float, int]]]]:
    """world -> configuration -> method -> (mean, sample std, n) of `metric` over seeds."""
    values: dict[str, dict[tuple, dict[str, list[float]]]] = {}
    for row in rows:
        value = row.get(metric)
        if row.get("status") != "ok" or value is None or value == "":
            continue
        by_config = values.setdefault(row["world"], {}).setdefault(_configuration(row), {})
        by_config.setdefault(row["method"], []).append(float(value))
    return {
        world: {
            config: {
                method: (
                    float(np.mean(v)),
                    float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
                    len(v),
                )
                for method, v in methods.items()
            }
            for config, methods in configs.items()
        }
        for world, configs in values.items()
    }


def results_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """Mean ± sample std (over seeds) of ATE per method and configuration, one table per world."""
    lines = [
        "# Ablation results",
        "",
        "ATE in metres: mean ± sample standard deviation over the n seeds of each "
        "configuration (the mean alone when n = 1).",
        "",
        *(f"- `{metric}`: {meaning}" for metric, meaning in ATE_METRICS.items()),
        "",
    ]
    worlds = list(dict.fromkeys(row["world"] for row in rows))
    for metric in ATE_METRICS:
        summaries = _summaries(rows, metric)
        for world in worlds:
            if world not in summaries:
                continue
            configs = summaries[world]
            methods = list(dict.fromkeys(m for c in configs.values() for m in c))
            lines += [f"## {world}: {metric}", ""]
            header = ["route", "gps", "outliers", "false loops", "n", *methods]
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "|".join(["---"] * 4 + ["--:"] * (1 + len(methods))) + "|")
            for config, by_method in configs.items():
                n = max(count for _, _, count in by_method.values())
                cells = [_mean_std(*by_method[m]) if m in by_method else "—" for m in methods]
                route, gps, outliers, fraction = config
                lines.append(
                    f"| {route} | {gps} | {outliers} | {format_fraction(fraction)} | {n} | "
                    + " | ".join(cells)
                    + " |"
                )
            lines.append("")
    failed = [row for row in rows if row.get("status") == "failed"]
    if failed:
        lines += ["## Failed cells (retried by the next run)", ""]
        for row in failed:
            lines.append(
                f"- {row['world']} {row['route']} seed {row['seed_index']} gps {row['gps']} "
                f"outliers {row['outliers']} false loops {format_fraction(row['false_loops'])}: "
                f"{row.get('error')}"
            )
        lines.append("")
    return "\n".join(lines)


def _mean_std(mean: float, std: float, n: int) -> str:
    return f"{mean:.3f} ± {std:.3f}" if n > 1 else f"{mean:.3f}"  # no spread from one seed


def _plot_results(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """Grouped bars: ATE per method for each configuration, error bars one sample std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summaries = _summaries(rows, "ate_m")
    worlds = list(summaries) or ["(no results yet)"]
    figure, axes = plt.subplots(len(worlds), 1, figsize=(10, 3.6 * len(worlds)), squeeze=False)
    for ax, world in zip(axes[:, 0], worlds, strict=True):
        configs = summaries.get(world, {})
        methods = list(dict.fromkeys(m for c in configs.values() for m in c))
        width = 0.8 / max(len(methods), 1)
        x = np.arange(len(configs))
        for j, method in enumerate(methods):
            stats = [configs[c].get(method, (np.nan, 0.0, 0)) for c in configs]
            ax.bar(
                x + (j - (len(methods) - 1) / 2) * width,
                [s[0] for s in stats],
                width,
                yerr=[s[1] for s in stats],
                capsize=3,
                label=method,
            )
        routes = {c[0] for c in configs}
        labels = [
            (f"{route}\n" if len(routes) > 1 else "")
            + f"gps {gps}\noutliers {outliers}\nfalse loops {format_fraction(fraction)}"
            for route, gps, outliers, fraction in configs
        ]
        ax.set_xticks(x, labels, fontsize=8)
        ax.set_ylabel("ATE [m]")
        ax.set_title(world)
        means = [s[0] for c in configs.values() for s in c.values() if s[0] > 0]
        if means and max(means) / min(means) > 30:  # odometry can dwarf the back-ends
            ax.set_yscale("log")
        if methods:
            ax.legend(fontsize=8, ncol=min(len(methods), 5))
        ax.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    with atomic_write(path, "wb") as handle:
        handle.write(buffer.getvalue())
