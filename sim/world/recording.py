"""Logs a researcher can reuse offline: one folder per run, written whole or not at all.

Layout of a log folder (what `record` writes and `load_log` reads):

    scans.npz          t_s (S,), ranges_m (S, B) float32 (inf: no return), angles_rad (B,)
                       in the base frame, min_range_m, max_range_m
    gps.csv            header `t,lat,lon,alt,sigma` (s, deg, deg, m, m per horizontal axis)
    wheel_odometry.tum TUM rows `t x y z qx qy qz qw` (planar: z = 0, rotation about z)
    ground_truth.tum   the same format, at every simulation step
    config.yaml        the resolved world (defaults filled in), readable by `load_world`
    summary.json       sim_seconds, wall_seconds, realtime_factor, scans, gps_fixes, ...

Every file but summary.json is byte-identical for the same world, route and seed (the
scan archive is written with fixed zip timestamps for that reason). The folder is built
under a temporary name beside `out_dir` and renamed at the end.
"""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.errors import SimError
from sim.world.config import WorldConfig, load_world, world_to_yaml
from sim.world.events import Collision, GpsFix, GroundTruth, LidarScan, WheelOdometry
from sim.world.simulation import Simulation

logger = logging.getLogger(__name__)

_FIXED_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class SimLog:
    """A recorded run, as arrays. Poses are (N, 3) x, y, θ with timestamps (N,)."""

    scan_t_s: NDArray[np.float64]
    ranges_m: NDArray[np.float32]
    angles_rad: NDArray[np.float64]
    min_range_m: float
    max_range_m: float
    gps: NDArray[np.float64]  # (G, 5): t, lat, lon, alt, sigma
    odometry_t_s: NDArray[np.float64]
    odometry_poses: NDArray[np.float64]
    ground_truth_t_s: NDArray[np.float64]
    ground_truth_poses: NDArray[np.float64]
    world: WorldConfig
    summary: dict[str, Any]


