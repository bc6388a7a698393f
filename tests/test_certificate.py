"""The global-optimality check of the Gauss-Newton stage and its escape (linslam.certificate).

The local minima here are real ones: Levenberg-Marquardt from chained odometry on a street
grid with heading σ 0.3 rad stops 1.1-1.5x above the optimum (what GTSAM LM from odometry
does on such graphs); the optimum is the Gauss-Newton stage's answer from the linear start.
"""

import numpy as np
import pytest
from shared_data import data_file

from linslam import chi2, solve
from linslam.certificate import (
    HeadingQuadratic,
    certificate_margin,
    escape_start,
    is_certified,
    multipliers_of,
    stationary_point,
)
from linslam.formats import read_g2o
from linslam.levenberg_marquardt import levenberg_marquardt
from linslam.solver import tree_poses
from linslam.stress import stress_graph
from linslam.structure import grow_spanning_tree


def test_noise_free_graph_is_certified_at_the_truth():
    sample = stress_graph("heading-noise", 300, seed=0, noise=False)
    q = HeadingQuadratic.of(sample.graph)
    x = stationary_point(q, sample.true_poses)
    # The truth zeroes every residual of the proxy too: already stationary, cost 0.
    truth = np.exp(1j * (sample.true_poses[:, 2] - sample.true_poses[0, 2]))
    assert np.abs(x[:, 0] - truth).max() < 1e-9  # measured 4.4e-15
    multipliers = multipliers_of(q, x)
    assert np.abs(multipliers).max() < 1e-9  # zero residual, multipliers vanish: 9.7e-12
    assert is_certified(q, multipliers, certificate_margin(q, multipliers))
    start, report = escape_start(sample.graph, sample.true_poses)
    assert start is None and report.certified


@pytest.mark.parametrize("seed", [1, 3])
def test_a_local_minimum_fails_the_certificate_and_its_escape_reaches_the_optimum(seed):
    graph = stress_graph("heading-noise", 400, seed, heading_sigma_rad=0.3).graph
    optimum = chi2(graph, solve(graph, refine="gauss-newton", other_starts=False).poses)
    local, report = levenberg_marquardt(graph, tree_poses(grow_spanning_tree(graph)))
    assert report.converged and report.chi2_end > 1.1 * optimum  # measured 1.24x, 1.51x
    start, certificate = escape_start(graph, local)
    assert start is not None and not certificate.certified
    assert certificate.least_eigenvalue < 0
    polished = levenberg_marquardt(graph, start)[1].chi2_end
    assert polished <= optimum * (1 + 1e-9)  # measured equal to 1e-12


def test_the_gauss_newton_stage_reports_its_certificate_and_the_escape_wins_a_local_minimum():
    graph = stress_graph("heading-noise", 400, 1, heading_sigma_rad=0.3).graph
    optimum = chi2(graph, solve(graph, refine="gauss-newton").poses)
    local = levenberg_marquardt(graph, tree_poses(grow_spanning_tree(graph)))[0]
    # `polish` from a local minimum (as if the linear stage had landed there).
    from linslam.solver import polish

    poses, details = polish(graph, local, grow_spanning_tree(graph), other_starts=False)
    assert details["start"] == "escape"
    assert details["certificate"]["certified"] is False
    assert chi2(graph, poses) <= optimum * (1 + 1e-9)


def test_exact_tiny_graphs_are_certified():
    # Two keyframes, and three in a chain: zero residual at the answer, nothing to escape.
    from linslam.graph import PoseGraph

    for i, k in (([0], [1]), ([0, 1], [1, 2])):
        graph = PoseGraph.from_edges(None, i, k, [[1.0, 0.0, 0.1]] * len(i), variance=0.01)
        details = solve(graph, refine="gauss-newton").stages[-1].details
        assert details["certificate"]["certified"] is True


def test_intel_is_certified_at_the_gauss_newton_answer():
    solution = solve(read_g2o(data_file("intel")), refine="gauss-newton")
    details = solution.stages[-1].details
    assert details["certificate"]["certified"] is True
    assert details["start"] == "linear"
