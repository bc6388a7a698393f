"""Offline use: run the front-end on a recorded log and write what any back-end can solve.

A log folder (written by `linslam simulate`) holds `scans.npz` (`t_s (S,)`, `ranges_m (S, B)`
with inf for invalid beams, `angles_rad (B,)`), and optionally `wheel_odometry.tum` and
`ground_truth.tum`. The files are the contract, so this module reads them itself and imports
nothing of the simulator. Outputs (written whole or not at all):

    graph.g2o        keyframes (odometry poses) and every constraint sent, odometry and loops
    odometry.tum     the per-scan odometry trajectory, in the odometry frame (first scan = origin)
    keyframes.tum    the keyframes' odometry poses
    loops.csv        every loop candidate with its scores, verdict and ground-truth label
    metrics.json     drift, keyframe and loop counts, speed
    frontend.yaml    the resolved front-end config
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from frontends.config import FrontEndConfig
from frontends.log_folder import read_log_folder
from frontends.pipeline import BackEnd, FrontEnd, OdometryOnlyBackEnd
from frontends.sensor_log import SensorLog, interpolate_poses
from linslam.errors import InputError
from linslam.formats import folder_written_whole, write_g2o, write_tum
from linslam.se2 import between_batch, compose_batch

logger = logging.getLogger(__name__)

#: the log folder's reader, under the name the offline command has always used
read_sensor_log = read_log_folder


def sensor_log_from_events(events: Iterable[Any]) -> SensorLog:
    """Collect a simulation's event stream (`sim.simulation.Simulation.run()`) into a log.

    Events are told apart by their class name (`LidarScan`, `WheelOdometry`, `GroundTruth`;
    others are skipped), so this module needs no import of the simulator (DESIGN.md layering).

    Raises:
        InputError: the stream has no lidar scan.
    """
    scan_t: list[float] = []
    ranges: list[NDArray[np.float64]] = []
    angles: NDArray[np.float64] | None = None
    streams: dict[str, tuple[list[float], list[NDArray[np.float64]]]] = {
        "WheelOdometry": ([], []),
        "GroundTruth": ([], []),
    }
    for event in events:
        kind = type(event).__name__
        if kind == "LidarScan":
            scan_t.append(float(event.t_s))
            ranges.append(np.asarray(event.ranges_m, dtype=np.float64))
            angles = np.asarray(event.angles_rad, dtype=np.float64)
        elif kind in streams:
            streams[kind][0].append(float(event.t_s))
            streams[kind][1].append(np.asarray(event.pose, dtype=np.float64))
    if angles is None:
        raise InputError("the event stream has no lidar scan: is the lidar enabled?")

    def stream(kind: str) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
        t, poses = streams[kind]
        return (np.array(t), np.array(poses).reshape(-1, 3)) if t else (None, None)

    wheel_t, wheel = stream("WheelOdometry")
    truth_t, truth = stream("GroundTruth")
    return SensorLog(np.array(scan_t), np.array(ranges), angles, wheel_t, wheel, truth_t, truth)


def run_frontend(
    log: SensorLog,
    config: FrontEndConfig,
    backend: BackEnd | None = None,
    on_scan: Callable[[int], None] | None = None,
) -> tuple[FrontEnd, float]:
    """Feed every scan (with wheel odometry when present) through a `FrontEnd`.

    Returns the front-end and the wall-clock seconds it took.
    """
    frontend = FrontEnd(config, backend if backend is not None else OdometryOnlyBackEnd())
    wheel = None
    if log.wheel_poses is not None:
        wheel = interpolate_poses(log.wheel_times_s, log.wheel_poses, log.scan_times_s)
    start = time.perf_counter()
    for s, t_s in enumerate(log.scan_times_s):
        frontend.process_scan(
            float(t_s), log.ranges_m[s], log.angles_rad, None if wheel is None else wheel[s]
        )
        if on_scan is not None:
            on_scan(s)
    return frontend, time.perf_counter() - start


# --- evaluation against ground truth -------------------------------------------------------


@dataclass(frozen=True)
class LabelThresholds:
    """A loop closure is true when its transform is this close to the ground truth's."""

    max_translation_m: float = 0.3
    max_rotation_deg: float = 2.0


def odometry_drift(
    odometry: NDArray[np.float64], truth: NDArray[np.float64]
) -> dict[str, float | None]:
    """Drift of an `(S, 3)` odometry-frame trajectory against `(S, 3)` world ground truth.

    The odometry is anchored at the first true pose. `odometry_drift_pct` is the final
    translation error over the distance travelled; per-100 m heading drift likewise. Both are
    None when the robot travelled less than 1 m (an in-place spin), where a ratio means nothing.
    """
    anchored = compose_batch(truth[0], odometry)
    error = between_batch(truth, anchored)
    error_xy = np.hypot(error[:, 0], error[:, 1])
    error_theta_deg = np.degrees(np.abs(error[:, 2]))
    steps = np.diff(truth[:, :2], axis=0)
    travelled = float(np.hypot(steps[:, 0], steps[:, 1]).sum())
    final_xy = float(np.hypot(*(anchored[-1, :2] - truth[-1, :2])))
    ratio = travelled >= 1.0
    return {
        "distance_travelled_m": travelled,
        "odometry_final_translation_error_m": final_xy,
        "odometry_final_heading_error_deg": float(error_theta_deg[-1]),
        "odometry_max_translation_error_m": float(error_xy.max()),
        "odometry_max_heading_error_deg": float(error_theta_deg.max()),
        "odometry_drift_pct": 100.0 * final_xy / travelled if ratio else None,
        "odometry_heading_drift_deg_per_100m": (
            100.0 * float(error_theta_deg[-1]) / travelled if ratio else None
        ),
    }


