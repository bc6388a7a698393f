"""g2o and TUM files: exact round trips, skipped tags, and one clear error per bad line."""

from collections import Counter

import numpy as np
import pytest

from linslam import InputError, chi2, read_g2o, read_tum, solve, write_g2o, write_tum
from linslam.formats import G2oReadReport, format_g2o
from linslam.synthetic import synthetic_graph

EDGE = "EDGE_SE2 0 1 1.0 0.0 0.1 10 0 0 10 0 100"


def write(tmp_path, text: str):
    path = tmp_path / "graph.g2o"
    path.write_text(text)
    return path


def test_g2o_round_trip_is_exact(tmp_path):
    sample = synthetic_graph(60, seed=3, noise=True, parallel_edges=3)
    path = tmp_path / "out.g2o"
    write_g2o(path, sample.graph, sample.true_poses)
    again = read_g2o(path)
    g = sample.graph
    assert np.array_equal(again.node_ids, g.node_ids)
    assert np.array_equal(again.edge_i, g.edge_i) and np.array_equal(again.edge_k, g.edge_k)
    assert np.array_equal(again.T_ik, g.T_ik)
    assert np.array_equal(again.information, g.information)
    assert np.array_equal(again.initial_poses, sample.true_poses)
    assert format_g2o(again, again.initial_poses) == path.read_text()
    assert again.edge_lines.tolist() == list(range(61, 61 + g.num_edges))


def test_full_upper_triangular_information_is_read_symmetric(tmp_path):
    g = read_g2o(write(tmp_path, "EDGE_SE2 0 1 1 0 0 11 12 13 22 23 33\n"))
    assert np.array_equal(g.information[0], [[11, 12, 13], [12, 22, 23], [13, 23, 33]])


def test_a_file_of_edges_only_takes_its_keyframes_from_the_edges(tmp_path):
    g = read_g2o(write(tmp_path, f"{EDGE}\nEDGE_SE2 1 5 1 0 0 10 0 0 10 0 100\n"))
    assert g.node_ids.tolist() == [0, 1, 5]
    assert g.initial_poses is None


def test_unknown_tags_are_skipped_and_counted(tmp_path):
    report = G2oReadReport()
    text = f"VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nPARAMS 4\n{EDGE}\nVERTEX_XY 7 1 2\nPARAMS 5\n"
    g = read_g2o(write(tmp_path, text), report)
    assert g.num_edges == 1
    assert report.skipped_tags == {"PARAMS": 2, "VERTEX_XY": 1}


def reference_read(path):
    """The line-by-line reader alone (the fast path's reference)."""
    from linslam.formats import _parse_by_line

    return _parse_by_line(path.read_bytes(), path, Counter())


def test_the_fast_reader_gives_what_the_line_by_line_reader_gives(tmp_path):
    sample = synthetic_graph(200, seed=5, noise=True, parallel_edges=4)
    path = tmp_path / "g.g2o"
    write_g2o(path, sample.graph, sample.true_poses)
    # Tabs, a carriage return, comments, blank lines and unknown tags, as files have them.
    lines = path.read_text().splitlines()
    lines[3] = lines[3].replace(" ", "\t")
    lines[250] += "  \r"
    text = (
        "# made by a test\n\n" + "\n".join(lines[:100]) + "\nPARAMS 1\n\n" + "\n".join(lines[100:])
    )
    path.write_text(text + "\n")
    from linslam.formats import _parse_fast

    fast, slow = _parse_fast(path.read_bytes(), Counter()), reference_read(path)
    assert fast is not None  # the fast path read it, and read it the same
    for name in ("vertex_ids", "vertex_poses", "edge_i", "edge_k", "edge_values", "edge_lines"):
        assert np.array_equal(getattr(fast, name), getattr(slow, name)), name


def test_the_writer_writes_the_text_a_float_repr_would(tmp_path):
    sample = synthetic_graph(50, seed=1, noise=True)
    poses = sample.true_poses.copy()
    poses[:4, 0] = [-2.2250738585072014e-308, 1e22, -0.0, 5e-324]  # widest and odd floats
    expected = [f"VERTEX_SE2 {n} {x!r} {y!r} {t!r}" for n, (x, y, t) in enumerate(poses.tolist())]
    lines = format_g2o(sample.graph, poses).splitlines()
    assert lines[:50] == expected
    first = (
        sample.graph.T_ik[0].tolist()
        + sample.graph.information[0][[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]].tolist()
    )
    assert lines[50] == "EDGE_SE2 0 1 " + " ".join(repr(v) for v in first)


# --- FIX: honoured as the anchor of the answer's frame, or refused ---------------------------


