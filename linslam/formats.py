"""File formats: g2o pose graphs (`VERTEX_SE2`, `EDGE_SE2`) and TUM trajectories.

Writers are atomic: they write a temporary file beside the target and rename it, so a
failure never leaves a half-written output.
"""

from __future__ import annotations

import logging
import math
import os
import stat
import tempfile
import warnings
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from linslam.errors import InputError
from linslam.graph import PoseGraph

logger = logging.getLogger(__name__)

_UPPER = np.array([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)])


@dataclass
class G2oReadReport:
    """What `read_g2o` skipped: unknown tags and how often each appeared."""

    skipped_tags: Counter[str] = field(default_factory=Counter)

    @property
    def skipped(self) -> int:
        return sum(self.skipped_tags.values())


def _float(token: str, path: Path, line: int, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise InputError(f"{what} is not a number: {token!r}", path, line) from None
    if not math.isfinite(value):
        raise InputError(f"{what} is not finite: {token!r}", path, line)
    return value


def _int(token: str, path: Path, line: int, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise InputError(f"{what} is not an integer id: {token!r}", path, line) from None


def read_g2o(path: str | Path, report: G2oReadReport | None = None) -> PoseGraph:
    """Read a 2D g2o file into a validated `PoseGraph`.

    `VERTEX_SE2 id x y θ` and `EDGE_SE2 i k x y θ I11 I12 I13 I22 I23 I33` are read; other
    tags are skipped and counted (in `report`, and logged). A file of edges only is fine:
    its keyframes are the ids the edges mention.

    Raises:
        InputError: empty or unreadable file, malformed line (with its line number),
            non-finite value, unknown or repeated vertex, bad information matrix.
    """
    path = Path(path)
    report = report if report is not None else G2oReadReport()
    try:
        text = path.read_text(encoding="utf-8")
    except IsADirectoryError:
        raise InputError("is a folder, not a g2o file", path) from None
    except OSError as error:
        raise InputError(f"cannot read the file: {error.strerror}", path) from None
    except UnicodeDecodeError as error:
        raise InputError(
            f"not a text g2o file (byte {error.start} is not UTF-8): give a 2D g2o pose graph",
            path,
        ) from None
    vertex_ids: list[int] = []
    vertex_poses: list[tuple[float, float, float]] = []
    vertex_lines: dict[int, int] = {}
    i_ids: list[int] = []
    k_ids: list[int] = []
    measurements: list[tuple[float, float, float]] = []
    upper: list[list[float]] = []
    lines: list[int] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        tag = tokens[0]
        if tag == "VERTEX_SE2":
            if len(tokens) != 5:
                raise InputError(
                    f"VERTEX_SE2 needs 4 values (id x y theta), found {len(tokens) - 1}",
                    path,
                    number,
                )
            node = _int(tokens[1], path, number, "vertex id")
            if node in vertex_lines:
                raise InputError(
                    f"vertex {node} is defined twice (first on line {vertex_lines[node]})",
                    path,
                    number,
                )
            vertex_lines[node] = number
            vertex_ids.append(node)
            vertex_poses.append(tuple(_float(t, path, number, "vertex pose") for t in tokens[2:5]))
        elif tag == "EDGE_SE2":
            if len(tokens) != 12:
                raise InputError(
                    "EDGE_SE2 needs 11 values (i k x y theta and 6 of the upper-triangular "
                    f"information), found {len(tokens) - 1}",
                    path,
                    number,
                )
            i_ids.append(_int(tokens[1], path, number, "edge start"))
            k_ids.append(_int(tokens[2], path, number, "edge end"))
            measurements.append(tuple(_float(t, path, number, "edge pose") for t in tokens[3:6]))
            upper.append([_float(t, path, number, "information") for t in tokens[6:12]])
            lines.append(number)
        else:
            report.skipped_tags[tag] += 1
    if report.skipped:
        logger.info(
            "%s: skipped %d lines of unknown tags %s",
            path,
            report.skipped,
            dict(report.skipped_tags),
        )
    if not vertex_ids and not i_ids:
        raise InputError("no VERTEX_SE2 or EDGE_SE2 lines: is this a 2D g2o file?", path)
    if not i_ids:
        raise InputError("no EDGE_SE2 constraints: nothing to solve", path)

    info = np.zeros((len(upper), 3, 3))
    u = np.asarray(upper, dtype=np.float64)
    info[:, _UPPER[:, 0], _UPPER[:, 1]] = u
    info[:, _UPPER[:, 1], _UPPER[:, 0]] = u
    return PoseGraph.from_edges(
        vertex_ids if vertex_ids else None,
        i_ids,
        k_ids,
        measurements,
        information=info,
        initial_poses=vertex_poses if vertex_ids else None,
        edge_lines=lines,
        source=str(path),
    )


@contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[TextIO]:
    """Open a temporary file beside `path`; rename it onto `path` only if the block succeeds.

    The file gets the mode a plain `open` would give it (0644 under umask 022), or, when it
    replaces an existing file, that file's mode: temporary files are created private, and a
    rename must not make a shared output unreadable or change an input's permissions.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir():
        raise IsADirectoryError(21, "is a folder; give a file name", str(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
        try:
            file_mode = stat.S_IMODE(path.stat().st_mode)
        except FileNotFoundError:
            file_mode = 0o666 & ~current_umask()
        os.chmod(tmp, file_mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def current_umask() -> int:
    """The process's umask (read by setting it and putting it back at once)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


def format_g2o(graph: PoseGraph, poses: NDArray[np.float64] | None = None) -> str:
    """The g2o text of a graph with `(N, 3)` vertex poses (default: its initial poses)."""
    poses = graph.initial_poses if poses is None else np.asarray(poses, dtype=np.float64)
    out: list[str] = []
    if poses is not None:
        for node, (x, y, theta) in zip(graph.node_ids, poses, strict=True):
            out.append(f"VERTEX_SE2 {node} {float(x)!r} {float(y)!r} {float(theta)!r}")
    upper = graph.information[:, _UPPER[:, 0], _UPPER[:, 1]]
    ids = graph.node_ids
    for i, k, T, u in zip(ids[graph.edge_i], ids[graph.edge_k], graph.T_ik, upper, strict=True):
        values = " ".join(repr(float(v)) for v in (*T, *u))
        out.append(f"EDGE_SE2 {i} {k} {values}")
    return "\n".join(out) + "\n"


def write_g2o(path: str | Path, graph: PoseGraph, poses: NDArray[np.float64] | None = None) -> None:
    """Write a graph (and `(N, 3)` vertex poses) as g2o, atomically. Floats round-trip exactly."""
    text = format_g2o(graph, poses)
    with atomic_write(path) as handle:
        handle.write(text)


# --- TUM trajectories: `t x y z qx qy qz qw` (evo's convention) ---------------------------


def poses_to_tum(
    timestamps_s: NDArray[np.float64], poses: NDArray[np.float64]
) -> NDArray[np.float64]:
    """`(N, 8)` TUM rows of planar poses: z = 0, the heading as a quaternion about z."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    half = 0.5 * poses[:, 2]
    zeros = np.zeros(len(poses))
    return np.column_stack(
        [timestamps_s, poses[:, 0], poses[:, 1], zeros, zeros, zeros, np.sin(half), np.cos(half)]
    )


def tum_to_poses(rows: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Timestamps and `(N, 3)` planar poses from TUM rows (yaw from the quaternion)."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    qx, qy, qz, qw = rows[:, 4], rows[:, 5], rows[:, 6], rows[:, 7]
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return rows[:, 0], np.column_stack([rows[:, 1], rows[:, 2], yaw])


def write_tum(
    path: str | Path, timestamps_s: NDArray[np.float64], poses: NDArray[np.float64]
) -> None:
    """Write planar poses as a TUM trajectory file, atomically."""
    rows = poses_to_tum(np.asarray(timestamps_s, dtype=np.float64), poses)
    with atomic_write(path) as handle:
        np.savetxt(handle, rows, fmt="%.9f")


def read_tum(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Timestamps and `(N, 3)` planar poses of a TUM trajectory file."""
    path = Path(path)
    try:
        with warnings.catch_warnings():  # an empty file is refused below, not warned about
            warnings.simplefilter("ignore", UserWarning)
            rows = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError, UnicodeDecodeError) as error:
        raise InputError(f"not a TUM trajectory: {' '.join(str(error).split())}", path) from None
    if rows.size == 0:
        raise InputError("the TUM trajectory holds no poses", path)
    if rows.shape[1] != 8:
        raise InputError(
            f"TUM rows need 8 columns (t x y z qx qy qz qw), found {rows.shape[1]}", path
        )
    bad = np.flatnonzero(~np.isfinite(rows).all(axis=1))
    if bad.size:
        raise InputError(
            f"pose {bad[0] + 1} (of {len(rows)}) holds a non-finite value; every entry must "
            "be a finite number",
            path,
        )
    return tum_to_poses(rows)
