"""`linslam compare`: linslam's stages against GTSAM's baselines, on the same g2o files.

For each file, in one run: linslam `solve` (its "seed", "linear" and "gauss-newton" stages,
from one solve with refine="gauss-newton"), GTSAM Levenberg-Marquardt started from chained
odometry, GTSAM LAGO, and GTSAM LM started from linslam's linear answer. Every method is
scored in g2o's χ²; GTSAM's own error (½ Σ ‖Log‖²_Ω) stands beside each GTSAM result, and the
χ² of files with a known optimum (DESIGN.md) is also given as a ratio χ²/χ²_opt.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import typer

from linslam.errors import LinslamError
from sim.errors import SimError

#: Methods in table order: (key, column title).
METHODS: tuple[tuple[str, str], ...] = (
    ("seed", "linslam none"),
    ("linear", "linslam linear"),
    ("gauss-newton", "linslam gauss-newton"),
    ("gtsam-lm-odometry", "GTSAM LM from odometry"),
    ("gtsam-lago", "GTSAM LAGO"),
    ("gtsam-lm-linslam", "GTSAM LM from linslam linear"),
)
_GTSAM = {"gtsam-lm-odometry", "gtsam-lago", "gtsam-lm-linslam"}

NOTES = (
    "χ² is g2o's (DESIGN.md, 'Cost definition'); /opt is χ² over the reference optimum. "
    "GTSAM err is GTSAM's own error ½·Σ‖Log(T_ik⁻¹T_i⁻¹T_k)‖²_Ω, the cost GTSAM minimises. "
    "linslam times are cumulative (what refine=<stage> costs, file reading excluded); "
    "GTSAM times are the optimisation alone (factor-graph building excluded); "
    "LM from linslam counts only LM's own time."
)


@dataclass(frozen=True)
class MethodScore:
    """One method's result on one file; `error` is set (and the rest NaN) when it failed."""

    chi2: float = math.nan
    seconds: float = math.nan
    gtsam_error: float | None = None
    iterations: int | None = None
    error: str | None = None


@dataclass
class FileComparison:
    """Every method's score on one g2o file."""

    path: Path
    num_nodes: int
    num_edges: int
    chi2_optimum: float | None
    scores: dict[str, MethodScore] = field(default_factory=dict)

    @property
    def failed(self) -> bool:
        return any(score.error for score in self.scores.values())


def _progress(message: str) -> None:
    print(f"linslam compare: {message}", file=sys.stderr, flush=True)


def compare_file(path: Path) -> FileComparison:
    """Run linslam and the GTSAM baselines on one g2o file and score them all.

    Raises:
        InputError: the file cannot be read as a 2D g2o pose graph.
    """
    from linslam import chi2, read_g2o, solve
    from sim.harness import baselines

    _progress(f"{path}: reading")
    graph = read_g2o(path)
    result = FileComparison(
        path=path,
        num_nodes=graph.num_nodes,
        num_edges=graph.num_edges,
        chi2_optimum=baselines.REFERENCE_CHI2_OPTIMA.get(path.stem),
    )
    linear_poses = None
    try:
        _progress(f"{path}: linslam solve (refine=gauss-newton)")
        solution = solve(graph, refine="gauss-newton")
        elapsed = 0.0
        for stage in solution.stages:
            elapsed += stage.seconds
            result.scores[stage.name] = MethodScore(chi2=stage.chi2, seconds=elapsed)
        # LM's start is the linear stage's answer (in the first keyframe's frame).
        linear_poses = next(s.poses for s in solution.stages if s.name == "linear")
    except LinslamError as error:
        _progress(f"{path}: linslam failed: {error}")
        for key in ("seed", "linear", "gauss-newton"):
            result.scores.setdefault(key, MethodScore(error=str(error)))

    runs = [
        (
            "gtsam-lm-odometry",
            "GTSAM LM from odometry",
            lambda: baselines.gtsam_lm_from_odometry(graph),
        ),
        ("gtsam-lago", "GTSAM LAGO", lambda: baselines.gtsam_lago(graph)),
    ]
    if linear_poses is not None:
        runs.append(
            (
                "gtsam-lm-linslam",
                "GTSAM LM from linslam linear",
                lambda: baselines.gtsam_levenberg_marquardt(
                    graph, linear_poses, name="gtsam-lm-linslam"
                ),
            )
        )
    else:
        result.scores["gtsam-lm-linslam"] = MethodScore(error="no linslam answer to start from")
    for key, title, run in runs:
        _progress(f"{path}: {title}")
        try:
            baseline = run()
        except LinslamError as error:
            _progress(f"{path}: {title} failed: {error}")
            result.scores[key] = MethodScore(error=str(error))
            continue
        except RuntimeError as error:  # GTSAM's C++ exceptions arrive as RuntimeError
            message = " ".join(str(error).split()[:20])
            _progress(f"{path}: {title} failed in GTSAM: {message}")
            result.scores[key] = MethodScore(error=message)
            continue
        result.scores[key] = MethodScore(
            chi2=chi2(graph, baseline.poses),
            seconds=baseline.seconds,
            gtsam_error=baseline.gtsam_error,
            iterations=baseline.iterations,
        )
    return result


