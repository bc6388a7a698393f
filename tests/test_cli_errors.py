"""Every command, every bad input: one line on stderr, exit code 2 (3: a collision), nothing
half-written; outputs honour the umask; inputs are never modified.

First the cases issue #16 lists, one test each (`CASES` enumerates them), then a
Hypothesis fuzz of every command with malformed, truncated, binary and extreme inputs
(derandomized by tests/conftest.py, a fixed small number of examples per command).
Commands run in this process (`sim.cli.main`), so an escaping exception, the traceback a
user would see, fails the test.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sim_worlds import box_room

from sim.cli import main
from sim.world.config import world_to_yaml

ROOT = Path(__file__).resolve().parents[1]

#: The issue's list of inputs that gave a traceback or a wrong exit code, each with its test.
CASES = {
    "run --seed -1": "test_negative_seeds_are_usage_errors",
    "simulate --seed -1": "test_negative_seeds_are_usage_errors",
    "solve on a binary file": "test_solve_refuses_binary_and_non_utf8_files",
    "solve on a non-UTF-8 file": "test_solve_refuses_binary_and_non_utf8_files",
    "solve -o an existing folder": "test_solve_refuses_an_output_folder_before_solving",
    "frontend --out an existing file": "test_frontend_refuses_an_output_file_before_running",
    "frontend on a corrupt scans.npz": "test_frontend_refuses_a_corrupt_scan_archive",
    "frontend --false-loops 1.5": "test_fractions_outside_0_1_are_usage_errors",
    "run into a wall": "test_a_run_into_a_wall_writes_its_folder_and_exits_3",
    "Ctrl-C": "test_ctrl_c_prints_one_line_and_exits_130",
    "solve -o IN.g2o": "test_solve_onto_its_input_keeps_the_inputs_mode",
}


def test_every_listed_case_has_its_test():
    names = set(globals())
    assert set(CASES.values()) <= names


def cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """Run `linslam argv` here; an exception escaping main (a traceback) fails the test."""
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.out, captured.err


def assert_one_line_error(code: int, err: str, *needles: str, expected: int = 2) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == expected, err
    assert len(lines) == 1, err
    assert "error:" in lines[0]
    for needle in needles:
        assert needle in lines[0]


def files_under(folder: Path) -> dict[str, int]:
    """Every path under `folder` (hidden ones too) -> its permission bits."""
    return {str(p.relative_to(folder)): stat.S_IMODE(p.stat().st_mode) for p in folder.rglob("*")}


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


@pytest.fixture(scope="module")
def box_world(tmp_path_factory) -> Path:
    """The 10 x 6 m box room with its short route, as a world file."""
    path = tmp_path_factory.mktemp("worlds") / "box.yaml"
    data = yaml.safe_load(world_to_yaml(box_room()))
    del data["name"]
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def wall_world(tmp_path_factory) -> Path:
    """The box room with a route that drives through the east wall."""
    route = {
        "start": [2.0, 2.0],
        "segments": [
            {"type": "goto", "to": [5.0, 2.0]},
            {"type": "rotate", "angle_deg": 90},
            {"type": "goto", "to": [5.0, 4.0]},
            {"type": "goto", "to": [14.0, 4.0]},
        ],
    }
    path = tmp_path_factory.mktemp("worlds") / "wall.yaml"
    data = yaml.safe_load(world_to_yaml(box_room(routes={"into_the_wall": route})))
    del data["name"]
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def graph_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("graphs") / "small.g2o"
    assert main(["synth", str(out), "--keyframes", "40", "--seed", "1"]) == 0
    return out


@pytest.fixture(scope="module")
def box_log(box_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("logs") / "box-log"
    assert main(["simulate", str(box_world), "--out", str(out), "--no-progress"]) == 0
    return out


# --- the listed cases ---------------------------------------------------------------------


@pytest.mark.parametrize("command", ["run", "simulate"])
def test_negative_seeds_are_usage_errors(command, box_world, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = cli([command, box_world, "--seed", "-1", "--no-progress"], capsys)
    assert_one_line_error(code, err, "--seed", f"linslam {command}: error")
    assert list(tmp_path.iterdir()) == []


def test_solve_refuses_binary_and_non_utf8_files(tmp_path, capsys):
    binary = tmp_path / "binary.g2o"
    binary.write_bytes(bytes(range(256)) * 4)
    latin1 = tmp_path / "latin1.g2o"
    latin1.write_bytes("# Café graph\nVERTEX_SE2 0 0 0 0\n".encode("latin-1"))
    for path in (binary, latin1):
        code, _, err = cli(["solve", path, "-o", tmp_path / "out.g2o"], capsys)
        assert_one_line_error(code, err, str(path), "not UTF-8")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["binary.g2o", "latin1.g2o"]


def test_solve_refuses_an_output_folder_before_solving(graph_file, tmp_path, capsys, monkeypatch):
    import linslam.solver

    def not_now(*_args, **_kwargs):
        raise AssertionError("solved before the output was checked")

    monkeypatch.setattr(linslam.solver, "solve", not_now)
    folder = tmp_path / "existing"
    folder.mkdir()
    code, _, err = cli(["solve", graph_file, "-o", folder], capsys)
    assert_one_line_error(code, err, "is a folder")
    code, _, err = cli(["solve", graph_file, "-o", graph_file / "x.g2o"], capsys)
    assert_one_line_error(code, err, "not a folder")
    assert list(folder.iterdir()) == []


def test_frontend_refuses_an_output_file_before_running(box_log, tmp_path, capsys, monkeypatch):
    import frontends.offline

    def not_now(*_args, **_kwargs):
        raise AssertionError("the front-end ran before the output was checked")

    monkeypatch.setattr(frontends.offline, "process_log", not_now)
    target = tmp_path / "a_file"
    target.write_text("mine")
    code, _, err = cli(["frontend", box_log, "--out", target, "--no-progress"], capsys)
    assert_one_line_error(code, err, "not a folder")
    assert target.read_text() == "mine"


def test_frontend_refuses_a_corrupt_scan_archive(box_log, tmp_path, capsys):
    broken = tmp_path / "broken-log"
    broken.mkdir()
    data = (box_log / "scans.npz").read_bytes()
    for name, content in (("truncated", data[: len(data) // 2]), ("garbage", b"PK\x03\x04" * 9)):
        (broken / "scans.npz").write_bytes(content)
        out = tmp_path / f"out-{name}"
        code, _, err = cli(["frontend", broken, "--out", out, "--no-progress"], capsys)
        assert_one_line_error(code, err, "scans.npz")
        assert not out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["frontend", "LOG", "--false-loops", "1.5"],
        ["frontend", "LOG", "--false-loops", "nan"],
        ["run", "WORLD", "--false-loops", "-0.1"],
        ["ablate", "WORLD", "--seeds", "1", "--false-loops", "0,1.5"],
    ],
)
def test_fractions_outside_0_1_are_usage_errors(argv, box_log, box_world, tmp_path, capsys):
    argv = [box_log if a == "LOG" else box_world if a == "WORLD" else a for a in argv]
    code, _, err = cli([*argv, "--out", tmp_path / "out"], capsys)
    assert_one_line_error(code, err, "--false-loops")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_run_into_a_wall_writes_its_folder_and_exits_3(wall_world, tmp_path, capsys, umask_022):
    out = tmp_path / "run"
    code, stdout, err = cli(
        ["run", wall_world, "--out", out, "--no-progress", "--no-baselines"], capsys
    )
    assert code == 3, err
    assert stdout.strip() == str(out)
    assert "stopped early" in err and "walls[1]" in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["collision"]["obstacle"] == "walls[1]"
    x, y, _ = metrics["collision"]["pose"]
    assert 9.0 < x < 10.0 and y == pytest.approx(4.0, abs=0.05)  # stopped before x = 10 m
    assert metrics["simulated_s"] == pytest.approx(metrics["collision"]["t_s"], abs=0.2)
    report = (out / "report.md").read_text()
    assert "The route stopped early (collision)" in report and "walls[1]" in report
    expected = {"config.yaml", "metrics.json", "report.md", "graph.g2o", "loops.csv"}
    assert expected <= {p.name for p in out.iterdir()}
    assert set(files_under(out).values()) == {0o644}
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    assert [p.name for p in tmp_path.iterdir()] == ["run"]
    # `simulate` the same: its log written whole, the collision in summary.json, exit 3
    log = tmp_path / "log"
    code, stdout, err = cli(["simulate", wall_world, "--out", log, "--no-progress"], capsys)
    assert code == 3, err
    assert "STOPPED" in stdout
    summary = json.loads((log / "summary.json").read_text())
    assert summary["collision"]["obstacle"] == "walls[1]"


def test_ctrl_c_prints_one_line_and_exits_130(graph_file, capsys, monkeypatch):
    import linslam
    import linslam.formats

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    # the package's lazy name first: it resolves to linslam.formats' function, which must
    # still be the real one when monkeypatch records what to put back
    monkeypatch.setattr(linslam, "read_g2o", interrupted, raising=False)
    monkeypatch.setattr(linslam.formats, "read_g2o", interrupted)
    code, _, err = cli(["solve", graph_file], capsys)
    assert code == 130
    assert err.strip() == "linslam: interrupted"


def test_solve_onto_its_input_keeps_the_inputs_mode(graph_file, tmp_path, capsys, umask_022):
    graph = tmp_path / "in.g2o"
    graph.write_bytes(graph_file.read_bytes())
    graph.chmod(0o640)
    code, _, err = cli(["solve", graph, "-o", graph], capsys)
    assert code == 0, err
    assert stat.S_IMODE(graph.stat().st_mode) == 0o640


def test_version_and_usage_errors(capsys):
    code, out, _ = cli(["--version"], capsys)
    assert code == 0 and out.startswith("linslam ")
    code, _, err = cli(["solve", "--bogus"], capsys)
    assert_one_line_error(code, err, "No such option: --bogus", "linslam solve --help")


# --- modes: every file the tools write is 0644 under umask 022 ----------------------------


def test_every_file_written_is_0644_under_umask_022(
    box_world, box_log, graph_file, tmp_path, capsys, umask_022
):
    assert cli(["solve", graph_file, "-o", tmp_path / "solved.g2o"], capsys)[0] == 0
    assert cli(["synth", tmp_path / "synth.g2o", "--keyframes", "20"], capsys)[0] == 0
    assert cli(["simulate", box_world, "--out", tmp_path / "log", "--no-progress"], capsys)[0] == 0
    fe = ["frontend", box_log, "--out", tmp_path / "fe", "--no-progress"]
    assert cli(fe, capsys)[0] == 0
    ablate = ["ablate", box_world, "--seeds", "1", "--jobs", "1", "--no-baselines"]
    assert cli([*ablate, "--out", tmp_path / "sweep", "--no-progress"], capsys)[0] == 0
    modes = files_under(tmp_path)
    files = {name: mode for name, mode in modes.items() if (tmp_path / name).is_file()}
    folders = {name: mode for name, mode in modes.items() if (tmp_path / name).is_dir()}
    assert {name for name in files if name.startswith("sweep/cells/")}  # the cell's folder
    assert set(files.values()) == {0o644}, modes
    assert set(folders.values()) == {0o755}, folders


# --- one rule for output folders ----------------------------------------------------------


def test_output_folders_dated_by_default_replaced_only_with_overwrite(
    box_world, tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    simulate = ["simulate", box_world, "--no-progress"]
    assert cli(simulate, capsys)[0] == 0
    assert cli(simulate, capsys)[0] == 0  # again: a second folder, the first kept
    logs = sorted((tmp_path / "runs").iterdir())
    assert len(logs) == 2 and all(p.name.startswith("box-short-0-log-") for p in logs)
    code, _, err = cli([*simulate, "--out", logs[0]], capsys)
    assert_one_line_error(code, err, "pass --overwrite")
    assert cli([*simulate, "--out", logs[0], "--overwrite"], capsys)[0] == 0
    foreign = tmp_path / "thesis"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("do not delete")
    code, _, err = cli([*simulate, "--out", foreign, "--overwrite"], capsys)
    assert_one_line_error(code, err, "never replaced")
    assert (foreign / "thesis.tex").read_text() == "do not delete"


# --- the fuzz -----------------------------------------------------------------------------

#: Examples per command: a fixed, small number in CI (derandomized, so always the same
#: ones); `LINSLAM_FUZZ_SCALE=20` multiplies them for a deeper search by hand.
SCALE = int(os.environ.get("LINSLAM_FUZZ_SCALE", "1"))


def fuzz(examples: int):
    return settings(
        max_examples=examples * SCALE,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )


_NUMBERS = st.sampled_from(
    ["nan", "inf", "-inf", "-1", "0", "1e308", "-1e-300", "1e999", "0x10", "", " ", "1,2"]
)
_TEXT = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
    max_size=12,
)
_VALUES = st.one_of(_NUMBERS, _TEXT, st.integers(-(10**12), 10**12).map(str))


def _mutated(text: str, data: st.DataObject) -> bytes:
    """`text` truncated, with a token replaced, with a line duplicated, or as random bytes."""
    kind = data.draw(st.sampled_from(["truncate", "token", "duplicate", "bytes", "binary"]))
    if kind == "truncate":
        return text.encode()[: data.draw(st.integers(0, len(text)))]
    if kind == "bytes":
        return data.draw(st.binary(max_size=200))
    if kind == "binary":
        return text.encode()[:100] + data.draw(st.binary(min_size=1, max_size=50))
    lines = text.splitlines()
    n = data.draw(st.integers(0, len(lines) - 1))
    if kind == "duplicate":
        lines.insert(n, lines[n])
    else:
        tokens = lines[n].split(" ")
        t = data.draw(st.integers(0, len(tokens) - 1))
        tokens[t] = data.draw(_VALUES)
        lines[n] = " ".join(tokens)
    return ("\n".join(lines) + "\n").encode(errors="surrogateescape")


def _assert_clean_outcome(code: int, err: str, folder: Path, before: set[str], out: Path) -> None:
    """Exit 0 or 3 (the input happened to be valid), or 2 with one line and nothing new."""
    assert code in (0, 2, 3), err
    if code == 2:
        assert_one_line_error(code, err)
        assert {str(p.relative_to(folder)) for p in folder.rglob("*")} == before
        assert not out.exists()


_SOLVE_OPTIONS = [
    ["--eps", "V"],
    ["--refine", "V"],
    ["--seed", "V"],
    ["--add-outliers", "V"],
    ["--online"],
    ["--reject-outliers"],
    ["--json"],
]


@fuzz(40)
@given(data=st.data())
def test_fuzz_solve_and_compare(data, graph_file, capsys):
    text = graph_file.read_text()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path = folder / "in.g2o"
        path.write_bytes(_mutated(text, data))
        before = {"in.g2o"}
        out = folder / "out.g2o"
        options = data.draw(st.lists(st.sampled_from(_SOLVE_OPTIONS), max_size=3))
        argv = ["solve", path, "-o", out]
        for option in options:
            argv += [data.draw(_VALUES) if a == "V" else a for a in option]
        code, _, err = cli(argv, capsys)
        _assert_clean_outcome(code, err, folder, before, out)
        if data.draw(st.booleans()):
            code, _, err = cli(["compare", path, "--markdown"], capsys)
            assert code in (0, 2), err
            if code == 2:
                assert err.strip().splitlines()[-1].startswith("linslam: error:")


@fuzz(20)
@given(
    keyframes=st.one_of(st.integers(-10, 200), st.just(10**12)).map(str) | _VALUES,
    world=st.sampled_from(["default", "spread", "grid"]) | _TEXT,
    seed=st.integers(-5, 2**64).map(str) | _VALUES,
)
def test_fuzz_synth(keyframes, world, seed, capsys):
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.g2o"
        argv = ["synth", out, "--keyframes", keyframes, "--world", world, "--seed", seed]
        code, _, err = cli(argv, capsys)
        _assert_clean_outcome(code, err, Path(tmp), set(), out)


@fuzz(15)
@given(data=st.data())
def test_fuzz_run_and_simulate(data, box_world, capsys):
    command = data.draw(st.sampled_from(["run", "simulate"]))
    content = _mutated(box_world.read_text(), data)
    names = ["--seed", "--route"] + (["--false-loops", "--refine"] if command == "run" else [])
    options: list[str] = []
    for option in data.draw(st.lists(st.sampled_from(names), max_size=2)):
        options += [option, data.draw(_VALUES)]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "world.yaml").write_bytes(content)
        out = folder / "out"
        argv = [command, folder / "world.yaml", "--out", out, "--no-progress", *options]
        if command == "run":
            argv.append("--no-baselines")
        code, _, err = cli(argv, capsys)
        _assert_clean_outcome(code, err, folder, {"world.yaml"}, out)


@pytest.fixture(scope="module")
def short_log(box_log, tmp_path_factory) -> Path:
    """The box log cut to its first 40 scans (4 s): a valid log the front-end runs fast."""
    out = tmp_path_factory.mktemp("logs") / "short-log"
    out.mkdir()
    for path in box_log.iterdir():
        (out / path.name).write_bytes(path.read_bytes())
    with np.load(box_log / "scans.npz") as npz:
        arrays = {name: npz[name] for name in npz.files}
    arrays["t_s"], arrays["ranges_m"] = arrays["t_s"][:40], arrays["ranges_m"][:40]
    np.savez(out / "scans.npz", **arrays)
    return out


@fuzz(15)
@given(data=st.data())
def test_fuzz_frontend_logs(data, short_log, capsys):
    box_log = short_log
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log"
        log.mkdir()
        for path in box_log.iterdir():
            (log / path.name).write_bytes(path.read_bytes())
        target = data.draw(st.sampled_from(["scans.npz", "ground_truth.tum", "wheel_odometry.tum"]))
        if target == "scans.npz":
            with np.load(box_log / "scans.npz") as npz:
                arrays = {name: npz[name] for name in npz.files}
            kind = data.draw(st.sampled_from(["bytes", "drop", "shape", "nan", "empty"]))
            if kind == "bytes":
                raw = (box_log / "scans.npz").read_bytes()
                cut = data.draw(st.integers(0, len(raw)))
                (log / target).write_bytes(raw[:cut] + data.draw(st.binary(max_size=20)))
            else:
                if kind == "drop":
                    del arrays[data.draw(st.sampled_from(sorted(arrays)))]
                elif kind == "shape":
                    arrays["ranges_m"] = arrays["ranges_m"][:, :-1]
                elif kind == "nan":
                    arrays["ranges_m"] = np.full_like(arrays["ranges_m"], np.nan)
                else:
                    arrays["t_s"] = arrays["t_s"][:0]
                    arrays["ranges_m"] = arrays["ranges_m"][:0]
                np.savez(log / target, **arrays)
        else:
            (log / target).write_bytes(_mutated((box_log / target).read_text(), data))
        before = {str(p.relative_to(Path(tmp))) for p in Path(tmp).rglob("*")}
        out = Path(tmp) / "out"
        options: list[str] = []
        if data.draw(st.booleans()):
            options = [data.draw(st.sampled_from(["--false-loops", "--seed"])), data.draw(_VALUES)]
        argv = ["frontend", log, "--out", out, "--no-progress", *options]
        code, _, err = cli(argv, capsys)
        _assert_clean_outcome(code, err, Path(tmp), before, out)


@fuzz(15)
@given(
    gps=_VALUES | st.sampled_from(["on,off", "on", "off,off"]),
    false_loops=_VALUES | st.sampled_from(["0,0.1", "2", "0.1,"]),
    routes=_VALUES | st.sampled_from(["short", "short,nowhere"]),
    seeds=st.integers(-3, 0).map(str) | _NUMBERS,
)
def test_fuzz_ablate_options(gps, false_loops, routes, seeds, box_world, capsys):
    # --seeds stays below 1 or malformed, so no example starts a real sweep.
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sweep"
        argv = ["ablate", box_world, "--seeds", seeds, "--gps", gps, "--out", out]
        argv += ["--false-loops", false_loops, "--routes", routes, "--no-progress"]
        code, _, err = cli(argv, capsys)
        _assert_clean_outcome(code, err, Path(tmp), set(), out)
        assert code == 2
