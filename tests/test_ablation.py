"""`linslam ablate`: grid, seeds, resume, results, executors (local pool and Ray), CLI."""

from __future__ import annotations

import csv
import functools
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.harness.ablation import (
    SINGLE_THREAD_ENV,
    TIMING_COLUMN_PREFIXES,
    AblationError,
    AblationGrid,
    Cell,
    cell_dir,
    collect_results,
    run_ablation,
    synthetic_cell,
)

WORLDS = Path(__file__).resolve().parents[1] / "worlds"
OFFICE, CAMPUS = str(WORLDS / "office.yaml"), str(WORLDS / "campus.yaml")  # no GPS / GPS


# --- cell functions run by the workers (module level: spawned workers import them) ---------


def probing_cell(cell: Cell, out_dir: Path) -> dict:
    """The synthetic cell, plus the thread settings the worker ran with."""
    metrics = synthetic_cell(cell, out_dir, num_keyframes=60)
    metrics["worker_env"] = {key: os.environ.get(key) for key in SINGLE_THREAD_ENV}
    # Threads of the worker after the cell ran (BLAS would have started its pool by now).
    metrics["worker_threads"] = len(os.listdir("/proc/self/task"))
    (out_dir / "metrics.json").write_text(json.dumps(metrics))
    return metrics


def counting_cell(calls_log: str, fail: frozenset[str], cell: Cell, out_dir: Path) -> dict:
    """The synthetic cell that notes each call in `calls_log`; fails for cells in `fail`."""
    with open(calls_log, "a") as handle:
        handle.write(cell.name + "\n")
    if cell.name in fail:
        raise RuntimeError(f"injected failure in {cell.name}")
    return synthetic_cell(cell, out_dir, num_keyframes=60)


def interrupting_cell(calls_log: str, stop_at: str, cell: Cell, out_dir: Path) -> dict:
    """The counting cell, but Ctrl-C arrives while `stop_at` runs."""
    if cell.name == stop_at:
        raise KeyboardInterrupt
    return counting_cell(calls_log, frozenset(), cell, out_dir)


def calls(log: Path) -> list[str]:
    return log.read_text().split() if log.exists() else []


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as handle:
        return list(csv.DictReader(handle))


# --- grid ---------------------------------------------------------------------------------


def test_grid_expands_worlds_routes_seeds_and_switches_in_order():
    grid = AblationGrid(
        worlds=(CAMPUS,), seeds=2, gps=(True, False), outliers=(True, False), false_loops=(0, 0.1)
    )
    cells = grid.cells()
    assert len(cells) == 2 * 2 * 2 * 2
    assert {c.route for c in cells} == {"long_loop"}  # the world's first route by default
    assert cells[0].name == "campus.long_loop.seed-0.gps-on.outliers-on.false-loops-0"
    assert cells[-1].name == "campus.long_loop.seed-1.gps-off.outliers-off.false-loops-0.1"
    assert len({c.name for c in cells}) == len(cells)
    assert all(Path(c.world).is_absolute() for c in cells)


def test_refine_is_an_axis_and_the_default_stage_keeps_its_folder_names():
    grid = AblationGrid(worlds=(CAMPUS,), seeds=1, refine=("none", "linear", "gauss-newton"))
    cells = grid.cells()
    assert [c.refine for c in cells] == ["none", "linear", "gauss-newton"]
    assert [c.name.rsplit(".", 1)[-1] for c in cells] == [
        "refine-none", "false-loops-0", "refine-gauss-newton",
    ]  # fmt: skip
    assert len({c.seed for c in cells}) == 1  # one simulated run per seed index
    with pytest.raises(AblationError, match="--refine: 'exact' is not one of"):
        AblationGrid(worlds=(CAMPUS,), seeds=1, refine=("linear", "exact"))


def test_a_world_without_gps_sweeps_only_gps_off():
    cells = AblationGrid(worlds=(OFFICE, CAMPUS), seeds=1, gps=(True, False)).cells()
    assert {c.gps for c in cells if c.world_name == "office"} == {False}
    assert {c.gps for c in cells if c.world_name == "campus"} == {True, False}


