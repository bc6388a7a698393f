"""g2o and TUM files: exact round trips, skipped tags, and one clear error per bad line."""

import numpy as np
import pytest

from linslam import InputError, read_g2o, read_tum, write_g2o, write_tum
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


def test_full_upper_triangular_information_is_read_symmetric(tmp_path):
    g = read_g2o(write(tmp_path, "EDGE_SE2 0 1 1 0 0 11 12 13 22 23 33\n"))
    assert np.array_equal(g.information[0], [[11, 12, 13], [12, 22, 23], [13, 23, 33]])


def test_a_file_of_edges_only_takes_its_keyframes_from_the_edges(tmp_path):
    g = read_g2o(write(tmp_path, f"{EDGE}\nEDGE_SE2 1 5 1 0 0 10 0 0 10 0 100\n"))
    assert g.node_ids.tolist() == [0, 1, 5]
    assert g.initial_poses is None


def test_unknown_tags_are_skipped_and_counted(tmp_path):
    report = G2oReadReport()
    text = f"VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nFIX 0\n{EDGE}\nVERTEX_XY 7 1 2\nFIX 1\n"
    g = read_g2o(write(tmp_path, text), report)
    assert g.num_edges == 1
    assert report.skipped_tags == {"FIX": 2, "VERTEX_XY": 1}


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
