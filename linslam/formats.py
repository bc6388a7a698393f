"""File formats: g2o pose graphs (`VERTEX_SE2`, `EDGE_SE2`, `FIX`) and TUM trajectories.

Writers are atomic: they write a temporary file beside the target and rename it, so a
failure never leaves a half-written output.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import re
import shutil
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

from linslam.errors import InputError, format_node_list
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


@dataclass
class _Parsed:
    """The numbers of a g2o file, before any validation of the graph."""

    vertex_ids: NDArray[np.int64]
    vertex_poses: NDArray[np.float64]  # (V, 3)
    edge_i: NDArray[np.int64]
    edge_k: NDArray[np.int64]
    edge_values: NDArray[np.float64]  # (M, 9): x y θ and the upper-triangular information
    edge_lines: NDArray[np.int64]
    fixed: dict[int, int]  # fixed vertex id -> line of its first FIX


def read_g2o(path: str | Path, report: G2oReadReport | None = None) -> PoseGraph:
    """Read a 2D g2o file into a validated `PoseGraph`.

    `VERTEX_SE2 id x y θ` and `EDGE_SE2 i k x y θ I11 I12 I13 I22 I23 I33` are read; other
    tags are skipped and counted (in `report`, and logged). A file of edges only is fine:
    its keyframes are the ids the edges mention. `FIX id` holds that vertex at its
    `VERTEX_SE2` pose: the answer's frame is chosen so that it sits there (the cost does
    not depend on the frame, so this honours the FIX exactly). One fixed vertex at most.

    A well-formed file is parsed by whole-file array operations (a 10^6-keyframe file in a
    few seconds); anything unusual falls back to reading line by line, which gives the
    exact message and line of the first problem.

    Raises:
        InputError: empty or unreadable file, malformed line (with its line number),
            non-finite value, unknown or repeated vertex, bad information matrix, a FIX of
            several vertices or of one without a pose.
    """
    path = Path(path)
    report = report if report is not None else G2oReadReport()
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise InputError("is a folder, not a g2o file", path) from None
    except OSError as error:
        raise InputError(f"cannot read the file: {error.strerror}", path) from None
    _check_utf8(data, path)
    skipped: Counter[str] = Counter()
    parsed = _parse_fast(data, skipped)
    if parsed is None or not (len(parsed.vertex_ids) or len(parsed.edge_i)):
        # Nothing parsed fast: the line reader says why (binary, no 2D tags, a bad line).
        skipped = Counter()
        parsed = _parse_by_line(data, path, skipped)
    report.skipped_tags.update(skipped)
    if report.skipped:
        logger.info(
            "%s: skipped %d lines of unknown tags %s",
            path,
            report.skipped,
            dict(report.skipped_tags),
        )
    if not len(parsed.vertex_ids) and not len(parsed.edge_i):
        raise InputError("no VERTEX_SE2 or EDGE_SE2 lines: is this a 2D g2o file?", path)
    if not len(parsed.edge_i):
        raise InputError("no EDGE_SE2 constraints: nothing to solve", path)
    fixed_id = _fixed_vertex(parsed, path)

    u = parsed.edge_values[:, 3:]
    info = np.zeros((len(u), 3, 3))
    info[:, _UPPER[:, 0], _UPPER[:, 1]] = u
    info[:, _UPPER[:, 1], _UPPER[:, 0]] = u
    has_vertices = len(parsed.vertex_ids) > 0
    return PoseGraph.from_edges(
        parsed.vertex_ids if has_vertices else None,
        parsed.edge_i,
        parsed.edge_k,
        parsed.edge_values[:, :3],
        information=info,
        initial_poses=parsed.vertex_poses if has_vertices else None,
        edge_lines=parsed.edge_lines,
        source=str(path),
        fixed_id=fixed_id,
    )


def _fixed_vertex(parsed: _Parsed, path: Path) -> int | None:
    """The one vertex FIX lines name, checked to have a pose; None without FIX lines."""
    if not parsed.fixed:
        return None
    if len(parsed.fixed) > 1:
        ids = sorted(parsed.fixed)
        raise InputError(
            f"FIX holds {len(ids)} vertices ({format_node_list(ids)}): linslam fixes the "
            "frame by one keyframe and cannot hold several at given poses; keep one FIX",
            path,
            parsed.fixed[ids[1]],
        )
    [(node, line)] = parsed.fixed.items()
    if node not in set(parsed.vertex_ids.tolist()):
        raise InputError(
            f"FIX {node}: vertex {node} has no VERTEX_SE2 line, so there is no pose to hold "
            "it at; add the vertex or drop the FIX line",
            path,
            line,
        )
    return node


# The fast path's lines: tag at column 0, integer ids, then the rest of the line, whose
# values are counted by a sentinel (below). Anything else goes to the line-by-line reader.
# Each pattern starts with the newline before the tag (the text gets one prepended): a
# literal prefix lets the engine skip ahead, where `^` with MULTILINE tries every byte (10x).
_EDGE_LINE = re.compile(rb"\nEDGE_SE2[ \t]+(-?\d+)[ \t]+(-?\d+)[ \t]([^\n]*)")
_VERTEX_LINE = re.compile(rb"\nVERTEX_SE2[ \t]+(-?\d+)[ \t]([^\n]*)")
_TAGS = {b"EDGE_SE2": 0, b"VERTEX_SE2": 1, b"FIX": 2}


@contextmanager
def _collector_paused() -> Iterator[None]:
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _integers(fields: tuple[bytes, ...]) -> NDArray[np.int64] | None:
    """The integers of `fields` (one each), or None if any does not parse."""
    if not fields:
        return np.zeros(0, dtype=np.int64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            values = np.fromstring(b" ".join(fields), dtype=np.int64, sep=" ")
    except (ValueError, DeprecationWarning):
        return None
    return values if len(values) == len(fields) else None


def _floats(rests: tuple[bytes, ...], per_line: int) -> NDArray[np.float64] | None:
    """`(len(rests), per_line)` finite floats, or None unless every line has exactly
    `per_line` finite numbers.

    The lines are parsed as one: a `nan` sentinel after each line must land in the last
    column, so a line with too few or too many values shifts it and is caught.
    """
    if not rests:
        return np.zeros((0, per_line))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            values = np.fromstring(b" nan ".join(rests) + b" nan", dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning):
        return None
    if len(values) != (per_line + 1) * len(rests):
        return None
    values = values.reshape(len(rests), per_line + 1)
    if not (np.all(np.isnan(values[:, -1])) and np.all(np.isfinite(values[:, :-1]))):
        return None
    return values[:, :-1]


def _parse_fast(data: bytes, skipped: Counter[str]) -> _Parsed | None:
    """Parse a well-formed file with array operations; None sends it to `_parse_by_line`."""
    buf = np.frombuffer(data, dtype=np.uint8)
    breaks = np.flatnonzero(buf == ord("\n"))
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(buf)]])
    if len(starts) and starts[-1] == len(buf):  # the newline at the end of the last line
        starts, ends = starts[:-1], ends[:-1]
    width = 11
    head = np.concatenate([buf, np.zeros(width, np.uint8)])[starts[:, None] + np.arange(width)]
    head[np.arange(width)[None] >= (ends - starts)[:, None]] = 0
    blank = (ends == starts) | ((ends - starts == 1) & (head[:, 0] == ord("\r")))
    comment = head[:, 0] == ord("#")

    def tagged(tag: bytes) -> NDArray[np.bool_]:
        n = len(tag)
        match = np.all(head[:, :n] == np.frombuffer(tag, np.uint8), axis=1)
        return match & np.isin(head[:, n], (ord(" "), ord("\t")))

    kind = np.full(len(starts), -1)
    for tag, code in _TAGS.items():
        kind[tagged(tag)] = code
    other = np.flatnonzero((kind < 0) & ~blank & ~comment)
    for line in other:  # unknown tags: few in any file; a known tag here means odd spacing
        tokens = data[starts[line] : ends[line]].split()
        if not tokens:
            continue
        if tokens[0].startswith(b"#") or tokens[0] in _TAGS:
            return None
        skipped[tokens[0].decode(errors="replace")] += 1

    text = b"\n" + data
    with _collector_paused():  # millions of tuples: the cyclic GC would rescan them all
        edges = _EDGE_LINE.findall(text)
        vertices = _VERTEX_LINE.findall(text)
        del text
        counts = np.bincount(kind[kind >= 0], minlength=3)
        if (len(edges), len(vertices)) != tuple(counts[:2]):
            return None  # a tagged line the patterns do not take: let the slow path say why
        ei, ek, e_rest = zip(*edges, strict=True) if edges else ((), (), ())
        del edges
        vi, v_rest = zip(*vertices, strict=True) if vertices else ((), ())
        del vertices
    edge_i, edge_k, vertex_ids = _integers(ei), _integers(ek), _integers(vi)
    edge_values, vertex_poses = _floats(e_rest, 9), _floats(v_rest, 3)
    if any(p is None for p in (edge_i, edge_k, vertex_ids, edge_values, vertex_poses)):
        return None
    if len(np.unique(vertex_ids)) != len(vertex_ids):
        return None  # a repeated vertex: the slow path names both lines
    fixed: dict[int, int] = {}
    for line in np.flatnonzero(kind == 2):
        ids = _integers(tuple(data[starts[line] : ends[line]].split()[1:]))
        if ids is None or not len(ids):
            return None
        for node in ids.tolist():
            fixed.setdefault(node, int(line) + 1)
    return _Parsed(
        vertex_ids=vertex_ids,
        vertex_poses=vertex_poses,
        edge_i=edge_i,
        edge_k=edge_k,
        edge_values=edge_values,
        edge_lines=np.flatnonzero(kind == 0) + 1,
        fixed=fixed,
    )


def _check_utf8(data: bytes, path: Path) -> None:
    """Refuse a binary or non-UTF-8 file in one line (decoded only if it is not ASCII)."""
    if not np.any(np.frombuffer(data, dtype=np.uint8) >= 0x80):
        return
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise InputError(
            f"not a text g2o file (byte {error.start} is not UTF-8): give a 2D g2o pose graph",
            path,
        ) from None


def _parse_by_line(data: bytes, path: Path, skipped: Counter[str]) -> _Parsed:
    """The reference reader, one line at a time: exact messages with line numbers."""
    text = data.decode("utf-8")  # checked by `_check_utf8`
    vertex_ids: list[int] = []
    vertex_poses: list[tuple[float, ...]] = []
    vertex_lines: dict[int, int] = {}
    i_ids: list[int] = []
    k_ids: list[int] = []
    values: list[list[float]] = []
    lines: list[int] = []
    fixed: dict[int, int] = {}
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
            pose = [_float(t, path, number, "edge pose") for t in tokens[3:6]]
            values.append(pose + [_float(t, path, number, "information") for t in tokens[6:12]])
            lines.append(number)
        elif tag == "FIX":
            if len(tokens) < 2:
                raise InputError("FIX needs the id of a vertex", path, number)
            for token in tokens[1:]:
                fixed.setdefault(_int(token, path, number, "fixed vertex id"), number)
        else:
            skipped[tag] += 1
    return _Parsed(
        vertex_ids=np.asarray(vertex_ids, dtype=np.int64),
        vertex_poses=np.asarray(vertex_poses, dtype=np.float64).reshape(-1, 3),
        edge_i=np.asarray(i_ids, dtype=np.int64),
        edge_k=np.asarray(k_ids, dtype=np.int64),
        edge_values=np.asarray(values, dtype=np.float64).reshape(-1, 9),
        edge_lines=np.asarray(lines, dtype=np.int64),
        fixed=fixed,
    )


@contextmanager
def folder_written_whole(out_dir: str | Path) -> Iterator[Path]:
    """A temporary sibling of `out_dir` to write a folder's files into, renamed onto
    `out_dir` (replacing it) when the block ends and removed on any error or Ctrl-C: the
    folder appears whole or not at all. Its mode follows the umask (mkdtemp's is private)."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        tmp.chmod(0o777 & ~current_umask())
        yield tmp
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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


#: Rows formatted at once by the writer: bounds its working memory (~0.5 KB a row).
_ROWS_PER_CHUNK = 65536


def _column_text(column: NDArray) -> NDArray[np.bytes_]:
    """Every value's text as fixed-width bytes: integers exactly, floats as Python's
    shortest round-trip `repr`. A float column formats each distinct value once (by bit
    pattern, so -0.0 stays -0.0): information matrices repeat, and `repr` is the cost."""
    if column.dtype.kind in "iu":
        return column.astype("S20")
    bits, where = np.unique(column.view(np.int64), return_inverse=True)
    if 4 * len(bits) <= len(column):
        return np.array(list(map(repr, bits.view(np.float64).tolist())), dtype="S")[where]
    return np.array(list(map(repr, column.tolist())), dtype="S")


def _format_rows(tag: bytes, columns: list[NDArray]) -> Iterator[bytes]:
    """Lines `tag c0 c1 ...`, chunk by chunk, with no Python loop over rows: each field's
    fixed-width text laid side by side with its separator, the padding NULs removed."""
    for lo in range(0, len(columns[0]), _ROWS_PER_CHUNK):
        texts = [_column_text(c[lo : lo + _ROWS_PER_CHUNK]) for c in columns]
        rows = len(texts[0])
        blocks = [np.broadcast_to(np.frombuffer(tag + b" ", np.uint8), (rows, len(tag) + 1))]
        for n, text in enumerate(texts):
            width = text.dtype.itemsize
            block = np.empty((rows, width + 1), dtype=np.uint8)
            block[:, :width] = np.frombuffer(text.tobytes(), np.uint8).reshape(rows, width)
            block[:, width] = ord("\n") if n == len(texts) - 1 else ord(" ")
            blocks.append(block)
        text = np.hstack(blocks)
        yield text[text != 0].tobytes()


def current_umask() -> int:
    """The process's umask (read by setting it and putting it back at once)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


def format_g2o(graph: PoseGraph, poses: NDArray[np.float64] | None = None) -> str:
    """The g2o text of a graph with `(N, 3)` vertex poses (default: its initial poses); a
    fixed keyframe gets its FIX line. Floats are written to round-trip exactly."""
    return _g2o_bytes(graph, poses).decode("ascii")


def _g2o_bytes(graph: PoseGraph, poses: NDArray[np.float64] | None = None) -> bytes:
    return b"".join(_g2o_chunks(graph, poses))


def _g2o_chunks(graph: PoseGraph, poses: NDArray[np.float64] | None) -> Iterator[bytes]:
    poses = graph.initial_poses if poses is None else np.asarray(poses, dtype=np.float64)
    ids = graph.node_ids
    if poses is not None:
        if poses.shape != (graph.num_nodes, 3):
            raise ValueError(f"{poses.shape} poses for a graph of {graph.num_nodes} keyframes")
        yield from _format_rows(b"VERTEX_SE2", [ids, *poses.T])
    if graph.fixed_keyframe is not None:
        yield b"FIX %d\n" % ids[graph.fixed_keyframe]
    upper = graph.information[:, _UPPER[:, 0], _UPPER[:, 1]]
    columns = [ids[graph.edge_i], ids[graph.edge_k], *graph.T_ik.T, *upper.T]
    yield from _format_rows(b"EDGE_SE2", columns)


def write_g2o(path: str | Path, graph: PoseGraph, poses: NDArray[np.float64] | None = None) -> None:
    """Write a graph (and `(N, 3)` vertex poses) as g2o, atomically. Floats round-trip exactly."""
    chunks = _g2o_chunks(graph, poses)
    first = next(chunks, b"")  # a bad argument fails here, before any file exists
    with atomic_write(path, "wb") as handle:
        handle.write(first)
        for chunk in chunks:
            handle.write(chunk)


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