def test_named_routes_apply_to_every_world_that_has_them():
    cells = AblationGrid(worlds=(OFFICE, CAMPUS), seeds=1, routes=("tour", "long_loop")).cells()
    assert [(c.world_name, c.route) for c in cells] == [
        ("office", "tour"),
        ("campus", "long_loop"),
    ]
    with pytest.raises(AblationError, match="no world defines nowhere"):
        AblationGrid(worlds=(OFFICE,), seeds=1, routes=("loop", "nowhere")).cells()
    with pytest.raises(AblationError, match="defines none of --routes"):
        AblationGrid(worlds=(OFFICE, CAMPUS), seeds=1, routes=("tour",)).cells()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"seeds": 0}, "--seeds must be"),
        ({"false_loops": (0.0, 1.5)}, "not a fraction"),
        ({"false_loops": (0.1, 0.1)}, "listed twice"),
        ({"gps": ()}, "at least one value"),
    ],
)
def test_bad_grid_values_are_refused_with_the_option_named(options, message):
    with pytest.raises(AblationError, match=message):
        AblationGrid(**{"worlds": (OFFICE,), "seeds": 1, **options})


def test_cell_seeds_come_from_one_seed_sequence_and_ignore_the_switches():
    grid = AblationGrid(worlds=(CAMPUS,), seeds=3, gps=(True, False), outliers=(True, False))
    expected = [
        int(child.generate_state(1, np.uint32)[0]) for child in np.random.SeedSequence(0).spawn(3)
    ]
    assert grid.cell_seeds() == expected
    for cell in grid.cells():
        assert cell.seed == expected[cell.seed_index]
    # Widening the sweep keeps the seeds it had; another base seed changes them all.
    assert AblationGrid(worlds=(CAMPUS,), seeds=5).cell_seeds()[:3] == expected
    other = AblationGrid(worlds=(CAMPUS,), seeds=3, base_seed=1).cell_seeds()
    assert not set(other) & set(expected)


# --- sweep, resume, results -----------------------------------------------------------------


def test_a_sweep_resumes_recomputing_only_missing_and_failed_cells(tmp_path):
    grid = AblationGrid(worlds=(CAMPUS,), seeds=2, gps=(False,), outliers=(True, False))
    names = [c.name for c in grid.cells()]
    log, out = tmp_path / "calls.log", tmp_path / "sweep"

    # First run: one cell fails; the others finish and the sweep goes on.
    broken = functools.partial(counting_cell, str(log), frozenset({names[1]}))
    summary = run_ablation(grid, out, jobs=2, cell_function=broken)
    assert sorted(calls(log)) == sorted(names)
    assert summary.computed == 3
    assert summary.failed[0][0] == names[1]
    assert "injected failure" in summary.failed[0][1]
    failed_rows = [r for r in read_csv(out / "results.csv") if r["status"] == "failed"]
    assert len(failed_rows) == 1 and "injected failure" in failed_rows[0]["error"]
    assert "Failed cells" in (out / "results.md").read_text()

    # Second run, one finished cell deleted: only it and the failed cell are run again.
    shutil.rmtree(out / "cells" / names[2])
    log.unlink()
    fixed = functools.partial(counting_cell, str(log), frozenset())
    summary = run_ablation(grid, out, jobs=2, cell_function=fixed)
    assert sorted(calls(log)) == sorted([names[1], names[2]])
    assert (summary.skipped, summary.computed, summary.failed) == (2, 2, ())
    assert not (out / "errors" / f"{names[1]}.json").exists()
    assert {r["status"] for r in read_csv(out / "results.csv")} == {"ok"}

    # Third run: nothing left to do.
    log.unlink()
    summary = run_ablation(grid, out, jobs=2, cell_function=fixed)
    assert calls(log) == [] and summary.skipped == 4
    assert not (out / "cells" / ".staging").exists()


def test_an_interrupted_sweep_keeps_its_finished_cells_and_resumes(tmp_path):
    grid = AblationGrid(worlds=(CAMPUS,), seeds=2, gps=(False,), outliers=(True, False))
    names = [c.name for c in grid.cells()]
    log, out = tmp_path / "calls.log", tmp_path / "sweep"
    stopping = functools.partial(interrupting_cell, str(log), names[2])
    with pytest.raises(KeyboardInterrupt):
        run_ablation(grid, out, jobs=1, cell_function=stopping)
    done = sorted(p.name for p in (out / "cells").iterdir())
    assert done == sorted(names[:2])  # one worker, grid order: the cells before the stop
    rows = read_csv(out / "results.csv")
    missing = {(r["seed_index"], r["outliers"]) for r in rows if r["status"] == "missing"}
    assert missing == {("1", "on"), ("1", "off")}  # the cells not run, named
    assert {r["status"] for r in rows} == {"ok", "missing"}
    results_md = (out / "results.md").read_text()
    assert results_md.startswith("# Ablation results (PARTIAL)")
    assert all(f"- `{name}`" in results_md for name in names[2:])
    assert not any(f"- `{name}`" in results_md for name in names[:2])
    log.unlink()
    summary = run_ablation(
        grid, out, jobs=1, cell_function=functools.partial(counting_cell, str(log), frozenset())
    )
    assert sorted(calls(log)) == sorted(names[2:])
    assert (summary.skipped, summary.computed) == (2, 2)