def true_revisits(truth_kf: NDArray[np.float64], radius_m: float, min_gap: int) -> NDArray[np.intp]:
    """Keyframes whose true position lies within `radius_m` of an earlier keyframe at least
    `min_gap` keyframes older: the places a perfect loop closer would close."""
    xy = truth_kf[:, :2]
    out = []
    for k in range(min_gap, len(xy)):
        d = np.hypot(*(xy[: k - min_gap + 1] - xy[k]).T)
        if np.any(d < radius_m):
            out.append(k)
    return np.array(out, dtype=np.intp)


def loop_rows(
    frontend: FrontEnd, truth_kf: NDArray[np.float64] | None, thresholds: LabelThresholds
) -> list[dict[str, Any]]:
    """One row per loop candidate (with scores and verdict) and per injected false closure,
    labelled against ground truth when it is given."""
    times = frontend.keyframe_times_s
    rows: list[dict[str, Any]] = []

    def label(i: int, k: int, T_ik: NDArray[np.float64]) -> dict[str, Any]:
        if truth_kf is None:
            return {
                "gt_x": "",
                "gt_y": "",
                "gt_theta": "",
                "error_m": "",
                "error_deg": "",
                "true": "",
            }
        gt = between_batch(truth_kf[i], truth_kf[k])
        err = between_batch(gt, T_ik)
        error_m, error_deg = float(np.hypot(err[0], err[1])), math.degrees(abs(float(err[2])))
        is_true = (
            error_m <= thresholds.max_translation_m and error_deg <= thresholds.max_rotation_deg
        )
        return {
            "gt_x": gt[0],
            "gt_y": gt[1],
            "gt_theta": gt[2],
            "error_m": error_m,
            "error_deg": error_deg,
            "true": int(is_true),
        }

    sent_verified = {lc.candidate for lc in frontend.closures if lc.injected is None}
    for n, v in enumerate(frontend.candidates):
        T = v.T_ik.as_array()
        rows.append(
            {
                "i": v.i,
                "k": v.k,
                "t_i_s": times[v.i],
                "t_k_s": times[v.k],
                "source": "verified",
                "verdict": v.reason,
                "sent": int(n in sent_verified),
                "x": T[0],
                "y": T[1],
                "theta": T[2],
                "prior_x": v.T_ik_prior.x,
                "prior_y": v.T_ik_prior.y,
                "prior_theta": v.T_ik_prior.theta,
                "distance_m": v.distance_m,
                "inlier_ratio": v.inlier_ratio,
                "rmse_m": v.rmse_m,
                "prior_translation_m": v.prior_translation_m,
                "prior_rotation_deg": v.prior_rotation_deg,
                "confidence": v.confidence,
                **label(v.i, v.k, T),
            }
        )
    for lc in frontend.closures:
        if lc.injected is None:
            continue
        T = lc.T_ik.as_array()
        rows.append(
            {
                "i": lc.i,
                "k": lc.k,
                "t_i_s": times[lc.i],
                "t_k_s": times[lc.k],
                "source": f"injected_{lc.injected}",
                "verdict": "injected",
                "sent": 1,
                "x": T[0],
                "y": T[1],
                "theta": T[2],
                **label(lc.i, lc.k, T),
            }
        )
    return rows


