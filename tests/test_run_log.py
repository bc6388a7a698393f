"""`linslam run --log`: a recorded log through the same pipeline and run folder as a
simulated run, on synthetic CARMEN logs (a corrected one with its reference, a raw one
without) and on a simulation's own log folder (the simulated run again)."""

import json

import numpy as np
import pytest
import yaml
from carmen_synthetic import route, write_corrected_log
from sim_worlds import box_room

from linslam.formats import read_tum
from sim.cli import main
from sim.harness.run_data import METHODS
from sim.world.config import world_to_yaml

#: every method of a run without GPS (a log has none)
LOG_METHODS = set(METHODS) - {"gtsam_lm_gps", "isam2_gps", "gtsam_lm_gps_auxiliary"}


@pytest.fixture(scope="module")
def corrected_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run-log")
    log = write_corrected_log(folder / "room-corrected.log", route(100, laps=1.5))
    out = folder / "run"
    assert main(["run", "--log", str(log.path), "--out", str(out), "--no-progress"]) == 0
    return log, out


def test_a_corrected_log_gives_the_whole_run_folder(corrected_run):
    log, out = corrected_run
    files = {p.name for p in out.iterdir()}
    expected = {"config.yaml", "metrics.json", "report.md", "graph.g2o", "loops.csv"}
    expected |= {"ground_truth.tum"} | {f"{m}.tum" for m in LOG_METHODS}
    expected |= {"map.png", "trajectories.png", "loops.png", "errors.png"}
    assert expected <= files
    m = json.loads((out / "metrics.json").read_text())
    assert m["reference"] is True and m["log"] == str(log.path)
    assert set(m["ate_m"]) == LOG_METHODS and set(m["rpe"]) == LOG_METHODS
    # measured: 0.0205 m for every method (closures exact, odometry already within 2 cm)
    assert m["ate_m"]["linslam"] < 0.06
    assert m["ate_m"]["linslam"] <= 1.05 * m["ate_m"]["gtsam_lm"]
    loops = m["loops"]
    # measured: 50 sent, all admitted, none false; 25 of 27 revisits closed
    assert loops["sent"] >= 25 and loops["false_accepted"] == 0
    assert loops["false_thresholds"] == {"translation_m": 0.5, "rotation_deg": 5.0}
    assert loops["recall"] >= 0.6
    # measured: median per-scan heading error 0.0013° (noise-free ranges)
    assert m["odometry_steps"]["heading_median_deg"] < 0.01
    assert m["scans"] == 100 and m["scans_per_s"] > 0
    # the reference at the keyframes' scans, as read from the log
    _, truth = read_tum(out / "ground_truth.tum")
    assert np.abs(truth[0] - log.reference[0]).max() < 1e-5
    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["world"] is None and config["log"]["sensor"]["beams"] == 180
    # the front-end's settings derived from the log (max range: 99th percentile of returns)
    assert config["frontend"]["odometry"]["max_range_m"] == pytest.approx(
        config["log"]["sensor"]["range_p99_m"]
    )
    report = (out / "report.md").read_text()
    assert "room-corrected" in report and "Recall" in report and "![map.png]" in report


def test_a_log_without_a_reference_gets_everything_but_the_errors(tmp_path):
    log = write_corrected_log(tmp_path / "room-raw.log", route(60), resets=False)
    out = tmp_path / "run"
    args = ["run", "--log", str(log.path), "--out", str(out), "--no-progress", "--no-baselines"]
    assert main(args) == 0
    files = {p.name for p in out.iterdir()}
    assert {"map.png", "trajectories.png", "loops.png", "linslam.tum", "odometry.tum"} <= files
    assert "ground_truth.tum" not in files and "errors.png" not in files
    m = json.loads((out / "metrics.json").read_text())
    assert m["reference"] is False and "ate_m" not in m and "rpe" not in m
    assert m["loops"]["false_accepted"] is None and "recall" not in m["loops"]
    assert "No reference trajectory" in (out / "report.md").read_text()


def test_bad_log_runs_are_one_line_and_exit_code_2(tmp_path, capsys):
    assert main(["run", "--log", str(tmp_path / "missing.log"), "--no-progress"]) == 2
    assert "no such log" in capsys.readouterr().err
    world = tmp_path / "w.yaml"
    world.write_text("{}")
    assert main(["run", str(world), "--log", str(tmp_path), "--no-progress"]) == 2
    assert "not both" in capsys.readouterr().err
    bad = tmp_path / "frontend.yaml"  # a world's run takes a front-end YAML too: checked first
    bad.write_text("uncertainty: {long_run: maybe}\n")
    assert main(["run", "--config", str(bad), "--no-progress"]) == 2
    assert "uncertainty.long_run" in capsys.readouterr().err
    assert not any(tmp_path.glob("runs*"))


def test_a_simulation_replayed_from_its_log_folder_gives_the_simulated_run(tmp_path):
    """`linslam simulate` then `run --log` on its folder: the same scans, wheel odometry and
    front-end settings through the same loop, so the same keyframes, closures and answer."""
    data = yaml.safe_load(world_to_yaml(box_room()))
    del data["name"]  # named after the file, as world files are
    world = tmp_path / "box.yaml"
    world.write_text(yaml.safe_dump(data, sort_keys=False))
    quiet = ["--no-progress", "--no-baselines"]
    assert main(["simulate", str(world), "--out", str(tmp_path / "log"), "--no-progress"]) == 0
    assert main(["run", str(world), "--out", str(tmp_path / "sim"), *quiet]) == 0
    assert (
        main(["run", "--log", str(tmp_path / "log"), "--out", str(tmp_path / "rec"), *quiet]) == 0
    )
    simulated, replayed = (
        json.loads((tmp_path / r / "metrics.json").read_text()) for r in ("sim", "rec")
    )
    assert (
        replayed["keyframes"] == simulated["keyframes"] and replayed["scans"] == simulated["scans"]
    )
    assert replayed["loops"]["sent"] == simulated["loops"]["sent"] > 0
    # measured: equal to 6e-9 m (the log folder stores the scans and poses rounded)
    for method, ate in simulated["ate_m"].items():
        assert replayed["ate_m"][method] == pytest.approx(ate, abs=2e-8)
    # a simulation's log folder carries exact ground truth: the simulation's labels
    assert replayed["loops"]["false_thresholds"] == {"translation_m": 0.3, "rotation_deg": 2.0}