def test_a_done_cell_computed_with_other_settings_is_refused(tmp_path):
    grid = AblationGrid(worlds=(CAMPUS,), seeds=1, gps=(False,))
    run_ablation(grid, tmp_path, jobs=1, cell_function=probing_cell)
    other = AblationGrid(worlds=(CAMPUS,), seeds=1, gps=(False,), base_seed=7)
    with pytest.raises(AblationError, match=r"computed with other settings .*seed="):
        run_ablation(other, tmp_path, jobs=1, cell_function=probing_cell)


def test_resume_is_keyed_by_the_resolved_configuration_not_the_world_files_text(tmp_path, caplog):
    world = tmp_path / "campus.yaml"
    shutil.copy(CAMPUS, world)
    grid = AblationGrid(worlds=(str(world),), seeds=1, gps=(False,))
    run_ablation(grid, tmp_path / "sweep", jobs=1, cell_function=probing_cell)
    # A comment changes the file, not the world: the cell stays done.
    world.write_text(world.read_text() + "# a comment\n")
    summary = run_ablation(grid, tmp_path / "sweep", jobs=1, cell_function=probing_cell)
    assert (summary.skipped, summary.computed, summary.stale) == (1, 0, ())
    # A changed value is another world: the stale cell is computed again, and said so.
    text = world.read_text()
    assert "sigma_m: 2.0" in text
    world.write_text(text.replace("sigma_m: 2.0", "sigma_m: 2.5", 1))
    summary = run_ablation(grid, tmp_path / "sweep", jobs=1, cell_function=probing_cell)
    assert (summary.skipped, summary.computed) == (0, 1)
    assert summary.stale == summary.computed_names
    assert "another resolved configuration" in caplog.text
    record = json.loads((cell_dir(tmp_path / "sweep", grid.cells()[0]) / "cell.json").read_text())
    assert len(record["configuration_sha256"]) == 64 and record["code_version"]["package"]


def test_results_hold_every_cell_and_method_and_their_mean_and_std(tmp_path):
    grid = AblationGrid(
        worlds=(CAMPUS,), seeds=3, gps=(True, False), outliers=(False,), false_loops=(0.2,)
    )
    summary = run_ablation(grid, tmp_path, jobs=2, cell_function=probing_cell)
    rows = read_csv(summary.results_csv)
    assert len(rows) == 6 * 2  # cells × methods (odometry, linslam)
    cells = grid.cells()
    for cell in cells:
        metrics = json.loads((cell_dir(tmp_path, cell) / "metrics.json").read_text())
        gps = "on" if cell.gps else "off"
        by_method = {
            r["method"]: r for r in rows if r["seed"] == str(cell.seed) and r["gps"] == gps
        }
        assert set(by_method) == {"odometry", "linslam"}
        for method, ate in metrics["ate_m"].items():
            assert float(by_method[method]["ate_m"]) == ate
        assert by_method["linslam"]["loops.injected"] == str(metrics["loops"]["injected"])
        assert by_method["linslam"]["worker_env.OMP_NUM_THREADS"] == "1"
        assert by_method["linslam"]["worker_threads"] == "1"  # 3 in a plain spawned worker
        if cell.gps:
            assert float(by_method["linslam"]["ate_enu_m"]) == metrics["ate_enu_m"]["linslam"]
    # results.md: mean ± sample std over the 3 seeds, per configuration.
    gps_on = [float(r["ate_m"]) for r in rows if r["gps"] == "on" and r["method"] == "linslam"]
    line = next(
        line
        for line in summary.results_md.read_text().splitlines()
        if line.startswith("| long_loop | on | off | 0.2 | linear | 3 |")
    )
    assert f"{np.mean(gps_on):.3f} ± {np.std(gps_on, ddof=1):.3f}" in line
    assert "## campus: ate_enu_m" in summary.results_md.read_text()
    assert summary.results_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(collect_results(tmp_path, cells)) == len(rows)


def _numbers(path: Path) -> list[dict[str, str]]:
    """results.csv without the columns that time the machine (or count a worker's threads:
    Ray's workers run their own)."""
    return [
        {
            k: v
            for k, v in row.items()
            if not k.startswith(TIMING_COLUMN_PREFIXES) and k != "worker_threads"
        }
        for row in read_csv(path)
    ]