def _write_npz(path: Path, arrays: dict[str, NDArray]) -> None:
    """`np.savez_compressed`, but with fixed member timestamps so equal data gives equal bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(info, buffer.getvalue())


def _write_tum(path: Path, t_s: NDArray[np.float64], poses: NDArray[np.float64]) -> None:
    half = 0.5 * poses[:, 2]
    zeros = np.zeros(len(poses))
    rows = np.column_stack(
        [t_s, poses[:, 0], poses[:, 1], zeros, zeros, zeros, np.sin(half), np.cos(half)]
    )
    np.savetxt(path, rows, fmt="%.9f")


def _read_tum(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    rows = np.loadtxt(path, ndmin=2).reshape(-1, 8)
    theta = 2.0 * np.arctan2(rows[:, 6], rows[:, 7])
    return rows[:, 0], np.column_stack(
        [rows[:, 1], rows[:, 2], np.remainder(theta + np.pi, 2 * np.pi) - np.pi]
    )


def _write_gps(path: Path, fixes: list[GpsFix]) -> None:
    lines = ["t,lat,lon,alt,sigma"]
    lines += [
        f"{fix.t_s:.6f},{fix.lat_deg:.10f},{fix.lon_deg:.10f},{fix.alt_m:.4f},{fix.sigma_m:g}"
        for fix in fixes
    ]
    path.write_text("\n".join(lines) + "\n")


def _replace_dir(staging: Path, out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise SimError(
                f"{out_dir}: the output folder exists and is not empty; delete it or pass overwrite"
            )
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        out_dir.rename(old)
        staging.rename(out_dir)
        shutil.rmtree(old)
        return
    if out_dir.exists():
        out_dir.rmdir()
    staging.rename(out_dir)


def record(
    world: WorldConfig,
    route: str | None,
    seed: int,
    out_dir: str | Path,
    *,
    progress: Callable[[float, float], None] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run `route` of `world` with `seed` and write its log folder; returns the summary.

    `progress(t_s, duration_s)` is called after every scan. A collision ends the run early:
    the log is still written, and the summary's `collision` says where and with what.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SimError(f"{out_dir}: exists and is not a folder; choose another output folder")
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise SimError(
            f"{out_dir}: the output folder exists and is not empty; delete it or pass overwrite"
        )
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    scans_t, scans, fixes, odometry, truth = [], [], [], [], []
    collision: Collision | None = None
    with Simulation(world, route, seed) as sim:
        duration_s = sim.duration_s
        for event in sim.run():
            if isinstance(event, GroundTruth):
                truth.append((event.t_s, *event.pose))
            elif isinstance(event, WheelOdometry):
                odometry.append((event.t_s, *event.pose))
            elif isinstance(event, LidarScan):
                scans_t.append(event.t_s)
                scans.append(event.ranges_m.astype(np.float32))
                if progress is not None:
                    progress(event.t_s, duration_s)
            elif isinstance(event, GpsFix):
                fixes.append(event)
            elif isinstance(event, Collision):
                collision = event
        angles = np.asarray(sim.lidar.angles_rad, dtype=np.float64)
        route_name = sim.route
        world = sim.world  # with the route's sensor overrides
    wall_s = time.perf_counter() - started
    truth_rows, odometry_rows = np.array(truth), np.array(odometry)
    staging = out_dir.with_name(f".{out_dir.name}.partial-{os.getpid()}")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    try:
        _write_npz(
            staging / "scans.npz",
            {
                "t_s": np.array(scans_t, dtype=np.float64),
                "ranges_m": np.array(scans, dtype=np.float32).reshape(len(scans), len(angles)),
                "angles_rad": angles,
                "min_range_m": np.float64(world.lidar.min_range_m),
                "max_range_m": np.float64(world.lidar.max_range_m),
            },
        )
        _write_gps(staging / "gps.csv", fixes)
        _write_tum(staging / "wheel_odometry.tum", odometry_rows[:, 0], odometry_rows[:, 1:])
        _write_tum(staging / "ground_truth.tum", truth_rows[:, 0], truth_rows[:, 1:])
        header = f"# resolved world of `linslam simulate`: route={route_name} seed={seed}\n"
        (staging / "config.yaml").write_text(header + world_to_yaml(world))
        steps = np.diff(truth_rows[:, 1:3], axis=0)
        summary = {
            "world": world.name,
            "route": route_name,
            "seed": seed,
            "sim_seconds": round(duration_s, 6),
            "wall_seconds": round(wall_s, 3),
            "realtime_factor": round(duration_s / wall_s, 1) if wall_s > 0 else None,
            "scans": len(scans),
            "gps_fixes": len(fixes),
            "odometry_poses": len(odometry_rows),
            "ground_truth_poses": len(truth_rows),
            "distance_m": round(float(np.hypot(*steps.T).sum()), 3),
            "collision": None
            if collision is None
            else {
                "t_s": collision.t_s,
                "pose": collision.pose.tolist(),
                "obstacle": collision.obstacle,
            },
        }
        (staging / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        _replace_dir(staging, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return summary


def load_log(log_dir: str | Path) -> SimLog:
    """Read a log folder written by `record` (or `linslam simulate`)."""
    log_dir = Path(log_dir)
    missing = [
        name
        for name in (
            "scans.npz",
            "gps.csv",
            "wheel_odometry.tum",
            "ground_truth.tum",
            "config.yaml",
            "summary.json",
        )
        if not (log_dir / name).is_file()
    ]
    if missing:
        raise SimError(f"{log_dir}: not a simulation log, missing {', '.join(missing)}")
    with np.load(log_dir / "scans.npz", allow_pickle=False) as scans:
        arrays = {name: scans[name] for name in scans.files}
    gps = np.loadtxt(log_dir / "gps.csv", delimiter=",", skiprows=1, ndmin=2).reshape(-1, 5)
    odometry_t, odometry_poses = _read_tum(log_dir / "wheel_odometry.tum")
    truth_t, truth_poses = _read_tum(log_dir / "ground_truth.tum")
    return SimLog(
        scan_t_s=arrays["t_s"],
        ranges_m=arrays["ranges_m"],
        angles_rad=arrays["angles_rad"],
        min_range_m=float(arrays["min_range_m"]),
        max_range_m=float(arrays["max_range_m"]),
        gps=gps,
        odometry_t_s=odometry_t,
        odometry_poses=odometry_poses,
        ground_truth_t_s=truth_t,
        ground_truth_poses=truth_poses,
        world=load_world(log_dir / "config.yaml"),
        summary=json.loads((log_dir / "summary.json").read_text()),
    )
