"""The core installs and runs without the extras; a missing extra is one line; `--help` is light.

The extras are blocked in a fresh interpreter by a meta-path hook (as if they were not
installed), and the core CLI and the core test modules are run and imported there.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from linslam.cli import missing_extra_message

ROOT = Path(__file__).resolve().parents[1]

#: What `pip install linslam` (no extras) must do without: the extras' packages, and our
#: own harness and front-end packages (the core never imports them).
EXTRAS_AND_HARNESS = (
    "pybullet", "kiss_icp", "matplotlib", "gtsam", "yaml", "tqdm", "ray", "evo", "sim",
    "frontends",
)  # fmt: skip

#: The test modules of the core: they must import with the core dependencies alone.
CORE_TEST_MODULES = (
    "test_distributed", "test_formats", "test_gps", "test_growing", "test_online",
    "test_outliers", "test_real_data", "test_se2", "test_solve_cli",
    "test_solver",
)  # fmt: skip

_BLOCKER = """
import importlib.abc, sys
BLOCKED = set({blocked!r})
class _Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
        return None
sys.meta_path.insert(0, _Blocked())
"""


def _run_blocked(blocked: tuple[str, ...], code: str, cwd: Path) -> subprocess.CompletedProcess:
    script = _BLOCKER.format(blocked=tuple(blocked)) + code
    return subprocess.run(
        [sys.executable, "-c", script], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def test_core_dependencies_leave_out_the_extras():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = " ".join(project["dependencies"]).lower()
    for heavy in ("pybullet", "kiss-icp", "matplotlib", "gtsam", "pyyaml", "tqdm"):
        assert heavy not in core, heavy
    assert {"sim", "baselines"} <= set(project["optional-dependencies"])


def test_core_cli_and_core_tests_run_without_the_extras(tmp_path):
    code = f"""
import json, sys
from linslam.cli import main
graph = {str(tmp_path / "synth.g2o")!r}
assert main(["synth", graph, "--keyframes", "60", "--seed", "3"]) == 0
for extra in ([], ["--online"], ["--add-outliers", "4", "--reject-outliers"]):
    assert main(["solve", graph, "--json", *extra]) == 0, extra
sys.path.insert(0, {str(ROOT / "tests")!r})
import importlib
for name in {CORE_TEST_MODULES!r}:
    importlib.import_module(name)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in {EXTRAS_AND_HARNESS!r})
print(json.dumps(loaded))
"""
    result = _run_blocked(EXTRAS_AND_HARNESS, code, tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert json.loads(lines[-1]) == []
    summaries = [json.loads(line) for line in lines if line.startswith("{")]
    assert len(summaries) == 3 and all(s["nodes"] == 60 for s in summaries)
    assert "outliers" in summaries[2]


@pytest.mark.parametrize(
    ("blocked", "argv", "extra"),
    [
        (("pybullet", "kiss_icp"), ["run", "--no-progress", "--out", "out"], "sim"),
        (("gtsam",), ["compare", "GRAPH"], "baselines"),
    ],
)
def test_a_missing_extra_is_one_line_naming_it(tmp_path, blocked, argv, extra):
    graph = tmp_path / "in.g2o"
    graph.write_text("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 2 1 0 0 1 0 0 1 0 1\n")
    argv = [str(graph) if a == "GRAPH" else a for a in argv]
    code = f"import sys; from sim.cli import main; sys.exit(main({argv!r}))"
    result = _run_blocked(blocked, code, ROOT)
    assert result.returncode == 2, result.stderr
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("linslam: error:") and f"pip install 'linslam[{extra}]'" in err
    assert not (tmp_path / "out").exists()


def test_missing_extra_message_names_only_known_modules():
    error = ModuleNotFoundError(name="kiss_icp.pipeline")
    known = missing_extra_message(error, {"kiss_icp": "sim"})
    assert known is not None and "linslam[sim]" in known and "'kiss_icp'" in known
    assert missing_extra_message(ModuleNotFoundError(name="numpy"), {"kiss_icp": "sim"}) is None


def test_help_loads_neither_numpy_nor_the_extras():
    # `--help` is meant to appear at once (benchmarks/cli_startup.py times it): it must not
    # pay for numpy, scipy, pydantic or anything of an extra.
    code = (
        "import json, sys\n"
        "from sim.cli import main\n"
        "assert main(['--help']) == 0\n"
        "heavy = ('numpy', 'scipy', 'pydantic', 'cvxopt', *" + repr(EXTRAS_AND_HARNESS[:-2]) + ")\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in heavy)))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert "solve" in result.stdout and "run" in result.stdout
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []


def test_every_public_name_of_the_package_resolves():
    import linslam

    assert set(linslam.__all__) == set(linslam._EXPORTS)
    for name in linslam.__all__:
        assert getattr(linslam, name) is not None, name