def test_ray_tasks_give_the_same_numbers_as_the_local_pool(tmp_path, monkeypatch):
    import ray.cloudpickle as cloudpickle  # the [ray] extra: `make install` installs it

    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # a local Ray, loopback only
    grid = AblationGrid(
        worlds=(CAMPUS,), seeds=2, gps=(True, False), outliers=(True, False), false_loops=(0.2,)
    )
    local = run_ablation(grid, tmp_path / "local", jobs=2, cell_function=probing_cell)
    # Ray workers cannot import this test module by name: ship it by value instead.
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        ray = run_ablation(
            grid, tmp_path / "ray", jobs=2, executor="ray", cell_function=probing_cell
        )
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert ray.failed == () and ray.computed == local.computed == 8
    numbers = _numbers(local.results_csv)
    assert numbers == _numbers(ray.results_csv)
    assert {r["worker_env.OMP_NUM_THREADS"] for r in numbers} == {"1"}
    import ray as ray_module

    assert not ray_module.is_initialized()  # the sweep shut down the Ray it started


# --- CLI ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--seeds", "1", "--gps", "on,maybe"], "--gps: 'maybe' is not on or off"),
        (["--seeds", "1", "--false-loops", "0,lots"], "--false-loops: 'lots' is not a number"),
        (["--seeds", "1", "--false-loops", "1.5"], "--false-loops: 1.5 is not a fraction"),
        (["--seeds", "0"], "'--seeds': Input should be greater than or equal to 1"),
        (["--seeds", "1", "--routes", "loop,,tour"], "--routes: expected a comma-separated"),
        (["--seeds", "1", "--routes", "moon"], "--routes: no world defines moon"),
        (["--seeds", "1", "--jobs", "0"], "'--jobs': Input should be greater than or equal to 1"),
        (["--seeds", "1", "--executor", "slurm"], "--executor must be one of local, ray"),
        (["--seeds", "1", "--refine", "magic"], "--refine must be one of"),
    ],
)
def test_cli_refuses_bad_values_in_one_line(arguments, message, tmp_path, capsys):
    code = main(["ablate", OFFICE, *arguments, "--out", str(tmp_path / "out")])
    error = capsys.readouterr().err.strip()
    assert code == 2
    assert len(error.splitlines()) == 1
    assert message in error
    assert not (tmp_path / "out" / "results.csv").exists()


def test_cli_refuses_a_missing_world_file(tmp_path, capsys):
    code = main(["ablate", str(tmp_path / "nope.yaml"), "--seeds", "1", "--out", str(tmp_path)])
    assert code == 2
    assert "nope.yaml: no such world file" in capsys.readouterr().err


# --- end to end, on the real runner ---------------------------------------------------------


def test_ablate_on_the_office_shows_what_the_outlier_module_is_worth(tmp_path, capsys):
    """Office loop, 1 seed, 20% false closures, outlier module on and off (no baselines)."""
    out = tmp_path / "sweep"
    arguments = ["ablate", OFFICE, "--seeds", "1", "--outliers", "on,off"]
    arguments += ["--false-loops", "0.2", "--no-baselines", "--jobs", "2", "--out", str(out)]
    assert main(arguments) == 0
    rows = read_csv(out / "results.csv")
    ate = {(r["outliers"], r["method"]): float(r["ate_m"]) for r in rows}
    # every run has them
    stages = ("linslam_seed", "linslam_linear", "linslam_gauss_newton", "linslam_auxiliary")
    methods = ("odometry", "linslam", *stages)
    assert set(ate) == {(o, m) for o in ("on", "off") for m in methods}
    assert ate["on", "linslam"] < 0.1  # metres: the false closures were kept out
    assert ate["off", "linslam"] > 10 * ate["on", "linslam"]
    assert {r["loops.false_injected"] for r in rows} != {"0"}
    assert "| loop | off | on | 0.2 | linear | 1 |" in (out / "results.md").read_text()
    grid = AblationGrid(worlds=(OFFICE,), seeds=1, outliers=(True, False), false_loops=(0.2,))
    for cell in grid.cells():
        assert (cell_dir(out, cell) / "linslam.tum").is_file()  # the runner's whole folder
    capsys.readouterr()
    assert main(arguments) == 0  # resumes: nothing to redo
    assert "2 cells: 2 already done, 0 computed" in capsys.readouterr().out
