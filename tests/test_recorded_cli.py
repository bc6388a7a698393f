"""`linslam import` and `linslam frontend` on a CARMEN log: folder written, config merged."""

import json

import numpy as np
import pytest
import yaml
from carmen_synthetic import route, write_corrected_log

from frontends.carmen import read_carmen_log
from frontends.log_folder import read_log_folder
from frontends.sensor_profile import sensor_profile
from sim.cli import main


@pytest.fixture
def carmen_log(tmp_path):
    return write_corrected_log(tmp_path / "room-corrected.log.gz", route(40, laps=0.5))


def test_import_writes_the_log_folder(carmen_log, tmp_path, capsys):
    out = tmp_path / "folder"
    assert main(["import", str(carmen_log.path), "--out", str(out)]) == 0
    log = read_log_folder(out)
    assert log.scans == 40 and log.truth_poses is not None
    assert main(["import", str(carmen_log.path), "--out", str(out)]) != 0
    assert "not empty" in capsys.readouterr().err


def test_frontend_on_a_carmen_log_keeps_the_derived_values_under_a_user_config(
    carmen_log, tmp_path
):
    user = tmp_path / "user.yaml"
    user.write_text(yaml.safe_dump({"keyframes": {"distance_m": 0.7}}))
    out = tmp_path / "out"
    argv = ["frontend", str(carmen_log.path), "--out", str(out), "--config", str(user)]
    assert main([*argv, "--no-progress"]) == 0
    resolved = yaml.safe_load((out / "frontend.yaml").read_text())
    profile = sensor_profile(read_carmen_log(carmen_log.path))
    assert resolved["keyframes"]["distance_m"] == 0.7
    assert resolved["odometry"]["max_range_m"] == pytest.approx(profile.range_p99_m)
    assert resolved["odometry"]["point_to_line"] is True
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scans"] == 40 and np.isfinite(metrics["odometry_drift_pct"])
