"""`linslam compare`: one table row per file, every method's χ² and time, GTSAM's own error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shared_data import REFERENCE_CHI2, data_file

from linslam.cost import chi2
from linslam.formats import write_g2o
from linslam.graph import PoseGraph
from linslam.se2 import between_batch, compose_batch, wrap_angle
from sim.cli import main
from sim.cli.compare import METHODS, compare_file


def _write_noisy_loop_graph(path: Path, seed: int = 2) -> PoseGraph:
    """A 30-keyframe square-ish loop with odometry, a few closures and small noise."""
    rng = np.random.default_rng(seed)
    n = 30
    steps = np.column_stack([np.full(n - 1, 1.0), np.zeros(n - 1), np.full(n - 1, 2 * np.pi / n)])
    truth = np.zeros((n, 3))
    for a in range(1, n):
        truth[a] = compose_batch(truth[a - 1], steps[a - 1])
    i = [*range(n - 1), 0, 5, 10, 3]
    k = [*range(1, n), n - 1, 20, 25, 17]
    T_ik = between_batch(truth[i], truth[k]) + rng.normal(
        scale=[0.02, 0.02, 0.005], size=(len(i), 3)
    )
    T_ik[:, 2] = wrap_angle(T_ik[:, 2])
    info = np.diag([2500.0, 2500.0, 40000.0])
    graph = PoseGraph.from_edges(None, i, k, T_ik, information=np.repeat(info[None], len(i), 0))
    write_g2o(path, graph)
    return graph


def _markdown_rows(text: str) -> tuple[list[str], list[list[str]]]:
    lines = [line for line in text.splitlines() if line.startswith("|")]
    split = [[cell.strip() for cell in line.strip("|").split("|")] for line in lines]
    return split[0], split[2:]


def test_compare_prints_one_markdown_row_per_file_with_every_methods_columns(tmp_path, capsys):
    path = tmp_path / "loop.g2o"
    graph = _write_noisy_loop_graph(path)
    assert main(["compare", str(path), "--markdown"]) == 0
    captured = capsys.readouterr()
    header, rows = _markdown_rows(captured.out)
    assert len(rows) == 1
    row = dict(zip(header, rows[0], strict=True))
    assert row["file"] == "loop.g2o" and row["N"] == "30" and row["M"] == str(graph.num_edges)
    for key, title in METHODS:
        assert float(row[f"{title} χ²"]) > 0  # noisy measurements: no method fits them exactly
        float(row[f"{title} s"])  # a number (to the millisecond: "0.000" for a fast one)
        assert (f"{title} GTSAM err" in row) == key.startswith("gtsam")
    # the stages refine (χ² of the seed, linear, Gauss-Newton each at most the one before)
    # and linslam's times are cumulative (what refine=<stage> costs)
    stages = ("none", "linear", "gauss-newton")
    chi2s = [float(row[f"linslam {stage} χ²"]) for stage in stages]
    assert chi2s[0] >= chi2s[1] >= chi2s[2]
    seconds = [float(row[f"linslam {stage} s"]) for stage in stages]
    assert seconds == sorted(seconds)
    # An unknown file has no reference optimum, hence no ratio columns.
    assert "χ²_opt" not in header and not any(c.endswith("/opt") for c in header)
    # Small noise: LM reaches the optimum from either start, far below the seed's χ².
    lm = float(row["GTSAM LM from odometry χ²"])
    assert float(row["GTSAM LM from linslam linear χ²"]) == pytest.approx(lm, rel=1e-6)
    assert lm <= float(row["linslam linear χ²"]) * (1 + 1e-9)
    assert float(row["GTSAM LM from odometry GTSAM err"]) > 0
    assert "linslam compare: " in captured.err  # progress on stderr, not in the table


def test_compare_scores_match_chi2_of_the_methods_own_answers(tmp_path):
    path = tmp_path / "loop.g2o"
    graph = _write_noisy_loop_graph(path)
    result = compare_file(path)
    from sim.harness import baselines

    lago = baselines.gtsam_lago(graph)
    assert result.scores["gtsam-lago"].chi2 == pytest.approx(chi2(graph, lago.poses), rel=1e-9)
    assert not result.failed and result.chi2_optimum is None


def test_compare_refuses_an_unreadable_file_with_one_line(tmp_path, capsys):
    path = tmp_path / "broken.g2o"
    path.write_text("EDGE_SE2 0 1 1.0 0.0\n")
    assert main(["compare", str(path), "--markdown"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("linslam: error: ") and "broken.g2o:1" in err[-1]


def test_compare_on_intel_shows_ratios_to_the_reference_optimum(capsys):
    intel = data_file("intel")
    assert main(["compare", str(intel), "--markdown"]) == 0
    header, rows = _markdown_rows(capsys.readouterr().out)
    row = dict(zip(header, rows[0], strict=True))
    assert float(row["χ²_opt"]) == REFERENCE_CHI2["intel"]
    # GTSAM LM reaches GTSAM's optimum, which scores a hair above g2o's in g2o χ² (it
    # minimises Log residuals): measured ratio 1.000003, bound 1e-5 (~3x).
    ratio = float(row["GTSAM LM from odometry /opt"])
    assert 1.0 < ratio < 1.0 + 1e-5
    assert float(row["linslam gauss-newton /opt"]) < ratio  # g2o's own optimum, reached
    # The same optimum of GTSAM's own error from two starts (odometry, linslam's answer):
    # measured equal in all 7 digits the table shows; bound one unit of the 7th (rel 1e-6).
    from_odometry = float(row["GTSAM LM from odometry GTSAM err"])
    from_linslam = float(row["GTSAM LM from linslam linear GTSAM err"])
    assert from_odometry == pytest.approx(from_linslam, rel=1e-6)


def test_compare_marks_failed_methods_prints_the_table_and_exits_non_zero(tmp_path, capsys):
    path = tmp_path / "two_parts.g2o"
    edge = "1 0 0 100 0 0 100 0 100"
    path.write_text("".join(f"EDGE_SE2 {a} {b} {edge}\n" for a, b in [(0, 1), (1, 2), (3, 4)]))
    assert main(["compare", str(path), "--markdown"]) == 2
    captured = capsys.readouterr()
    header, rows = _markdown_rows(captured.out)
    row = dict(zip(header, rows[0], strict=True))
    assert all(row[f"{title} χ²"] == "failed" for _, title in METHODS)
    assert "not connected" in captured.err
    assert (
        captured.err.strip().splitlines()[-1].startswith("linslam: error: compare: methods failed")
    )
