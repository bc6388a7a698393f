"""`linslam frontend LOGDIR --out DIR` on a log written by `linslam simulate`."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from linslam.formats import read_g2o, read_tum
from linslam.graph import EdgeKind
from sim.cli import main

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("logs") / "warehouse_short"
    assert (
        main(["simulate", str(WORLDS / "warehouse.yaml"), "--route", "short", "--out", str(out)])
        == 0
    )
    return out


@pytest.fixture(scope="module")
def outputs(log_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fe") / "run"
    code = main(
        ["frontend", str(log_dir), "--out", str(out), "--no-progress", "--false-loops", "0.2"]
    )
    assert code == 0
    return out


def test_frontend_command_writes_graph_trajectory_loops_and_metrics(outputs):
    names = {p.name for p in outputs.iterdir()}
    assert names == {
        "graph.g2o",
        "odometry.tum",
        "keyframes.tum",
        "loops.csv",
        "metrics.json",
        "frontend.yaml",
    }
    metrics = json.loads((outputs / "metrics.json").read_text())
    for key in (
        "odometry_drift_pct",
        "odometry_heading_drift_deg_per_100m",
        "keyframes",
        "scans_per_second",
    ):
        assert metrics[key] is not None
    for key in ("candidates", "accepted", "true_accepted", "false_accepted", "true_revisits"):
        assert key in metrics["loops"]
    assert metrics["loops"]["accepted"] > 0


def test_frontend_graph_is_a_solvable_g2o_with_odometry_and_loop_edges(outputs):
    graph = read_g2o(outputs / "graph.g2o")
    metrics = json.loads((outputs / "metrics.json").read_text())
    assert graph.num_nodes == metrics["keyframes"]
    assert (graph.kind == EdgeKind.ODOMETRY).sum() == graph.num_nodes - 1
    loops = graph.kind == EdgeKind.LOOP
    assert loops.sum() == metrics["loops"]["accepted"] + metrics["loops"]["injected"] - sum(
        1 for row in _loop_rows(outputs) if row["source"] == "injected_corrupt"
    )
    _, poses = read_tum(outputs / "keyframes.tum")
    np.testing.assert_allclose(poses[:, :2], graph.initial_poses[:, :2], atol=1e-6)
    odometry_t, _ = read_tum(outputs / "odometry.tum")
    assert len(odometry_t) == metrics["scans"] and np.all(np.diff(odometry_t) > 0)


def _loop_rows(outputs: Path) -> list[dict[str, str]]:
    with (outputs / "loops.csv").open() as handle:
        return list(csv.DictReader(handle))


def test_loops_csv_scores_every_candidate_and_labels_injected_closures_false(outputs):
    rows = _loop_rows(outputs)
    verified = [r for r in rows if r["source"] == "verified"]
    injected = [r for r in rows if r["source"].startswith("injected")]
    assert verified and injected
    for row in verified:
        assert row["verdict"] in {"accepted", "inliers", "rmse", "prior", "degenerate", "ambiguous"}
        assert 0.0 <= float(row["inlier_ratio"]) <= 1.0
        assert row["true"] in {"0", "1"}
    assert all(row["true"] == "0" for row in injected)
    assert all(row["true"] == "1" for row in verified if row["verdict"] == "accepted")


def test_frontend_refuses_a_folder_that_is_not_a_log_with_one_line(tmp_path, capsys):
    code = main(["frontend", str(tmp_path), "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"linslam: error: {tmp_path}: no scans.npz: is this a folder written by `linslam simulate`?"
    ]
    assert not (tmp_path / "out").exists()


def test_frontend_refuses_to_overwrite_a_previous_output_without_overwrite(
    log_dir, outputs, capsys, monkeypatch
):
    import frontends.offline

    def not_now(*_args, **_kwargs):
        raise AssertionError("the front-end ran before the output folder was checked")

    monkeypatch.setattr(frontends.offline, "process_log", not_now)
    before = (outputs / "metrics.json").read_text()
    code = main(["frontend", str(log_dir), "--out", str(outputs), "--no-progress"])
    assert code == 2
    assert "holds a previous front-end output; pass --overwrite" in capsys.readouterr().err
    assert (outputs / "metrics.json").read_text() == before


def test_frontend_config_errors_name_the_key(log_dir, tmp_path, capsys):
    config = tmp_path / "fe.yaml"
    config.write_text("loop_closure:\n  radius: 3\n")
    code = main(["frontend", str(log_dir), "--out", str(tmp_path / "o"), "--config", str(config)])
    assert code == 2
    assert "loop_closure.radius" in capsys.readouterr().err