def frontend_metrics(
    frontend: FrontEnd,
    log: SensorLog,
    seconds: float,
    rows: list[dict[str, Any]],
    truth_kf: NDArray[np.float64] | None,
) -> dict[str, Any]:
    """`metrics.json`: odometry drift, keyframes, loop counts against ground truth, speed."""
    config = frontend.config.loop_closure
    scans = len(frontend.scan_times_s)
    confidence = np.array(frontend.scan_confidence)
    metrics: dict[str, Any] = {
        "scans": scans,
        "keyframes": len(frontend.keyframes),
        "scans_per_second": scans / seconds if seconds > 0 else None,
        "seconds": seconds,
        "seconds_odometry": frontend.timings.odometry_s,
        "seconds_loop_closure": frontend.timings.loop_closure_s,
        "min_scan_confidence": float(confidence.min()),
        "low_confidence_scans": int(
            (confidence < frontend.config.odometry.degenerate_confidence).sum()
        ),
    }
    verified = [r for r in rows if r["source"] == "verified"]
    accepted = [r for r in verified if r["verdict"] == "accepted"]
    loops: dict[str, Any] = {
        "candidates": len(verified),
        "accepted": len(accepted),
        "injected": sum(1 for r in rows if r["source"] != "verified"),
        "rejected_by": {
            reason: sum(1 for r in verified if r["verdict"] == reason)
            for reason in ("inliers", "rmse", "prior", "degenerate", "ambiguous", "unconverged")
        },
    }
    if log.truth_poses is not None and truth_kf is not None:
        truth_scans = interpolate_poses(log.truth_times_s, log.truth_poses, log.scan_times_s)
        metrics.update(odometry_drift(np.array(frontend.scan_poses), truth_scans))
        revisits = true_revisits(truth_kf, config.radius_m, config.min_keyframe_gap)
        closed = {r["k"] for r in accepted if r["true"] == 1}
        loops.update(
            {
                "true_accepted": sum(1 for r in accepted if r["true"] == 1),
                "false_accepted": sum(1 for r in accepted if r["true"] == 0),
                "true_revisits": len(revisits),
                "closed_revisits": len(set(revisits.tolist()) & closed),
            }
        )
        errors = np.array([[r["error_m"], r["error_deg"]] for r in accepted if r["true"] == 1])
        if len(errors):
            loops["true_accepted_rms_error_m"] = float(np.sqrt(np.mean(errors[:, 0] ** 2)))
            loops["true_accepted_rms_error_deg"] = float(np.sqrt(np.mean(errors[:, 1] ** 2)))
    metrics["loops"] = loops
    return metrics


# --- the whole offline command -------------------------------------------------------------


@dataclass(frozen=True)
class OfflineResult:
    frontend: FrontEnd
    metrics: dict[str, Any]
    loop_rows: list[dict[str, Any]]


def evaluate_log(
    log: SensorLog,
    config: FrontEndConfig,
    thresholds: LabelThresholds = LabelThresholds(),
    on_scan: Callable[[int], None] | None = None,
    backend: BackEnd | None = None,
) -> OfflineResult:
    """Run the front-end on a log (default: odometry-only back-end) and score it against
    the log's ground truth, when it has one."""
    frontend, seconds = run_frontend(log, config, backend=backend, on_scan=on_scan)
    truth_kf = None
    if log.truth_poses is not None:
        truth_kf = interpolate_poses(log.truth_times_s, log.truth_poses, frontend.keyframe_times_s)
    rows = loop_rows(frontend, truth_kf, thresholds)
    metrics = frontend_metrics(frontend, log, seconds, rows, truth_kf)
    return OfflineResult(frontend, metrics, rows)


def process_log(
    log_dir: str | Path,
    config: FrontEndConfig,
    thresholds: LabelThresholds = LabelThresholds(),
    on_scan: Callable[[int], None] | None = None,
) -> tuple[SensorLog, OfflineResult]:
    """Read a log folder, run the front-end on it and evaluate it."""
    log = read_sensor_log(log_dir)
    return log, evaluate_log(log, config, thresholds, on_scan)


def write_outputs(result: OfflineResult, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write the outputs listed in the module docstring into `out_dir`, whole or not at all.

    Raises:
        InputError: `out_dir` exists and is not empty (unless `overwrite`).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise InputError(
            "the output folder is not empty; choose another --out or --overwrite", out_dir
        )
    frontend = result.frontend
    with folder_written_whole(out_dir) as tmp:
        write_g2o(tmp / "graph.g2o", frontend.pose_graph())
        write_tum(
            tmp / "odometry.tum", np.array(frontend.scan_times_s), np.array(frontend.scan_poses)
        )
        write_tum(
            tmp / "keyframes.tum", frontend.keyframe_times_s, frontend.keyframe_odometry_poses
        )
        (tmp / "loops.csv").write_text(_csv_text(result.loop_rows))
        (tmp / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n")
        (tmp / "frontend.yaml").write_text(
            yaml.safe_dump(frontend.config.model_dump(), sort_keys=False)
        )
    return out_dir


#: The columns of loops.csv, in order (`linslam run` adds the outlier module's verdicts).
LOOP_COLUMNS = (
    "i",
    "k",
    "t_i_s",
    "t_k_s",
    "source",
    "verdict",
    "sent",
    "x",
    "y",
    "theta",
    "prior_x",
    "prior_y",
    "prior_theta",
    "distance_m",
    "inlier_ratio",
    "rmse_m",
    "prior_translation_m",
    "prior_rotation_deg",
    "confidence",
    "gt_x",
    "gt_y",
    "gt_theta",
    "error_m",
    "error_deg",
    "true",
)


def _csv_text(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=LOOP_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({key: csv_cell(row.get(key, "")) for key in LOOP_COLUMNS})
    return buffer.getvalue()


def csv_cell(value: Any) -> Any:
    """A loops.csv cell: floats with 6 significant digits."""
    if isinstance(value, float | np.floating):
        return f"{float(value):.6g}"
    return value
