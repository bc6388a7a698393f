"""CARMEN logs (`.log`, `.log.gz`): laser scans, the honest wheel-odometry prior, the reference.

    log = read_carmen_log("intel-corrected.log.gz")      # a `SensorLog`

Messages read (others are skipped): `FLASER n r_1..r_n x y θ odom_x odom_y odom_θ t host
logger_t`, `ROBOTLASER1 type start fov resolution max_range accuracy mode n r_1..r_n m
e_1..e_m laser_x laser_y laser_θ robot_x robot_y robot_θ tv rv fsd ssd axis t host logger_t`
and `ODOM x y θ tv rv accel t host logger_t`; `PARAM` lines for the laser's mounting offset
and field of view. One laser stream is used (ROBOTLASER1 when present: its angles and maximum
range are explicit).

**The wheel prior.** In a *corrected* log the laser poses are the output of a scan-matching
SLAM system (the reference), and the ODOM stream is reset to that pose right after every
scan, then continues with raw increments. Interpolating ODOM at scan times would leak the
reference into the prior. The honest increment of scan k is from the ODOM pose in force right
after scan k-1 (the reset pose when the stream was reset) to the last ODOM pose before scan k;
the prior is these increments chained from the identity. In a raw log (no resets) the same rule
gives the plain ODOM increments.

**The reference.** A log is taken as corrected, and its laser poses as the reference, when
the ODOM stream is reset to the laser pose after most scans, or when the laser poses and the
odometry fields of the same messages do not differ by one rigid mounting offset (they were
corrected independently). Otherwise the laser poses are raw odometry and there is no reference.

**Ranges.** CARMEN writes "no return" as the sensor's maximum (81.83, 81.91, 50 m ...): readings
at the log's largest value (or at ROBOTLASER1's stated maximum) and non-positive ones become
`inf`. FLASER beams span the field of view (180° unless a PARAM says otherwise): with an even
n the angles are `-fov/2 + i·fov/n`, with an odd n they are evenly spaced over `[-fov/2, fov/2]`.

**Timestamps** that are not finite or not strictly increasing (they go backwards in some logs,
are all equal or all zero in others) are reported and replaced by scan order.
"""

from __future__ import annotations

import contextlib
import gzip
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from frontends.sensor_log import SensorLog
from linslam.errors import InputError
from linslam.se2 import SE2, between_batch, compose_batch

logger = logging.getLogger(__name__)

_LASER_MESSAGES = ("ROBOTLASER1", "FLASER")
#: A reset ODOM line repeats the scan's pose as printed (6 significant digits): equal to this.
_RESET_TOLERANCE = 1e-4
#: Laser pose and odometry fields of one message are "the same rigid offset apart" within
#: this (m, rad): the print precision of CARMEN's %.6g poses over tens of metres.
_OFFSET_TOLERANCE = 1e-3


def is_carmen_path(path: str | Path) -> bool:
    """True for a file named `*.log` or `*.log.gz` (CARMEN's own names)."""
    name = Path(path).name.lower()
    return name.endswith(".log") or name.endswith(".log.gz")


@dataclass
class _Laser:
    line: int
    t_s: float
    ranges: list[float]
    angles: NDArray[np.float64] | None  # ROBOTLASER1: explicit
    max_range_m: float | None  # ROBOTLASER1: explicit
    laser_pose: tuple[float, float, float]
    odom_pose: tuple[float, float, float]


def _open(path: Path):
    if path.name.lower().endswith(".gz"):
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return path.open("rt", encoding="ascii", errors="replace")


def _parse_flaser(fields: list[str], line: int) -> _Laser:
    n = int(fields[1])
    if n <= 0 or len(fields) < n + 9:
        raise ValueError(f"FLASER with {n} readings needs {n + 9} fields, has {len(fields)}")
    values = [float(v) for v in fields[2 : n + 9]]
    return _Laser(
        line=line,
        t_s=values[n + 6],
        ranges=values[:n],
        angles=None,
        max_range_m=None,
        laser_pose=(values[n], values[n + 1], values[n + 2]),
        odom_pose=(values[n + 3], values[n + 4], values[n + 5]),
    )


def _parse_robotlaser(fields: list[str], line: int) -> _Laser:
    start, fov, resolution, max_range = (float(v) for v in fields[2:6])
    n = int(fields[8])
    m = int(fields[9 + n])
    q = 10 + n + m  # first field after the remissions
    if n <= 0 or len(fields) < q + 12:
        raise ValueError(f"ROBOTLASER1 with {n} readings needs {q + 12} fields")
    ranges = [float(v) for v in fields[9 : 9 + n]]
    pose = [float(v) for v in fields[q : q + 6]]
    angles = start + resolution * np.arange(n)
    if not (math.isfinite(start) and math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"ROBOTLASER1 start {start} and resolution {resolution} are unusable")
    del fov  # the angles follow from start and resolution
    return _Laser(
        line=line,
        t_s=float(fields[q + 11]),
        ranges=ranges,
        angles=angles,
        max_range_m=max_range if max_range > 0 else None,
        laser_pose=(pose[0], pose[1], pose[2]),
        odom_pose=(pose[3], pose[4], pose[5]),
    )


