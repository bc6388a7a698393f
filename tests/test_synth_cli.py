"""`linslam synth`: every world writes a graph and its truth; a bad world is one line."""

import numpy as np
import pytest

from linslam import read_g2o, read_tum
from linslam.cli import main
from linslam.synthetic import world_graph


@pytest.mark.parametrize("world", ["default", "spread", "grid"])
def test_synth_writes_the_world_graph_and_its_truth(tmp_path, capsys, world):
    out = tmp_path / "graph.g2o"
    assert main(["synth", str(out), "--keyframes", "300", "--seed", "4", "--world", world]) == 0
    assert f"{world} world, 300 keyframes" in capsys.readouterr().out
    expected = world_graph(world, 300, seed=4)  # type: ignore[arg-type]
    graph = read_g2o(out)
    assert graph.num_edges == expected.graph.num_edges
    assert np.array_equal(graph.T_ik, expected.graph.T_ik)
    _, truth = read_tum(out.with_suffix(".truth.tum"))
    assert np.allclose(truth, expected.true_poses, atol=1e-8)


def test_an_unknown_world_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "graph.g2o"
    assert main(["synth", str(out), "--world", "moon"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "world must be one of default, spread, grid" in err
    assert not out.exists()
