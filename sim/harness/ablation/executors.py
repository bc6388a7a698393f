"""Running cells: a local pool of spawned processes or Ray tasks, one thread per cell.

Both executors run the same cell function on the same cells, hence give the same numbers.
A Ray task returns its folder's files to the driver, which writes them, so a cluster needs
no shared file system for results.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import re
import signal
import tempfile
import time
import traceback
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from sim.harness.ablation.cells import CellFunction
from sim.harness.ablation.grid import AblationError, Cell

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
    """Worker start-up: single-threaded libraries (the environment already says so), and
    Ctrl-C left to the driver: a terminal sends SIGINT to every process of the group, and
    the driver ends its workers itself (each would otherwise print a traceback)."""
    os.environ.update(SINGLE_THREAD_ENV)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set `values` in the environment for the processes started inside the block (pool
    workers, Ray's daemons inherit it), then restore the caller's environment."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def run_local(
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
        with _environment(SINGLE_THREAD_ENV):  # workers are started by the submits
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


def run_ray(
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
    # No phoning home from CI (unless the caller said otherwise), for Ray's daemons only.
    quiet = {"RAY_USAGE_STATS_ENABLED": os.environ.get("RAY_USAGE_STATS_ENABLED", "0")}
    started = False
    if not ray.is_initialized():
        options: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        with _environment(quiet):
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
