"""`linslam solve`: summary, JSON, and one-line errors that leave no output behind."""

import json

import pytest

from linslam import read_g2o
from linslam.cli import main
from linslam.formats import write_g2o
from linslam.synthetic import synthetic_graph


@pytest.fixture
def graph_file(tmp_path):
    sample = synthetic_graph(80, seed=0, noise=True)
    path = tmp_path / "in.g2o"
    write_g2o(path, sample.graph, sample.true_poses)
    return path


def test_json_has_the_documented_keys(graph_file, tmp_path, capsys):
    out = tmp_path / "out.g2o"
    assert (
        main(["solve", str(graph_file), "-o", str(out), "--refine", "gauss-newton", "--json"]) == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert {"nodes", "edges", "coincident_sets", "chi2", "seconds", "stages"} <= summary.keys()
    assert list(summary["stages"]) == ["seed", "linear", "gauss-newton"]
    assert summary["nodes"] == 80
    assert summary["chi2"] == summary["stages"]["gauss-newton"]["chi2"]
    solved = read_g2o(out)
    assert solved.num_nodes == 80 and solved.initial_poses is not None


def test_summary_lists_every_stage(graph_file, capsys):
    assert main(["solve", str(graph_file), "--refine", "linear"]) == 0
    text = capsys.readouterr().out
    assert "80 keyframes" in text and "seed" in text and "linear" in text


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "no VERTEX_SE2 or EDGE_SE2"),
        ("EDGE_SE2 0 1 1 0 0 1 0 0 1\n", "bad.g2o:1: EDGE_SE2 needs 11 values"),
        ("EDGE_SE2 0 1 nan 0 0 1 0 0 1 0 1\n", "bad.g2o:1: edge pose is not finite"),
        ("EDGE_SE2 0 0 1 0 0 1 0 0 1 0 1\n", "joins a keyframe to itself"),
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 3 1 0 0 1 0 0 1 0 1\n", "refers to keyframe 3"),
        ("EDGE_SE2 0 1 1 0 0 1 0 0 0 0 1\n", "not positive definite"),
        ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 4 5 1 0 0 1 0 0 1 0 1\n", "not connected"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, text, message):
    bad = tmp_path / "bad.g2o"
    bad.write_text(text)
    out = tmp_path / "out.g2o"
    assert main(["solve", str(bad), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("linslam: error:") and message in err
    assert len(err.splitlines()) == 1
    assert not out.exists()


def test_unknown_refine_is_refused(graph_file, capsys):
    assert main(["solve", str(graph_file), "--refine", "newton"]) == 2
    assert "refine must be one of" in capsys.readouterr().err


def test_injected_outliers_are_reported_and_caught(tmp_path, capsys):
    sample = synthetic_graph(300, seed=2, noise=True, max_loops=120)
    path = tmp_path / "in.g2o"
    write_g2o(path, sample.graph, sample.true_poses)
    summaries = {}
    for flags in ([], ["--reject-outliers"]):
        args = ["solve", str(path), "--add-outliers", "12", "--seed", "5", "--json", *flags]
        assert main(args) == 0
        summaries[bool(flags)] = json.loads(capsys.readouterr().out)["outliers"]
    off, on = summaries[False], summaries[True]
    assert off["injected"] == on["injected"] == 12
    assert off["flagged"] == 0
    assert on["true_positives"] >= 11 and on["false_positives"] <= 1
    assert {"chi2_original_edges", "solved_edges"} <= on.keys()
    # Rejection restores the answer; without it the false loops visibly hurt.
    assert on["chi2_original_edges"] < 0.2 * off["chi2_original_edges"]


def test_usage_errors_exit_2_without_a_traceback(graph_file, capsys):
    assert main(["solve", str(graph_file), "--bogus"]) == 2
    assert "No such option" in capsys.readouterr().err


def test_running_out_of_memory_is_one_line_and_writes_nothing(
    graph_file, tmp_path, capsys, monkeypatch
):
    import cvxopt.cholmod

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(cvxopt.cholmod, "numeric", no_memory)
    out = tmp_path / "out.g2o"
    assert main(["solve", str(graph_file), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("linslam: error: out of memory factoring the similarity (seed §2) system")
    assert "\n" not in err and not out.exists()
