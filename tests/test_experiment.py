"""End to end: `linslam run` / `run_experiment` on real worlds, headless, fixed seeds.

Simulator, KISS-ICP front-end, §5 outlier gate and the online back-end run in the loop;
ground truth comes from the simulator. Each world is simulated once per module (fixtures)
and the tests read the same run.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from sim_worlds import box_room

from linslam.errors import InputError
from linslam.formats import read_g2o, read_tum
from linslam.solver import solve
from sim.cli import main
from sim.harness.evaluation import compute_metrics
from sim.harness.loop import simulate_and_estimate
from sim.harness.metrics import absolute_trajectory_error
from sim.harness.run_data import METHODS, ExperimentConfig
from sim.harness.run_folder import write_run
from sim.world.config import world_to_yaml

ROOT = Path(__file__).resolve().parents[1]
WORLDS = ROOT / "worlds"
OFFICE = str(WORLDS / "office.yaml")
STAGES = ("linslam_seed", "linslam_linear", "linslam_gauss_newton")


def _run(config: ExperimentConfig):
    return simulate_and_estimate(config, progress=False, threads=1)


@pytest.fixture(scope="module")
def office():
    return _run(ExperimentConfig(OFFICE))


@pytest.fixture(scope="module")
def office_folder(office, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "office-loop-0"
    metrics = write_run(office, out, threads=1)
    return out, metrics


@pytest.fixture(scope="module")
def box_world(tmp_path_factory) -> Path:
    """A 10 x 6 m room with a short route (a few seconds): for the folder mechanics."""
    path = tmp_path_factory.mktemp("worlds") / "box.yaml"
    data = yaml.safe_load(world_to_yaml(box_room()))
    del data["name"]  # named after the file, as world files are
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# --- the office loop ----------------------------------------------------------------------------


def test_office_run_folder_holds_every_output_and_they_read_back(office, office_folder):
    out, metrics = office_folder
    names = {p.name for p in out.iterdir()}
    expected = {"config.yaml", "metrics.json", "report.md", "graph.g2o", "loops.csv"}
    expected |= {"ground_truth.tum"} | {f"{m}.tum" for m in metrics["ate_m"]}
    expected |= {"map.png", "trajectories.png", "loops.png", "errors.png"}
    assert expected <= names
    assert not [p for p in out.parent.iterdir() if ".partial-" in p.name]
    n = metrics["keyframes"]
    for name in ("ground_truth", *metrics["ate_m"]):
        times, poses = read_tum(out / f"{name}.tum")
        assert poses.shape == (n, 3)
        np.testing.assert_allclose(times, office.keyframe_times_s, atol=1e-6)
    graph = read_g2o(out / "graph.g2o")
    assert graph.num_nodes == n
    assert graph.num_edges == (n - 1) + metrics["loops"]["sent"]
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == metrics
    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["experiment"]["route"] == "loop"
    assert config["world"]["name"] == "office"
    # every option that shaped the run, and the code that ran it
    assert config["frontend"]["loop_closure"]["radius_m"] > 0
    assert config["outliers"]["iqr_k"] == 1.5
    backend = config["backend"]
    assert backend["refine"] == "linear" and backend["online"]["lag_tolerance"] == 0.2
    assert backend["answer"] == "the online estimate"
    assert backend["stages"]["gps"] is False  # the office has no GPS
    assert config["code_version"]["package"] and "git" in config["code_version"]
    # loops.csv: every candidate the front-end verified, with its scores and verdicts
    with (out / "loops.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    verified = [r for r in rows if r["source"] == "verified"]
    assert len(verified) == metrics["loops"]["candidates"]
    assert sum(r["verdict"] == "accepted" for r in verified) == metrics["loops"]["accepted"]
    assert {r["verdict"] for r in verified} - {"accepted"}  # refused ones are listed too
    sent = [r for r in rows if r["sent"] == "1"]
    assert len(sent) == metrics["loops"]["sent"]
    assert {r["outlier_verdict"] for r in sent} <= {"admitted", "rejected", "pending"}
    assert all(r["outlier_verdict"] == "" for r in rows if r["sent"] == "0")
    # the verdicts agree with the scores beside them: accepted ones passed the inlier test
    least = config["frontend"]["loop_closure"]["min_inlier_ratio"]
    assert all(float(r["inlier_ratio"]) >= least for r in verified if r["verdict"] == "accepted")
    assert all(float(r["inlier_ratio"]) < least for r in verified if r["verdict"] == "inliers")
    report = (out / "report.md").read_text()
    assert "![map.png](map.png)" in report and "linslam" in report
    for png in ("map.png", "trajectories.png", "loops.png", "errors.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_office_metrics_have_the_issue_keys(office_folder):
    _, m = office_folder
    # the office has no GPS
    without_gps = set(METHODS) - {"gtsam_lm_gps", "isam2_gps", "gtsam_lm_gps_auxiliary"}
    assert set(m["ate_m"]) == without_gps
    assert set(m["rpe"]) == without_gps
    assert m["rpe"]["linslam"]["delta_keyframes"] == 1
    assert {
        "candidates",
        "accepted",
        "rejected_by_outliers",
        "false_injected",
        "false_accepted",
    } <= set(m["loops"])
    modules = ("simulation", "odometry", "loop_closure", "outliers", "backend")
    assert all(m["timing_s"][module] > 0.0 for module in modules)
    # the modules are parts of the loop's wall time; with the simulator and the odometry in
    # a worker process (two cores), those two overlap the rest and are parts of it apart
    t = m["timing_s"]
    if m["overlapped"]:
        assert t["simulation"] + t["odometry"] <= t["in_loop_total"]
        assert t["loop_closure"] + t["outliers"] + t["backend"] <= t["in_loop_total"]
    else:
        assert sum(t[module] for module in modules) <= t["in_loop_total"]
    assert set(m["timing_s"]["baselines"]) == {
        "odometry", "gtsam_lm", "isam2", "lago", "gtsam_lm_auxiliary",
    }  # fmt: skip
    assert m["realtime_factor"] > 1.0
    assert m["gps_fixes"]["world_has_gps"] is False and "ate_enu_m" not in m
    assert m["simulated_s"] == pytest.approx(115.0, abs=5.0)


def test_office_loop_closes_loops_and_merges_in_place_turns(office_folder):
    _, m = office_folder
    assert m["loops"]["accepted"] >= 0.9 * m["loops"]["candidates"]  # measured 285 of 292
    assert m["loops"]["false_accepted"] == 0
    assert m["loops"]["rejected_by_outliers"] <= 0.01 * m["loops"]["sent"]  # measured 0
    # the 360° turn in the room and the 180° turn at the east end (§2.3)
    assert m["coincident_sets"] >= 2


def test_office_linslam_is_as_accurate_as_gtsam_lm_on_the_same_graph(office_folder):
    _, m = office_folder
    ate = m["ate_m"]
    # measured 1.017x (0.0485 / 0.0477 m, main 2026-12-18; 1.0041x with the fitted odometry
    # model, whose isotropic steps the linear stage's scalar weights fit better than the
    # registration's per-axis covariances, issue 13: docs/decisions.md)
    assert ate["linslam"] <= 1.03 * ate["gtsam_lm"]
    # centimetre level on a 95 m loop: measured 0.0485 m (0.0395 with the fitted model: with
    # honest odometry the closures' correlated errors pull harder, docs/decisions.md)
    assert ate["linslam"] < 0.06
    # same graph, near the same optimum: the loop closures' covariances are anisotropic (from
    # their registration's geometry), which the linear stages' scalar weights (§4.3) only
    # approximate; measured 1.0 % above LM's χ² (280.0 / 277.4; 0.3 % with the old isotropic
    # closures)
    assert m["chi2"]["linslam"] <= 1.03 * m["chi2"]["gtsam_lm"]


def test_office_linslam_ate_is_at_most_half_of_odometry(office_folder):
    """Issue 6. The office's 12 m lidar sees only part of the floor, so KISS-ICP's odometry
    drifts (its local map forgets what it left behind) and the loop closures have work to do."""
    _, m = office_folder
    assert m["ate_m"]["odometry"] > 0.03  # it drifts: centimetres, not millimetres
    assert m["ate_m"]["linslam"] <= 0.5 * m["ate_m"]["odometry"]  # measured 0.36x
    # only the seed's own stage may be worse than odometry (its similarity relaxation
    # shortens the chain, README); flagged in the report as such
    assert set(m["worse_than_odometry"]) <= {"linslam_seed"}


def test_every_stage_is_a_method_and_the_report_says_where_one_is_worse_than_odometry(
    office, office_folder
):
    out, m = office_folder
    for stage in STAGES:
        assert m["ate_m"][stage] > 0.0 and stage in m["rpe"] and stage in m["chi2"]
    # the linear stage on the final graph is what the online back-end converged to
    assert abs(m["ate_m"]["linslam_linear"] - m["ate_m"]["linslam"]) < 1e-3
    assert m["chi2"]["linslam_gauss_newton"] <= m["chi2"]["linslam_linear"]
    report = (out / "report.md").read_text()
    worse = m["worse_than_odometry"]
    assert ("Worse than odometry" in report) == bool(worse)
    for method in worse:
        assert f"{m['ate_m'][method]:.3g} m" in report


def test_office_metrics_hold_the_front_ends_nees_and_the_back_ends_latency(office_folder):
    _, m = office_folder
    nees = m["nees"]
    assert nees["constraints"]["odometry"] == m["keyframes"] - 1
    assert (
        0 < nees["constraints"]["loops"] <= m["loops"]["sent"] - m["loops"]["rejected_by_outliers"]
    )
    # honest covariances (issue 13's band [0.5, 2]); measured 0.98 and 1.03
    assert 0.5 <= nees["odometry"] <= 2.0 and 0.5 <= nees["loops"] <= 2.0
    latency = m["backend_latency_ms"]
    assert {"linslam", "isam2", "linslam_over_isam2"} <= set(latency)
    assert latency["linslam"]["total_s"] <= m["timing_s"]["backend"] + 1e-6
    assert latency["linslam"]["median"] <= latency["linslam"]["p99"] <= latency["linslam"]["max"]


def test_office_final_estimate_is_the_online_back_end_and_equals_the_batch_solve(office):
    graph = office.solver_graph
    assert graph.num_nodes == len(office.estimates["linslam"])
    batch = solve(graph, refine="linear").poses
    # the online back-end after the last keyframe (exact once the stream is finished: the
    # joint heading correction recomputed, lagged weights polished) agrees with the batch
    # solution to round-off: measured 2.4e-12 m RMSE (5.5e-13 before the batch's factor
    # orderings changed in issue 15), bound 7e-12 m
    assert absolute_trajectory_error(batch, office.estimates["linslam"], align=False) < 7e-12


# --- false loops and the outlier module ---------------------------------------------------------


@pytest.fixture(scope="module")
def false_loops_gated():
    return compute_metrics(
        _run(ExperimentConfig(OFFICE, false_loops=0.1, outliers=True, baselines=False))
    )


@pytest.fixture(scope="module")
def false_loops_ungated():
    return compute_metrics(
        _run(ExperimentConfig(OFFICE, false_loops=0.1, outliers=False, baselines=False))
    )


def test_false_loops_with_outlier_module_on_stay_within_1_2x_of_the_clean_run(
    office_folder, false_loops_gated
):
    _, clean = office_folder
    m = false_loops_gated
    assert m["loops"]["false_injected"] >= 10  # measured 31
    assert m["loops"]["false_accepted"] <= 1  # measured 0: all 31 rejected
    # measured 0.0387 m against the clean run's 0.0395 (0.98x): false closures kept out
    assert m["ate_m"]["linslam"] <= 1.02 * clean["ate_m"]["linslam"]


def test_false_loops_without_outlier_module_wreck_the_map(office_folder, false_loops_ungated):
    _, clean = office_folder
    m = false_loops_ungated
    assert m["loops"]["false_injected"] >= 3  # measured 7
    assert m["loops"]["rejected_by_outliers"] == 0
    assert m["loops"]["false_accepted"] >= m["loops"]["false_injected"]
    # measured 6.59 m against the clean run's 0.0395 m (167x): metres, visibly wrong
    assert m["ate_m"]["linslam"] > 50.0 * clean["ate_m"]["linslam"]
    assert m["ate_m"]["linslam"] > 2.0
    assert "linslam" in m["worse_than_odometry"]  # and flagged as such


# --- folders: whole or not at all ----------------------------------------------------------------


def test_a_crash_while_writing_leaves_no_folder_and_keeps_the_previous_run(
    office, office_folder, tmp_path, monkeypatch
):
    import sim.harness.plots

    def broken(*_args, **_kwargs):
        raise RuntimeError("disk full (simulated)")

    monkeypatch.setattr(sim.harness.plots, "write_plots", broken)
    fresh = tmp_path / "fresh"
    with pytest.raises(RuntimeError, match="disk full"):
        write_run(office, fresh)
    assert list(tmp_path.iterdir()) == []
    # over a previous run: it survives untouched
    out, metrics = office_folder
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(RuntimeError, match="disk full"):
        write_run(office, out, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == before
    assert json.loads((out / "metrics.json").read_text()) == metrics
    assert not [p for p in out.parent.iterdir() if ".partial-" in p.name]


_CLI = "import sys; from sim.cli import main; sys.exit(main(sys.argv[1:]))"


def _default_sigint() -> None:
    # A shell starts background jobs with SIGINT ignored, and a child inherits that: give
    # the run the Ctrl-C a user's terminal would deliver.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_run(world: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", _CLI, "run", str(world), "--out", str(out), "--no-progress"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        preexec_fn=_default_sigint,
    )


def _kill_while_writing(process: subprocess.Popen, parent: Path, sig: int) -> bool:
    """Send `sig` once the run's temporary folder exists; False if the run ended first."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if any(".partial-" in p.name for p in parent.iterdir()):
            process.send_signal(sig)
            process.wait(timeout=60)
            return True
        time.sleep(0.005)
    process.wait(timeout=60)
    return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_run_terminated_while_writing_leaves_nothing(box_world, tmp_path, sig):
    out = tmp_path / "run"
    # The signal can land after the last rename (the writing takes ~0.1 s): then the run
    # is complete and whole, and it is tried again until one is interrupted mid-write.
    for _ in range(4):
        process = _start_run(box_world, out)
        assert _kill_while_writing(process, tmp_path, sig), "the run ended before writing"
        if process.returncode != 0:
            assert list(tmp_path.iterdir()) == []  # interrupted: nothing, not even a partial
            return
        assert [p.name for p in tmp_path.iterdir()] == ["run"]  # finished first: whole
        assert (out / "metrics.json").is_file()
        shutil.rmtree(out)
    pytest.fail("every run finished writing before the signal landed")


