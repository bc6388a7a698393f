"""The log folder: the on-disk form of a `SensorLog`, as `linslam simulate` writes it.

    scans.npz           t_s (S,), ranges_m (S, B) (inf: no return), angles_rad (B,) in the
                        base frame; min_range_m, max_range_m when the sensor states them
    wheel_odometry.tum  wheel-odometry poses (optional)
    ground_truth.tum    reference poses (optional)

The files are the contract between the simulator, importers and the front-end, so this
module reads and writes them itself and imports nothing of the simulator.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from frontends.sensor_log import SensorLog
from linslam.errors import InputError
from linslam.formats import folder_written_whole, read_tum, write_tum


def read_log_folder(log_dir: str | Path) -> SensorLog:
    """Read the scans, wheel odometry and ground truth of a log folder.

    Raises:
        InputError: no such folder, no or malformed `scans.npz`.
    """
    log_dir = Path(log_dir)
    scans_path = log_dir / "scans.npz"
    if not log_dir.is_dir():
        raise InputError("no such log folder; give a folder written by `linslam simulate`", log_dir)
    if not scans_path.is_file():
        raise InputError("no scans.npz: is this a folder written by `linslam simulate`?", log_dir)
    try:
        with np.load(scans_path) as npz:
            t_s = np.asarray(npz["t_s"], dtype=np.float64)
            ranges = np.asarray(npz["ranges_m"], dtype=np.float64)
            angles = np.asarray(npz["angles_rad"], dtype=np.float64)
            min_range = float(npz["min_range_m"]) if "min_range_m" in npz.files else None
            max_range = float(npz["max_range_m"]) if "max_range_m" in npz.files else None
    except KeyError as error:
        raise InputError(f"scans.npz lacks the array {error}", scans_path) from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:  # a corrupt archive
        raise InputError(f"cannot read scans.npz: {error}", scans_path) from None
    if ranges.ndim != 2 or ranges.shape != (len(t_s), len(angles)):
        raise InputError(
            f"ranges_m has shape {ranges.shape}, expected ({len(t_s)}, {len(angles)})", scans_path
        )
    if len(t_s) == 0:
        raise InputError("the log holds no scans", scans_path)
    # No-return beams are inf; NaN (or a non-finite time or angle) is a broken log.
    broken = {
        "t_s": ~np.isfinite(t_s),
        "angles_rad": ~np.isfinite(angles),
        "ranges_m": np.isnan(ranges).any(axis=1),
    }
    for name, bad in broken.items():
        if bad.any():
            raise InputError(f"{name}: NaN or non-finite at index {np.argmax(bad)}", scans_path)
    if not np.all(np.diff(t_s) > 0):
        raise InputError("scan times t_s are not strictly increasing", scans_path)
    wheel_t = wheel = truth_t = truth = None
    if (log_dir / "wheel_odometry.tum").is_file():
        wheel_t, wheel = read_tum(log_dir / "wheel_odometry.tum")
    if (log_dir / "ground_truth.tum").is_file():
        truth_t, truth = read_tum(log_dir / "ground_truth.tum")
    return SensorLog(
        t_s,
        ranges,
        angles,
        wheel_t,
        wheel,
        truth_t,
        truth,
        min_range_m=min_range,
        max_range_m=max_range,
        name=log_dir.name,
    )


def write_log_folder(log: SensorLog, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write `log` as a log folder, whole or not at all (a temporary sibling renamed).

    Raises:
        InputError: `out_dir` is a file, or a non-empty folder and not `overwrite`.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the output path is a file; give a folder", out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise InputError(
            "the output folder is not empty; choose another --out or --overwrite", out_dir
        )
    with folder_written_whole(out_dir) as tmp:
        arrays = {
            "t_s": log.scan_times_s,
            "ranges_m": log.ranges_m.astype(np.float32),
            "angles_rad": log.angles_rad,
        }
        if log.min_range_m is not None:
            arrays["min_range_m"] = np.float64(log.min_range_m)
        if log.max_range_m is not None:
            arrays["max_range_m"] = np.float64(log.max_range_m)
        np.savez_compressed(tmp / "scans.npz", **arrays)
        if log.wheel_poses is not None and log.wheel_times_s is not None:
            write_tum(tmp / "wheel_odometry.tum", log.wheel_times_s, log.wheel_poses)
        if log.truth_poses is not None and log.truth_times_s is not None:
            write_tum(tmp / "ground_truth.tum", log.truth_times_s, log.truth_poses)
        if log.warnings:
            (tmp / "import_warnings.txt").write_text("\n".join(log.warnings) + "\n")
    return out_dir
