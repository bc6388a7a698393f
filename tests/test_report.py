"""report.md and the console say only true things: GPS wording, column definitions, methods
worse than odometry, a collision; progress in a log is a few plain lines."""

from __future__ import annotations

import io

import pytest

from sim.harness.evaluation import worse_than_odometry
from sim.harness.progress import Progress
from sim.harness.report import COLUMN_DEFINITIONS, render_report
from sim.harness.run_data import ExperimentConfig


def _metrics(**changes):
    rpe = {"translation_m": {"rmse": 0.02}, "rotation_deg": {"rmse": 0.1}}
    metrics = {
        "world": "w",
        "route": "r",
        "seed": 0,
        "simulated_s": 10.0,
        "keyframes": 20,
        "scans": 100,
        "coincident_sets": 1,
        "coincident_keyframes": 3,
        "realtime_factor": 5.0,
        "realtime_factor_cpu": 6.0,
        "ate_m": {"odometry": 0.1, "linslam": 0.05},
        "rpe": {"odometry": rpe, "linslam": rpe},
        "chi2": {"odometry": 10.0, "linslam": 1.0},
        "gps_fixes": {
            "world_has_gps": False,
            "used": False,
            "given_to_backend": 0,
            "keyframes_with_fix": 0,
        },
        "loops": {
            k: 0
            for k in (
                "candidates",
                "accepted",
                "sent",
                "rejected_by_outliers",
                "false_injected",
                "false_accepted",
                "true_rejected",
            )
        },
        "timing_s": {"simulation": 1.0},
        "collision": None,
        "worse_than_odometry": [],
    }
    metrics.update(changes)
    return metrics


def _settings_line(text: str) -> str:
    return next(line for line in text.splitlines() if line.startswith("Settings:"))


def test_gps_wording_is_true_for_each_case():
    config = ExperimentConfig("w.yaml")
    no_receiver = render_report(_metrics(), config, [])
    assert "the world has no receiver" in _settings_line(no_receiver)
    assert "used: False" not in no_receiver
    fixes = {"world_has_gps": True, "used": True, "given_to_backend": 40, "keyframes_with_fix": 38}
    used = render_report(_metrics(gps_fixes=fixes), config, [])
    assert "GPS on (40 fixes given to the back-end, 38 keyframes with a fix)" in used
    off = render_report(
        _metrics(gps_fixes={**fixes, "used": False}), ExperimentConfig(gps=False), []
    )
    assert "GPS off" in _settings_line(off)
    few = {**fixes, "used": False, "keyframes_with_fix": 1}
    assert "not used" in _settings_line(render_report(_metrics(gps_fixes=few), config, []))


def test_every_column_of_the_accuracy_table_is_defined_under_it():
    gps = {
        "ate_enu_m": {"odometry": 30.0, "linslam": 0.4},
        "ate_georeferenced_m": {"odometry": 1.0, "linslam": 0.4},
    }
    for extra in ({}, gps):
        text = render_report(_metrics(**extra), ExperimentConfig("w.yaml"), [])
        header = next(line for line in text.splitlines() if line.startswith("| method |"))
        columns = [c.strip() for c in header.strip("|").split("|")][1:]
        assert ("ATE georef. [m]" in columns) == bool(extra)
        for column in columns:
            assert f"- {column}: {COLUMN_DEFINITIONS[column]}." in text


def test_a_method_worse_than_odometry_is_flagged():
    ate = {"odometry": 0.1, "linslam": 0.5, "gtsam_lm": 0.1 * (1 + 1e-12), "lago": 0.09}
    assert worse_than_odometry(ate) == ["linslam"]  # round-off above is not worse
    text = render_report(
        _metrics(ate_m={"odometry": 0.1, "linslam": 0.5}, worse_than_odometry=["linslam"]),
        ExperimentConfig("w.yaml"),
        [],
    )
    assert "**Worse than odometry** (ATE 0.1 m): linslam (online) 0.5 m (5x)" in text
    assert "| linslam (online) (worse than odometry) |" in text


def test_a_collision_is_said_first():
    collision = {"t_s": 20.9, "pose": [9.68, 4.0, 0.0], "obstacle": "walls[1]"}
    text = render_report(_metrics(collision=collision), ExperimentConfig("w.yaml"), [])
    assert text.splitlines()[2].startswith("**The route stopped early (collision):** at t = 20.9")


@pytest.mark.parametrize("total", [7, 100, 12345])
def test_progress_in_a_log_is_one_plain_line_per_10_percent(total):
    stream = io.StringIO()  # not a terminal
    with Progress(total, "scan", "front-end", stream=stream) as bar:
        for _ in range(total):
            bar.update()
    lines = stream.getvalue().splitlines()
    assert 1 <= len(lines) <= 10
    assert lines[-1].startswith("front-end: 100 %")
    assert all("\r" not in line for line in lines)
    quiet = io.StringIO()
    with Progress(total, "scan", "x", enabled=False, stream=quiet) as bar:
        bar.update_to(total)
    assert quiet.getvalue() == ""