def test_a_run_killed_hard_leaves_only_a_hidden_partial_that_the_next_run_removes(
    box_world, tmp_path
):
    out = tmp_path / "run"
    process = _start_run(box_world, out)
    assert _kill_while_writing(process, tmp_path, signal.SIGKILL)
    assert not out.exists()
    leftovers = list(tmp_path.iterdir())
    assert all(p.name.startswith(".run.partial-") for p in leftovers)
    config = ExperimentConfig(str(box_world), baselines=False)
    write_run(_run(config), out)
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


# --- the command line and bad input --------------------------------------------------------------


def test_linslam_run_writes_a_new_dated_folder_each_time_and_is_deterministic(
    box_world, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    argv = ["run", str(box_world), "--no-progress", "--no-baselines", "--seed", "3"]
    assert main(argv) == 0
    first_dir = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert first_dir.parent == Path("runs") and first_dir.name.startswith("box-short-3-")
    first = json.loads((tmp_path / first_dir / "metrics.json").read_text())
    # no baselines
    assert set(first["ate_m"]) == {"odometry", "linslam", *STAGES, "linslam_auxiliary"}
    # again (`make run` twice): a second folder beside the first, same numbers (timings aside)
    assert main(argv) == 0
    second_dir = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert second_dir != first_dir and (tmp_path / first_dir / "metrics.json").is_file()
    second = json.loads((tmp_path / second_dir / "metrics.json").read_text())
    assert second["ate_m"] == first["ate_m"] and second["rpe"] == first["rpe"]
    assert second["loops"] == first["loops"] and second["keyframes"] == first["keyframes"]
    # into an explicit previous run: refused before any work, replaced with --overwrite
    assert main([*argv, "--out", str(first_dir)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert main([*argv, "--out", str(first_dir), "--overwrite"]) == 0
    third = json.loads((tmp_path / first_dir / "metrics.json").read_text())
    assert third["ate_m"] == first["ate_m"]


def test_bad_input_is_one_line_and_exit_code_2(box_world, tmp_path, capsys):
    assert main(["run", str(tmp_path / "missing.yaml"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("linslam: error:") and "missing.yaml" in err and "\n" not in err
    assert main(["run", str(box_world), "--refine", "bogus", "--no-progress"]) == 2
    assert "refine" in capsys.readouterr().err
    assert main(["run", str(box_world), "--route", "nowhere", "--no-progress"]) == 2
    assert "nowhere" in capsys.readouterr().err
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("do not delete")
    assert main(["run", str(box_world), "--out", str(precious), "--no-progress"]) == 2
    assert "not a previous run" in capsys.readouterr().err
    assert (precious / "thesis.tex").read_text() == "do not delete"


def test_experiment_config_refuses_bad_values():
    with pytest.raises(InputError, match="refine"):
        ExperimentConfig(OFFICE, refine="exact").validate()
    with pytest.raises(InputError, match="fraction"):
        ExperimentConfig(OFFICE, false_loops=1.5).validate()


def test_stale_partial_of_a_dead_process_is_removed_but_a_live_ones_is_kept(box_world, tmp_path):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    stale = tmp_path / f".run.partial-{dead.stdout.strip()}-abc"
    live = tmp_path / f".run.partial-{os.getpid()}-xyz"
    stale.mkdir()
    live.mkdir()
    write_run(_run(ExperimentConfig(str(box_world), baselines=False)), tmp_path / "run")
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["run", live.name])


# --- the parts of the loop -----------------------------------------------------------------------


def test_gated_back_end_rebuilt_without_a_closure_equals_one_that_never_had_it():
    from linslam.graph import EdgeKind
    from linslam.online import GatedBackEnd, OnlineBackEnd
    from linslam.se2 import SE2

    rng = np.random.default_rng(7)
    steps = [SE2.from_xy_theta(0.5, 0.0, 0.3) for _ in range(24)]  # a circle of ~1.7 m radius
    cov = np.diag([1e-4, 1e-4, 1e-5])
    closures = [(0, 20, SE2.from_xy_theta(*rng.normal(0, [0.5, 0.5, 0.1]))) for _ in range(2)]
    gated, fresh = GatedBackEnd("linear", None), OnlineBackEnd()
    for backend in (gated, fresh):
        backend.add_keyframe(SE2.identity(), cov)
        for k, step in enumerate(steps, start=1):
            backend.add_keyframe(step, cov)
            for i, j, T in closures if k == 20 else []:
                if backend is gated or T is closures[1][2]:
                    backend.add_constraint(i, j, T, cov, EdgeKind.LOOP)
    assert not np.allclose(gated.estimate(), fresh.estimate(), atol=1e-6)
    gated.closures[0].in_solver = False  # what a revised verdict (ADMITTED -> REJECTED) does
    gated._rebuild()
    assert gated.rebuilds == 1
    np.testing.assert_allclose(gated.estimate(), fresh.estimate(), atol=1e-9)


def test_gps_fixes_attach_online_as_the_batch_rule_attaches_them():
    from types import SimpleNamespace

    from linslam.gps import attach_fixes_by_time
    from sim.harness.loop import _GpsAttacher

    rng = np.random.default_rng(8)
    keyframe_t = np.cumsum(rng.uniform(0.05, 1.5, 80))  # with pauses longer than max_dt
    fix_t = np.arange(0.5, keyframe_t[-1] + 2.0, 1.0)
    attacher = _GpsAttacher(0.5)
    times: list[float] = []
    fixes = iter(fix_t)
    pending = next(fixes, None)
    for t in keyframe_t:
        while pending is not None and pending <= t:  # fixes arrive in time order
            attacher.pending.append(SimpleNamespace(t_s=float(pending)))
            pending = next(fixes, None)
        times.append(float(t))
        attacher.on_keyframe(times)
    while pending is not None:
        attacher.pending.append(SimpleNamespace(t_s=float(pending)))
        pending = next(fixes, None)
    attacher.on_end(times)
    online = {fix.t_s: k for k, fix in attacher.attached}
    batch = attach_fixes_by_time(fix_t, keyframe_t, 0.5)
    assert len(online) + attacher.dropped == len(fix_t)
    for t, k in zip(fix_t, batch, strict=True):
        assert online.get(float(t), -1) == k
