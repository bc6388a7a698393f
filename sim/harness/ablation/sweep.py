"""Running a whole ablation sweep: resume, lock, record each cell, write the results."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from linslam.formats import atomic_write
from sim.harness.ablation.cells import (
    CellFunction,
    cell_configuration,
    configuration_sha256,
    run_experiment_cell,
)
from sim.harness.ablation.executors import EXECUTORS, CellOutcome, Executor, run_local, run_ray
from sim.harness.ablation.grid import AblationError, AblationGrid, Cell, cell_dir
from sim.harness.ablation.results import collect_results, write_results

logger = logging.getLogger(__name__)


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
    stale: tuple[str, ...] = field(default=())  # done cells recomputed: configuration changed


def is_done(out_dir: Path, cell: Cell) -> bool:
    """A cell's folder holds metrics.json (folders appear whole; `run_ablation` removes
    those whose configuration changed before it runs anything)."""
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
        hashes = {
            cell.name: configuration_sha256(cell_configuration(cell, cell_function))
            for cell in cells
        }
        stale = []
        for cell in cells:
            if _check_done(out_dir, cell, hashes[cell.name]) == "stale":
                stale.append(cell.name)
                shutil.rmtree(cell_dir(out_dir, cell))
        if stale:
            logger.warning(
                "%d done cells were computed with another resolved configuration (a world "
                "file or a default changed) and are computed again: %s",
                len(stale),
                ", ".join(stale),
            )
        todo = [cell for cell in cells if not is_done(out_dir, cell)]
        if on_start is not None:
            on_start(len(todo), len(cells) - len(todo))
        by_name = {cell.name: cell for cell in todo}
        run = run_local if executor == "local" else run_ray
        failed: list[tuple[str, str]] = []
        computed: list[str] = []
        try:
            # closing(): an interrupt in this loop still stops the pool or Ray at once.
            with contextlib.closing(run(cell_function, todo, jobs, staging)) as outcomes:
                for outcome in outcomes:
                    _record(out_dir, by_name[outcome.name], outcome, hashes[outcome.name])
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
            # Cells neither done nor failed: an interrupted sweep. The results say so.
            missing = [
                cell
                for cell in cells
                if not is_done(out_dir, cell)
                and not (out_dir / "errors" / f"{cell.name}.json").is_file()
            ]
            paths = write_results(out_dir, rows, missing=missing)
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
        stale=tuple(stale),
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


def _check_done(out_dir: Path, cell: Cell, sha256: str) -> str:
    """ "new" (no folder), "done" (computed with this configuration) or "stale" (computed
    with another resolved configuration). Refuses a folder computed with other parameters
    (explicit options: another sweep's folder) and a folder ablate did not write."""
    folder = cell_dir(out_dir, cell)
    if not folder.exists():
        return "new"
    if not (folder / "metrics.json").is_file():
        raise AblationError(
            f"{folder}: a cell folder without metrics.json (not written by ablate); delete it"
        )
    try:
        record = json.loads((folder / "cell.json").read_text())
        recorded = record["parameters"]
    except (OSError, ValueError, KeyError, TypeError):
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
    return "done" if record.get("configuration_sha256") == sha256 else "stale"


def _world_sha256(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _record(out_dir: Path, cell: Cell, outcome: CellOutcome, sha256: str) -> None:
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
    from linslam.version import code_version

    record = {
        "parameters": cell.parameters(),
        "configuration_sha256": sha256,
        "world_file": cell.world,
        "world_sha256": _world_sha256(cell.world),
        "code_version": code_version(),
        "cell_seconds": outcome.seconds,
    }
    (run_dir / "cell.json").write_text(json.dumps(record, indent=2) + "\n")
    os.replace(run_dir, cell_dir(out_dir, cell))
    error_file.unlink(missing_ok=True)