def flaser_angles(n: int, fov_rad: float = math.pi) -> NDArray[np.float64]:
    """Beam angles of an n-beam FLASER scan over `fov_rad`, centred on the heading.

    Even n (180, 360): `-fov/2 + i·fov/n` (the SICK's 1° or 0.5° steps starting at -90°); odd n
    (181, 361): both ends included. Checked by map sharpness at the reference poses
    (`tests/test_carmen.py`).
    """
    if n % 2 == 1:
        return np.linspace(-0.5 * fov_rad, 0.5 * fov_rad, n)
    return -0.5 * fov_rad + fov_rad / n * np.arange(n)


def read_carmen_log(path: str | Path, reference: bool | None = None) -> SensorLog:
    """Read a CARMEN log into a `SensorLog` (see the module docstring).

    Args:
        path: a `.log` or `.log.gz` file.
        reference: take the laser poses as the reference (True), never (False), or decide
            from the log (None).
    Raises:
        InputError: unreadable file, or no laser scan in it. Malformed lines are skipped with
            a warning naming them.
    """
    path = Path(path)
    lasers: dict[str, list[_Laser]] = {kind: [] for kind in _LASER_MESSAGES}
    # the ODOM stream, each line with the index of the laser message (of either kind) before it
    odom: list[tuple[int, tuple[float, float, float], str]] = []
    params: dict[str, str] = {}
    skipped: list[int] = []
    try:
        with _open(path) as handle:
            for number, text in enumerate(handle, start=1):
                fields = text.split()
                if not fields or fields[0].startswith("#"):
                    continue
                kind = fields[0]
                try:
                    if kind == "FLASER":
                        lasers["FLASER"].append(_parse_flaser(fields, number))
                    elif kind == "ROBOTLASER1":
                        lasers["ROBOTLASER1"].append(_parse_robotlaser(fields, number))
                    elif kind == "ODOM":
                        x, y, theta = (float(v) for v in fields[1:4])
                        odom.append((number, (x, y, theta), "ODOM"))
                    elif kind == "PARAM" and len(fields) >= 3:
                        params[fields[1]] = fields[2]
                except (ValueError, IndexError):
                    skipped.append(number)
    except (OSError, EOFError, gzip.BadGzipFile) as error:
        raise InputError(f"cannot read the CARMEN log: {error}", path) from None
    warnings: list[str] = []
    if skipped:
        warnings.append(f"{len(skipped)} malformed line(s) skipped (first: line {skipped[0]})")
    kind = next((k for k in _LASER_MESSAGES if lasers[k]), None)
    if kind is None:
        raise InputError(
            "no laser scan (FLASER or ROBOTLASER1 line) in this file: is it a CARMEN log?", path
        )
    scans = lasers[kind]
    if kind == "ROBOTLASER1" and lasers["FLASER"]:
        warnings.append("both ROBOTLASER1 and FLASER scans: using ROBOTLASER1 (explicit angles)")
    lengths = {len(s.ranges) for s in scans}
    if len(lengths) > 1:
        beams = max(lengths, key=lambda b: sum(len(s.ranges) == b for s in scans))
        dropped = [s.line for s in scans if len(s.ranges) != beams]
        warnings.append(
            f"{len(dropped)} scan(s) with a beam count other than {beams} skipped "
            f"(first: line {dropped[0]})"
        )
        scans = [s for s in scans if len(s.ranges) == beams]
    n_beams = len(scans[0].ranges)

    ranges = np.array([s.ranges for s in scans], dtype=np.float64)
    angles, stated_max = _beam_angles(scans, params, n_beams)
    no_return = stated_max if stated_max is not None else float(np.nanmax(ranges))
    invalid = ~np.isfinite(ranges) | (ranges <= 0.0) | (ranges >= no_return)
    ranges[invalid] = np.inf

    times, time_warning = _scan_times(np.array([s.t_s for s in scans]), [s.line for s in scans])
    if time_warning:
        warnings.append(time_warning)
    laser_poses = np.array([s.laser_pose for s in scans], dtype=np.float64)
    odom_fields = np.array([s.odom_pose for s in scans], dtype=np.float64)
    T_robot_laser = _laser_offset(params)
    wheel, resets = _wheel_prior(scans, odom, odom_fields, T_robot_laser)
    corrected = resets > 0.5 * len(scans) or not _rigidly_offset(odom_fields, laser_poses)
    if reference is None:
        reference = corrected
    if not odom and corrected:
        warnings.append(
            "no ODOM stream and the laser poses look corrected: the wheel prior is taken from "
            "the scans' odometry fields, which may hold the reference; check the log"
        )
    for warning in warnings:
        logger.warning("%s: %s", path, warning)
    return SensorLog(
        scan_times_s=times,
        ranges_m=ranges,
        angles_rad=angles,
        wheel_times_s=times.copy(),
        wheel_poses=wheel,
        truth_times_s=times.copy() if reference else None,
        truth_poses=laser_poses if reference else None,
        min_range_m=None,
        max_range_m=no_return,
        name=path.name.removesuffix(".gz").removesuffix(".log"),
        warnings=tuple(warnings),
    )


