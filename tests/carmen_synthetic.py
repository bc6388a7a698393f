"""Synthetic CARMEN logs: a room of walls, a lidar by exact ray casting, a corrected log's
ODOM stream (reset to the scan's pose after every scan, then raw increments)."""

from __future__ import annotations

import gzip
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from frontends.carmen import flaser_angles
from linslam.se2 import between_batch, compose_batch

#: a 20 x 12 m room with an inner wall and a pillar: walls as segments (x0, y0, x1, y1)
WALLS = np.array(
    [
        [-10, -6, 10, -6],
        [10, -6, 10, 6],
        [10, 6, -10, 6],
        [-10, 6, -10, -6],
        [-4, -2, 4, -2],
        [4, -2, 4, 1],
        [-6, 2, -5, 2],
        [-5, 2, -5, 3],
        [-5, 3, -6, 3],
        [-6, 3, -6, 2],
        [6, 3, 8, 4.5],
    ],
    dtype=np.float64,
)


def cast(pose: np.ndarray, angles: np.ndarray, max_range: float) -> np.ndarray:
    """Exact ranges from `pose` along `angles` to the nearest wall (`max_range` if none)."""
    x, y, theta = pose
    d = np.column_stack([np.cos(theta + angles), np.sin(theta + angles)])  # (B, 2)
    a = WALLS[:, :2]
    e = WALLS[:, 2:] - a  # (S, 2)
    denominator = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = a[None, :, :] - np.array([x, y])[None, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / denominator
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / denominator
    hit = (np.abs(denominator) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    return np.minimum(t, max_range)


@dataclass
class SyntheticLog:
    path: Path
    reference: np.ndarray  # (S, 3) corrected laser poses
    raw_increments: np.ndarray  # (S, 3) the wheel increments written (row 0: unused)
    angles: np.ndarray


def route(scans: int, laps: float = 1.0) -> np.ndarray:
    """Poses along an ellipse around the inner wall, heading along the path."""
    s = np.linspace(0.0, 2 * math.pi * laps, scans, endpoint=False)
    x, y = 7.0 * np.cos(s), 4.0 * np.sin(s)
    heading = np.arctan2(4.0 * np.cos(s), -7.0 * np.sin(s))
    return np.column_stack([x, y, heading])


def write_corrected_log(
    path: Path,
    reference: np.ndarray,
    beams: int = 180,
    max_range: float = 81.83,
    odometry_noise: tuple[float, float] = (0.02, 0.01),
    seed: int = 0,
    stamps: np.ndarray | None = None,
    odom_lines_per_scan: int = 3,
    extra_lines: tuple[str, ...] = (),
    resets: bool = True,
    range_noise_m: float = 0.0,
) -> SyntheticLog:
    """Write a corrected CARMEN log of `reference` poses (gzip if `path` ends in .gz); with
    `resets` off, a raw log instead (laser poses are the wheel odometry, no reset).

    The wheel increments are the true ones with noise (σ translation per step, σ heading),
    split over `odom_lines_per_scan` ODOM lines; after each FLASER line the stream is reset
    to the scan's pose, as in the Radish corrected logs. `range_noise_m`: σ of Gaussian
    noise added to every range that hit a wall (seeded; the reference stays exact).
    """
    rng = np.random.default_rng(seed)
    angles = flaser_angles(beams)
    truth_steps = between_batch(reference[:-1], reference[1:])
    noise = rng.normal(0.0, 1.0, truth_steps.shape) * [
        odometry_noise[0],
        odometry_noise[0],
        odometry_noise[1],
    ]
    raw = np.vstack([np.zeros(3), truth_steps + noise])
    stamps = np.arange(len(reference)) * 0.2 + 100.0 if stamps is None else stamps
    lines = [
        "# synthetic corrected log",
        *extra_lines,
        "PARAM robot_frontlaser_offset 0.0 nohost 0",
    ]
    odom = np.zeros(3)
    for k, pose in enumerate(reference):
        if k > 0:
            # the raw increment reached in equal fractions from the (reset) pose
            start = odom
            for j in range(1, odom_lines_per_scan + 1):
                odom = compose_batch(start, raw[k] * j / odom_lines_per_scan)
                lines.append(
                    f"ODOM {odom[0]:.6f} {odom[1]:.6f} {odom[2]:.6f} 0 0 0 {stamps[k]:.6f} h 0"
                )
        ranges = cast(pose, angles, max_range)
        if range_noise_m > 0:
            hit = ranges < max_range
            ranges[hit] += rng.normal(0.0, range_noise_m, int(hit.sum()))
        readings = " ".join(f"{r:.3f}" for r in ranges)
        # a raw log writes its odometry as the laser pose; a corrected one the reference
        laser = pose if resets else odom
        p = f"{laser[0]:.6f} {laser[1]:.6f} {laser[2]:.6f}"
        lines.append(f"FLASER {beams} {readings} {p} {p} {stamps[k]:.6f} h {stamps[k]:.6f}")
        if resets:
            odom = pose.copy()
            lines.append(f"ODOM {p} 0 0 0 0 h 0")
    text = "\n".join(lines) + "\n"
    if path.name.endswith(".gz"):
        with gzip.open(path, "wt") as handle:
            handle.write(text)
    else:
        path.write_text(text)
    return SyntheticLog(path, reference, raw, angles)