def test_a_fixed_vertex_is_held_at_its_pose_and_written_back(tmp_path):
    sample = synthetic_graph(120, seed=2, noise=True)
    path = tmp_path / "fixed.g2o"
    write_g2o(path, sample.graph, sample.true_poses)
    path.write_text(path.read_text() + "FIX 37\n")
    graph = read_g2o(path)
    assert graph.fixed_keyframe == 37
    solution = solve(graph, refine="gauss-newton")
    assert solution.frame == "fixed"
    assert np.abs(solution.poses[37] - sample.true_poses[37]).max() < 1e-12
    # The frame is a gauge: the cost is that of the unfixed solve.
    free = solve(sample.graph, refine="gauss-newton")
    assert abs(chi2(graph, solution.poses) - free.chi2) < 1e-9 * free.chi2
    again = tmp_path / "again.g2o"
    write_g2o(again, graph, solution.poses)
    assert "FIX 37" in again.read_text() and read_g2o(again).fixed_keyframe == 37


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("FIX 0 3\n", ":4: FIX holds 2 vertices (0, 3): linslam fixes the frame by one keyframe"),
        ("FIX 1\nFIX 2\n", ":5: FIX holds 2 vertices (1, 2)"),
        ("FIX 9\n", ":4: FIX 9: vertex 9 has no VERTEX_SE2 line"),
        ("FIX\n", ":4: FIX needs the id of a vertex"),
        ("FIX a\n", ":4: fixed vertex id is not an integer id"),
    ],
)
def test_a_fix_that_cannot_be_honoured_is_one_clear_error(tmp_path, extra, message):
    text = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 2 0 0\n" + extra
    text += "EDGE_SE2 0 1 1 0 0 10 0 0 10 0 100\nEDGE_SE2 1 2 1 0 0 10 0 0 10 0 100\n"
    path = write(tmp_path, text)
    with pytest.raises(InputError) as error:
        read_g2o(path)
    assert message in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "no VERTEX_SE2 or EDGE_SE2"),
        ("VERTEX_SE2 0 0 0 0\n", "no EDGE_SE2 constraints"),
        (f"{EDGE}\nEDGE_SE2 1 2 1 0 0 10 0 0 10 0\n", ":2: EDGE_SE2 needs 11 values"),
        (f"{EDGE}\nEDGE_SE2 1 2 1 zero 0 10 0 0 10 0 100\n", ":2: edge pose is not a number"),
        (f"{EDGE}\nEDGE_SE2 1 2 1 nan 0 10 0 0 10 0 100\n", ":2: edge pose is not finite"),
        (f"{EDGE}\nEDGE_SE2 1 2 1 0 0 inf 0 0 10 0 100\n", ":2: information is not finite"),
        (
            f"{EDGE}\nEDGE_SE2 1 1 1 0 0 10 0 0 10 0 100\n",
            ":2: constraint 1 -> 1 joins a keyframe to itself",
        ),
        (
            f"{EDGE}\nEDGE_SE2 1 2 1 0 0 10 0 0 -10 0 100\n",
            ":2: constraint 1 -> 2 has an information matrix that is not positive definite",
        ),
        (
            f"{EDGE}\nEDGE_SE2 1 2 1 0 0 10 20 0 10 0 100\n",
            ":2: constraint 1 -> 2 has an information matrix that is not positive definite",
        ),
        (
            f"VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\n{EDGE}\nEDGE_SE2 1 9 1 0 0 10 0 0 10 0 100\n",
            ":4: constraint 1 -> 9 refers to keyframe 9",
        ),
        (
            "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n",
            ":2: vertex 0 is defined twice (first on line 1)",
        ),
        ("VERTEX_SE2 a 0 0 0\n", ":1: vertex id is not an integer id"),
    ],
)
def test_bad_g2o_input_names_file_line_and_problem(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as error:
        read_g2o(path)
    assert str(path) in str(error.value)
    assert message in str(error.value)


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read the file"):
        read_g2o(tmp_path / "nope.g2o")


def test_failed_write_leaves_no_file(tmp_path):
    sample = synthetic_graph(10, seed=0)
    target = tmp_path / "out.g2o"
    with pytest.raises(ValueError):
        write_g2o(target, sample.graph, np.zeros((3, 3)))  # wrong number of poses
    assert list(tmp_path.iterdir()) == []


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-np.pi, np.pi, 20)])
    t = np.arange(20) * 0.1
    write_tum(tmp_path / "traj.tum", t, poses)
    t2, poses2 = read_tum(tmp_path / "traj.tum")
    assert np.allclose(t2, t) and np.allclose(poses2, poses, atol=1e-8)


def test_ids_too_large_for_a_float_round_trip_exactly(tmp_path):
    big = 2**60 + 1  # not representable as a float64
    text = f"VERTEX_SE2 {big} 0 0 0\nVERTEX_SE2 {big + 2} 1 0 0\n"
    text += f"EDGE_SE2 {big} {big + 2} 1 0 0 10 0 0 10 0 100\n"
    graph = read_g2o(write(tmp_path, text))
    assert graph.node_ids.tolist() == [big, big + 2]
    out = tmp_path / "out.g2o"
    write_g2o(out, graph)
    assert out.read_text().splitlines()[2].startswith(f"EDGE_SE2 {big} {big + 2} 1.0 0.0 0.0 10.0")
