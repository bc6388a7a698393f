"""A run's folder: every output written into a temporary sibling, renamed whole at the end.

    config.yaml            the resolved experiment, world, front-end and outlier settings
    metrics.json           ATE/RPE per method, counts, timing (`sim.harness.evaluation`)
    report.md              a readable summary with the figures (`sim.harness.report`)
    graph.g2o              keyframes (odometry poses) and every constraint sent, flagged too
    loops.csv              every closure sent: verdict, injected label, ground-truth error
    ground_truth.tum, odometry.tum, linslam.tum, gtsam_lm.tum, isam2.tum, lago.tum
                           keyframe trajectories (each method in its own output frame)
    map.png, trajectories.png, loops.png, errors.png   (`sim.harness.plots`)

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

from linslam.errors import InputError
from linslam.formats import write_g2o, write_tum
from linslam.outliers.options import OutlierOptions
from linslam.se2 import between_batch
from sim.harness import plots, report
from sim.harness.evaluation import closure_labels, compute_metrics
from sim.harness.loop import GPS_MAX_DT_S
from sim.harness.run_data import RunData


def resolved_config(data: RunData, threads: int | None) -> dict[str, Any]:
    return {
        "experiment": {**asdict(data.config), "route": data.route},
        "threads": 1 if threads is None else threads,
        "gps_max_dt_s": GPS_MAX_DT_S,
        "frontend": data.frontend.config.model_dump(mode="json"),
        "outliers": OutlierOptions().model_dump(mode="json") if data.config.outliers else None,
        "world": data.world.model_dump(mode="json"),
    }


def _loops_csv(data: RunData) -> str:
    labels = closure_labels(data)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        [
            "i",
            "k",
            "t_i_s",
            "t_k_s",
            "x",
            "y",
            "theta",
            "injected",
            "true",
            "verdict",
            "in_solver",
            "gt_error_m",
            "reason",
        ]
    )
    times = data.keyframe_times_s
    for sent, record, ok in zip(data.frontend.closures, data.backend.closures, labels, strict=True):
        T = sent.T_ik.as_array()
        gt = between_batch(data.truth[sent.i], data.truth[sent.k])
        err = between_batch(gt, T)
        writer.writerow(
            [
                sent.i,
                sent.k,
                f"{times[sent.i]:.3f}",
                f"{times[sent.k]:.3f}",
                *(f"{v:.6f}" for v in T),
                sent.injected or "",
                int(ok),
                record.verdict.name.lower(),
                int(record.in_solver),
                f"{math.hypot(err[0], err[1]):.4f}",
                record.reason,
            ]
        )
    return buffer.getvalue()


def write_run_folder(
    folder: Path, data: RunData, metrics: dict[str, Any], threads: int | None
) -> None:
    """Write every output of a run into `folder` (an empty, temporary folder)."""
    write_g2o(folder / "graph.g2o", data.graph, data.frontend.keyframe_odometry_poses)
    (folder / "loops.csv").write_text(_loops_csv(data))
    times = data.keyframe_times_s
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


def check_replaceable(out_dir: Path) -> None:
    """An existing output folder is replaced only if it is empty or a previous run's."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the output path is a file; give a folder", out_dir)
    previous_run = (out_dir / "metrics.json").is_file() and (out_dir / "config.yaml").is_file()
    if out_dir.is_dir() and any(out_dir.iterdir()) and not previous_run:
        raise InputError(
            "the output folder exists and is not a previous run's (no metrics.json and "
            "config.yaml); choose another --out or empty it",
            out_dir,
        )


def write_run(data: RunData, out_dir: Path, *, threads: int | None = None) -> dict[str, Any]:
    """Evaluate a run and write its folder whole or not at all; returns `metrics.json`'s dict.

    The files go into a hidden temporary sibling (`.<name>.partial-<pid>-…`), renamed onto
    `out_dir` at the end; on any error, or Ctrl-C, it is removed. A partial folder left by a
    killed process is removed by the next run into the same parent.
    """
    out_dir = Path(out_dir)
    check_replaceable(out_dir)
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
        check_replaceable(out_dir)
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