# --- tables -------------------------------------------------------------------------------


def _columns(with_optimum: bool) -> list[tuple[str, str]]:
    """(group, metric) of every column; a group is a method, or "" for the file's own columns."""
    columns = [("", "file"), ("", "N"), ("", "M")]
    if with_optimum:
        columns.append(("", "χ²_opt"))
    for key, title in METHODS:
        columns.append((title, "χ²"))
        if with_optimum:
            columns.append((title, "/opt"))
        if key in _GTSAM:
            columns.append((title, "GTSAM err"))
        columns.append((title, "s"))
    return columns


def _number(value: float | None, digits: int) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.{digits}g}"


def _ratio(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.6f}" if value < 10 else f"{value:.5g}"


def _cells(row: FileComparison, with_optimum: bool) -> list[str]:
    cells = [row.path.name, str(row.num_nodes), str(row.num_edges)]
    if with_optimum:
        cells.append(_number(row.chi2_optimum, 7))
    for key, _ in METHODS:
        score = row.scores.get(key, MethodScore(error="not run"))
        cells.append("failed" if score.error else _number(score.chi2, 7))
        if with_optimum:
            ratio = score.chi2 / row.chi2_optimum if row.chi2_optimum and not score.error else None
            cells.append(_ratio(ratio))
        if key in _GTSAM:
            cells.append(_number(score.gtsam_error, 7))
        cells.append(f"{score.seconds:.3f}" if math.isfinite(score.seconds) else "—")
    return cells


def markdown_table(rows: list[FileComparison]) -> str:
    """The comparison as a GitHub markdown table, one row per file, with a note on units."""
    with_optimum = any(row.chi2_optimum is not None for row in rows)
    columns = [f"{group} {metric}".strip() for group, metric in _columns(with_optimum)]
    lines = [
        "| " + " | ".join(columns) + " |",
        "|" + "|".join("---" if c == "file" else "---:" for c in columns) + "|",
    ]
    lines += ["| " + " | ".join(_cells(row, with_optimum)) + " |" for row in rows]
    return "\n".join([*lines, "", NOTES, ""])


def _stacked_cell(row: FileComparison, key: str) -> str:
    """One method's numbers stacked in one terminal cell: χ², /opt, GTSAM err, seconds."""
    score = row.scores.get(key, MethodScore(error="not run"))
    if score.error:
        return "failed"
    lines = [_number(score.chi2, 7)]
    if row.chi2_optimum:
        lines.append(f"×{_ratio(score.chi2 / row.chi2_optimum)}")
    if key in _GTSAM:
        lines.append(f"err {_number(score.gtsam_error, 6)}")
    lines.append(f"{score.seconds:.3f} s")
    return "\n".join(lines)


def print_rich_table(rows: list[FileComparison]) -> None:
    """The comparison as a rich table on the terminal: one row per file, one column per method.

    The markdown table's 25 columns do not fit a terminal, so each method's numbers are
    stacked in one cell (χ², ×χ²_opt, GTSAM err, seconds).
    """
    from rich.console import Console
    from rich.table import Table

    with_optimum = any(row.chi2_optimum is not None for row in rows)
    table = Table(title="linslam vs GTSAM (g2o χ²)", caption=NOTES, show_lines=True)
    table.add_column("file", no_wrap=True)
    table.add_column("N / M", justify="right")
    if with_optimum:
        table.add_column("χ²_opt", justify="right")
    for _, title in METHODS:
        table.add_column(title, justify="right")
    for row in rows:
        cells = [row.path.name, f"{row.num_nodes}\n{row.num_edges}"]
        if with_optimum:
            cells.append(_number(row.chi2_optimum, 7))
        cells += [_stacked_cell(row, key) for key, _ in METHODS]
        table.add_row(*cells)
    Console().print(table)


def compare(
    paths: Annotated[list[Path], typer.Argument(help="g2o files to compare on", metavar="IN.g2o")],
    markdown: Annotated[bool, typer.Option("--markdown", help="print a markdown table")] = False,
) -> None:
    """Compare linslam's stages with GTSAM LM, LAGO and LM-from-linslam on g2o files.

    One row per file: g2o χ² and time of each method, GTSAM's own error beside GTSAM's
    results, and χ²/χ²_opt for the data sets with a known optimum. Progress goes to stderr.
    When a method fails on a file its cells say "failed", the reason goes to stderr, the
    table is still printed, and the command then exits with an error (code 2).
    """
    import gtsam  # noqa: F401  (the baselines extra: without it, say so before any work)

    rows = [compare_file(path) for path in paths]
    if markdown:
        print(markdown_table(rows), end="")
    else:
        print_rich_table(rows)
    failed = [f"{row.path.name} ({', '.join(k for k, v in row.scores.items() if v.error)})"
              for row in rows if row.failed]  # fmt: skip
    if failed:
        # An error, not typer.Exit: `sim.cli.main` runs typer with standalone_mode=False, which
        # turns Exit into a return value that main does not pass on.
        raise SimError(f"compare: methods failed on {'; '.join(failed)}; reasons above")