def _beam_angles(
    scans: list[_Laser], params: dict[str, str], n: int
) -> tuple[NDArray[np.float64], float | None]:
    """Beam angles in the laser frame and the stated maximum range (ROBOTLASER1 only)."""
    if scans[0].angles is not None:
        stated = [s.max_range_m for s in scans if s.max_range_m is not None]
        return np.asarray(scans[0].angles, dtype=np.float64), (min(stated) if stated else None)
    fov_deg = 180.0
    for key in ("laser_front_laser_fov", "laser_laser1_fov"):
        if key in params:
            with contextlib.suppress(ValueError):
                fov_deg = float(params[key])
            break
    return flaser_angles(n, math.radians(fov_deg)), None


def _scan_times(
    stamps: NDArray[np.float64], lines: list[int]
) -> tuple[NDArray[np.float64], str | None]:
    """The scan times, or scan order (`k · median step`) when the stamps are broken."""
    steps = np.diff(stamps)
    if np.all(np.isfinite(stamps)) and np.all(steps > 0):
        return stamps, None
    bad = np.flatnonzero(~np.isfinite(steps) | (steps <= 0))
    good = steps[np.isfinite(steps) & (steps > 0)]
    period = float(np.median(good)) if len(good) else 1.0
    first = lines[int(bad[0]) + 1] if len(bad) else lines[0]
    start = float(stamps[0]) if math.isfinite(stamps[0]) else 0.0
    message = (
        f"scan timestamps are not strictly increasing at {len(bad)} of {len(stamps)} scans "
        f"(first: line {first}); using scan order, one scan every {period:.3g} s"
    )
    return start + period * np.arange(len(stamps), dtype=np.float64), message


def _laser_offset(params: dict[str, str]) -> SE2:
    """The front laser's pose on the robot, from CARMEN's PARAM lines (identity if absent)."""

    def number(key: str) -> float:
        try:
            return float(params.get(key, 0.0))
        except ValueError:
            return 0.0

    return SE2(
        number("robot_frontlaser_offset"),
        number("robot_frontlaser_side_offset"),
        number("robot_frontlaser_angular_offset"),
    )


def _rigidly_offset(odom_fields: NDArray[np.float64], laser: NDArray[np.float64]) -> bool:
    """True when every laser pose is its message's odometry pose times one fixed offset."""
    offsets = between_batch(odom_fields, laser)
    spread = np.abs(offsets - np.median(offsets, axis=0))
    spread[:, 2] = np.abs(np.angle(np.exp(1j * spread[:, 2])))
    return bool(np.all(spread < _OFFSET_TOLERANCE * np.array([1.0, 1.0, 1.0])) or len(laser) < 2)


def _wheel_prior(
    scans: list[_Laser],
    odom: list[tuple[int, tuple[float, float, float], str]],
    odom_fields: NDArray[np.float64],
    T_robot_laser: SE2,
) -> tuple[NDArray[np.float64], int]:
    """`(S, 3)` wheel poses of the laser, chained from honest increments, and the number of
    ODOM resets found (see the module docstring)."""
    increments = np.zeros((len(scans), 3))
    resets = 0
    if not odom:
        # only the scans' own odometry fields (robot poses): their increments
        steps = between_batch(odom_fields[:-1], odom_fields[1:])
        increments[1:] = steps
    else:
        odom_lines = np.array([o[0] for o in odom])
        odom_poses = np.array([o[1] for o in odom], dtype=np.float64)
        scan_lines = np.array([s.line for s in scans])
        # the last ODOM before each scan, and the first ODOM after it
        before = np.searchsorted(odom_lines, scan_lines) - 1
        for k in range(1, len(scans)):
            b, e = before[k - 1], before[k]
            base = odom_poses[b] if b >= 0 else None
            first_after = b + 1
            if first_after <= e:
                candidate = odom_poses[first_after]
                laser = np.asarray(scans[k - 1].laser_pose)
                if np.all(
                    np.abs(candidate - laser) <= _RESET_TOLERANCE * np.maximum(1.0, np.abs(laser))
                ):
                    base = candidate  # the stream was reset to the scan's pose
                    resets += 1
            if base is None and e > b:
                # no ODOM line before scan k-1 (a raw log's start): its own odometry fields
                # are the wheel pose then (a corrected log always has the reset line instead)
                base = odom_fields[k - 1]
            if base is None or e < 0:
                continue
            increments[k] = between_batch(base, odom_poses[e])
    # robot-frame increments moved to the laser: T_laser⁻¹ T_inc T_laser
    offset = T_robot_laser.as_array()
    if np.any(offset != 0.0):
        inverse = T_robot_laser.inverse().as_array()
        increments = compose_batch(compose_batch(inverse, increments), offset)
    poses = np.zeros((len(scans), 3))
    for k in range(1, len(scans)):
        poses[k] = compose_batch(poses[k - 1], increments[k])
    return poses, resets
