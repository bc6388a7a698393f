"""Recorded logs: byte-identical for a seed, readable back, written whole or not at all."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
from sim_worlds import box_room

from sim.cli import main
from sim.errors import SimError
from sim.world.config import world_to_yaml
from sim.world.recording import load_log, record

GPS_ON = {"enabled": True, "rate_hz": 1, "sigma_m": 2.0}
DATA_FILES = ["scans.npz", "gps.csv", "wheel_odometry.tum", "ground_truth.tum", "config.yaml"]


def _hashes(log_dir) -> dict[str, str]:
    return {name: hashlib.sha256((log_dir / name).read_bytes()).hexdigest() for name in DATA_FILES}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """The box room's short route recorded with seeds 0, 0 and 1."""
    world = box_room(gps=GPS_ON, lidar={"dropout_probability": 0.05})
    root = tmp_path_factory.mktemp("logs")
    dirs = [root / name for name in ("seed0", "seed0_again", "seed1")]
    for out, seed in zip(dirs, (0, 0, 1), strict=True):
        record(world, None, seed, out)
    return world, dirs


def test_the_same_seed_gives_byte_identical_logs_and_another_seed_differs(logs):
    _, (first, again, other) = logs
    assert _hashes(first) == _hashes(again)
    differ = {name for name in DATA_FILES if _hashes(first)[name] != _hashes(other)[name]}
    assert differ == {"scans.npz", "gps.csv", "wheel_odometry.tum", "config.yaml"}
    # the ground truth does not depend on the seed; the config differs only in its seed line
    configs = [(d / "config.yaml").read_text().splitlines() for d in (first, other)]
    assert "seed=1" in configs[1][0] and configs[0][1:] == configs[1][1:]
    summaries = [json.loads((d / "summary.json").read_text()) for d in (first, again)]
    for summary in summaries:
        summary.pop("wall_seconds"), summary.pop("realtime_factor")
    assert summaries[0] == summaries[1]


def test_a_log_reads_back_as_the_arrays_that_were_written(logs):
    world, (first, *_) = logs
    log = load_log(first)
    scans = log.ranges_m.shape[0]
    assert log.ranges_m.dtype == np.float32 and log.ranges_m.shape == (scans, 720)
    assert np.isinf(log.ranges_m).mean() == pytest.approx(0.05, abs=0.01)  # dropouts kept as inf
    assert np.array_equal(log.angles_rad, world.lidar.angles_rad())
    assert (log.min_range_m, log.max_range_m) == (0.1, 30.0)
    assert np.allclose(np.diff(log.scan_t_s), 0.1)
    assert log.gps.shape == (log.summary["gps_fixes"], 5) and np.all(log.gps[:, 4] == 2.0)
    assert log.ground_truth_poses.shape == (log.summary["ground_truth_poses"], 3)
    assert np.allclose(log.ground_truth_poses[0], [2.0, 2.0, 0.0])
    assert np.allclose(log.odometry_poses[0], log.ground_truth_poses[0])
    assert log.world == world
    summary = log.summary
    assert summary["scans"] == scans and summary["sim_seconds"] > 10
    assert summary["realtime_factor"] == pytest.approx(
        summary["sim_seconds"] / summary["wall_seconds"], rel=0.05
    )
    assert (first / "gps.csv").read_text().startswith("t,lat,lon,alt,sigma\n")
    assert len((first / "ground_truth.tum").read_text().splitlines()[0].split()) == 8


def test_an_interrupted_run_leaves_nothing_behind(tmp_path):
    def interrupt(t_s: float, duration_s: float) -> None:
        if t_s > 3.0:
            raise KeyboardInterrupt

    out = tmp_path / "log"
    with pytest.raises(KeyboardInterrupt):
        record(box_room(), None, 0, out, progress=interrupt)
    assert list(tmp_path.iterdir()) == []


def test_an_existing_log_is_kept_unless_overwrite_is_asked(tmp_path):
    out = tmp_path / "log"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(SimError, match="exists and is not empty"):
        record(box_room(), None, 0, out)
    assert (out / "notes.txt").exists()
    record(box_room(), None, 0, out, overwrite=True)
    assert not (out / "notes.txt").exists() and (out / "summary.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log"]
    (tmp_path / "file").write_text("")
    with pytest.raises(SimError, match="is not a folder"):
        record(box_room(), None, 0, tmp_path / "file")


def test_linslam_simulate_writes_a_log_and_prints_one_summary_line(tmp_path, capsys):
    world_file = tmp_path / "room.yaml"
    world_file.write_text(world_to_yaml(box_room(gps=GPS_ON)))
    out = tmp_path / "run"
    assert (
        main(["simulate", str(world_file), "--route", "short", "--seed", "3", "--out", str(out)])
        == 0
    )
    lines = capsys.readouterr().out.strip().splitlines()
    assert (
        len(lines) == 1
        and lines[0].startswith("box_room/short seed 3: ")
        and "x real time" in lines[0]
    )
    assert json.loads((out / "summary.json").read_text())["seed"] == 3
    assert main(["simulate", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "x")]) == 2
    assert "cannot read the world file" in capsys.readouterr().err
    assert main(["simulate", str(world_file), "--route", "nope", "--out", str(tmp_path / "y")]) == 2
    assert not (tmp_path / "y").exists()


def _record_in_worker(args) -> dict[str, str]:
    world, seed, out = args
    record(world, None, seed, out)
    return _hashes(out)


def test_worker_processes_record_the_same_logs_as_this_process(logs, tmp_path):
    world, (first, _, other) = logs
    context = multiprocessing.get_context("fork")
    jobs = [(world, 0, tmp_path / "w0"), (world, 1, tmp_path / "w1")]
    with ProcessPoolExecutor(max_workers=2, mp_context=context) as pool:
        hashes = list(pool.map(_record_in_worker, jobs))
    assert hashes == [_hashes(first), _hashes(other)]
