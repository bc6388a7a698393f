"""A run's folder: every output written into a temporary sibling, renamed whole at the end.

    config.yaml            the resolved experiment, world, front-end and outlier settings
    metrics.json           ATE/RPE per method, counts, timing (`sim.harness.evaluation`)
    report.md              a readable summary with the figures (`sim.harness.report`)
    graph.g2o              keyframes (odometry poses) and every constraint sent, flagged too
    loops.csv              every loop candidate with its scores and the front-end's verdict,
                           every injected closure; the outlier module's verdict on those sent;
                           ground-truth error and label
    ground_truth.tum, odometry.tum, linslam.tum, gtsam_lm.tum, isam2.tum, lago.tum
                           keyframe trajectories (each method in its own output frame)
    map.png, trajectories.png, loops.png, errors.png   (`sim.harness.plots`)

A recorded log without a reference has no ground_truth.tum and no errors.png, and its
metrics no error figures.

On any error, or Ctrl-C, the temporary folder is removed; a stale one from a killed run
is removed by the next run into the same parent.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from frontends.offline import LOOP_COLUMNS, csv_cell, loop_rows
from linslam.formats import write_g2o, write_tum
from sim.harness import plots, report
from sim.harness.evaluation import compute_metrics
from sim.harness.loop import GPS_MAX_DT_S
from sim.harness.outputs import check_output_folder
from sim.harness.run_data import RunData


def resolved_config(data: RunData, threads: int | None) -> dict[str, Any]:
    """config.yaml: every setting that shaped the run, and the code that ran it."""
    from linslam.version import code_version

    outliers = data.backend.filter.options if data.backend.filter is not None else None
    return {
        "code_version": code_version(),
        "experiment": {**asdict(data.config), "route": data.route},
        "threads": 1 if threads is None else threads,
        "gps_max_dt_s": GPS_MAX_DT_S,
        "frontend": data.frontend.config.model_dump(mode="json"),
        "backend": data.extra.get("backend"),
        "outliers": None if outliers is None else outliers.model_dump(mode="json"),
        "world": None if data.world is None else data.world.model_dump(mode="json"),
        **({"log": data.extra["log"]} if "log" in data.extra else {}),
    }


#: loops.csv: the front-end's columns (`frontends.offline.loop_rows`: every candidate with
#: its scores and the front-end's verdict, every injected closure, the ground-truth label),
#: then the outlier module's verdict on each closure sent to the back-end.
RUN_LOOP_COLUMNS = (*LOOP_COLUMNS, "outlier_verdict", "in_solver", "outlier_reason")


def loops_csv(data: RunData) -> str:
    """The text of loops.csv: one row per verified candidate and per injected closure.

    `verdict` is the front-end's (accepted, or the test that failed); `outlier_verdict`,
    `in_solver` and `outlier_reason` the outlier module's on the closures sent (empty for
    candidates the front-end refused); `true` the ground-truth label (injected: false).
    """
    frontend, backend = data.frontend, data.backend
    rows = loop_rows(frontend, data.truth, data.label_thresholds)
    sent_of_candidate: dict[int, int] = {}
    injected_sent: list[int] = []
    for n, closure in enumerate(frontend.closures):
        if closure.injected is None and closure.candidate is not None:
            sent_of_candidate[closure.candidate] = n
        elif closure.injected is not None:
            injected_sent.append(n)
    injected = iter(injected_sent)
    candidate = 0
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=RUN_LOOP_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        if row["source"] == "verified":
            sent = sent_of_candidate.get(candidate)
            candidate += 1
        else:
            sent = next(injected)
            row["true"] = 0  # false by construction, however close it fell by chance
        if sent is not None:
            record = backend.closures[sent]
            row["outlier_verdict"] = record.verdict.name.lower()
            row["in_solver"] = int(record.in_solver)
            row["outlier_reason"] = record.reason
        writer.writerow({key: csv_cell(row.get(key, "")) for key in RUN_LOOP_COLUMNS})
    return buffer.getvalue()


def write_run_folder(
    folder: Path, data: RunData, metrics: dict[str, Any], threads: int | None
) -> None:
    """Write every output of a run into `folder` (an empty, temporary folder)."""
    write_g2o(folder / "graph.g2o", data.graph, data.frontend.keyframe_odometry_poses)
    (folder / "loops.csv").write_text(loops_csv(data))
    times = data.keyframe_times_s
    if data.truth is not None:
        write_tum(folder / "ground_truth.tum", times, data.truth)
    for method, poses in data.estimates.items():
        write_tum(folder / f"{method}.tum", times, poses)
    (folder / "config.yaml").write_text(
        yaml.safe_dump(resolved_config(data, threads), sort_keys=False, default_flow_style=None)
    )
    (folder / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2) + "\n")
    figures = plots.write_plots(folder, data)
    (folder / "report.md").write_text(report.render_report(metrics, data.config, figures))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | float):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


_PARTIAL = ".partial-"


def _remove_stale_partials(out_dir: Path) -> None:
    """Remove temporary folders of killed runs (their process is gone)."""
    for stale in out_dir.parent.glob(f".{out_dir.name}{_PARTIAL}*"):
        pid = stale.name.rsplit(_PARTIAL, 1)[1].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _make_readable(folder: Path) -> None:
    """Ordinary permissions (temporary files and folders are created private)."""
    umask = os.umask(0)
    os.umask(umask)
    folder.chmod(0o777 & ~umask)
    for path in folder.iterdir():
        path.chmod(0o666 & ~umask)


#: The files every run folder holds: what makes a folder "a previous run".
RUN_MARKERS = ("metrics.json", "config.yaml")


def check_replaceable(out_dir: Path, *, overwrite: bool = False) -> None:
    """May `out_dir` receive a run? (`sim.harness.outputs`: a new or empty folder, or a
    previous run's with `overwrite`.) Raises `InputError` otherwise."""
    check_output_folder(out_dir, overwrite=overwrite, markers=RUN_MARKERS, kind="run folder")


def write_run(
    data: RunData, out_dir: Path, *, threads: int | None = None, overwrite: bool = False
) -> dict[str, Any]:
    """Evaluate a run and write its folder whole or not at all; returns `metrics.json`'s dict.

    `out_dir` must be new or empty, or (with `overwrite`) a previous run's folder.

    The files go into a hidden temporary sibling (`.<name>.partial-<pid>-…`), renamed onto
    `out_dir` at the end; on any error, or Ctrl-C, it is removed. A partial folder left by a
    killed process is removed by the next run into the same parent.
    """
    out_dir = Path(out_dir)
    check_replaceable(out_dir, overwrite=overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(out_dir)
    start = time.perf_counter()
    metrics = compute_metrics(data)
    data.timings.evaluation_s = time.perf_counter() - start
    metrics["timing_s"]["evaluation"] = data.timings.evaluation_s
    ours = f".{out_dir.name}{_PARTIAL}{os.getpid()}-"
    try:
        tmp = Path(tempfile.mkdtemp(prefix=ours, dir=out_dir.parent))
        start = time.perf_counter()
        metrics["timing_s"]["outputs"] = 0.0
        write_run_folder(tmp, data, metrics, threads)
        metrics["timing_s"]["outputs"] = time.perf_counter() - start
        (tmp / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2) + "\n")
        _make_readable(tmp)
        check_replaceable(out_dir, overwrite=overwrite)
        if out_dir.exists():
            old = Path(
                tempfile.mkdtemp(
                    prefix=f".{out_dir.name}{_PARTIAL}{os.getpid()}-old-", dir=out_dir.parent
                )
            )
            old.rmdir()
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    except BaseException:
        # Every partial folder of this process, even one whose name mkdtemp never handed
        # back (a Ctrl-C between its mkdir and its return); not the previous run's copy.
        for partial in out_dir.parent.glob(f"{ours}*"):
            if not partial.name.startswith(f"{ours}old-"):
                shutil.rmtree(partial, ignore_errors=True)
        raise
    return _jsonable(metrics)
