"""Levenberg-Marquardt: exact Jacobians and normal equations, and honest stop reasons."""

import numpy as np
import pytest
import scipy.sparse as sp

import linslam.levenberg_marquardt as lm
from linslam import PoseGraph, chi2
from linslam.cost import edge_errors
from linslam.levenberg_marquardt import levenberg_marquardt, linearise, pose_jacobians
from linslam.pose_system import PosePattern
from linslam.synthetic import synthetic_graph


@pytest.fixture(scope="module")
def correlated_graph():
    """A noisy graph with full (correlated, x-θ coupled) information and parallel edges."""
    sample = synthetic_graph(60, seed=3, noise=True, parallel_edges=5)
    g = sample.graph
    A = np.random.default_rng(0).normal(size=(g.num_edges, 3, 3))
    info = g.information + 3.0 * A @ A.transpose(0, 2, 1)
    graph = PoseGraph.from_edges(g.node_ids, g.edge_i, g.edge_k, g.T_ik, information=info)
    poses = sample.true_poses + np.random.default_rng(1).normal(size=(60, 3)) * 0.1
    return graph, poses


def test_jacobians_match_finite_differences(correlated_graph):
    graph, poses = correlated_graph
    e, J_i, J_k = pose_jacobians(graph, poses)
    h = 1e-7
    for node, coordinate in ((5, 0), (5, 2), (20, 1), (41, 2)):
        moved = poses.copy()
        moved[node, coordinate] += h
        numeric = (edge_errors(graph, moved) - e) / h
        analytic = np.zeros_like(e)
        analytic[graph.edge_i == node] += J_i[graph.edge_i == node][:, :, coordinate]
        analytic[graph.edge_k == node] += J_k[graph.edge_k == node][:, :, coordinate]
        assert np.abs(numeric - analytic).max() < 1e-5  # measured 3.7e-7 (step 1e-7)


@pytest.mark.parametrize("anchor", [0, 17, None])
def test_the_closed_form_normal_equations_are_the_dense_ones(correlated_graph, anchor):
    graph, poses = correlated_graph
    pattern = PosePattern(graph, anchor)
    e, phi, a = linearise(graph, poses)
    values, g = pattern.assemble(phi, a, graph.information, e)
    rows, cols = pattern.blocks.rows, pattern.blocks.cols
    assert np.all(np.diff(cols.astype(np.int64) * pattern.num_free + rows) > 0)  # unique, CCS
    H = sp.coo_matrix((values, (rows, cols)), shape=(pattern.num_free,) * 2).toarray()
    H = H + np.tril(H, -1).T
    _, J_i, J_k = pose_jacobians(graph, poses)
    J = np.zeros((3 * graph.num_edges, 3 * graph.num_nodes))
    for m, (i, k) in enumerate(zip(graph.edge_i, graph.edge_k, strict=True)):
        J[3 * m : 3 * m + 3, 3 * i : 3 * i + 3] += J_i[m]
        J[3 * m : 3 * m + 3, 3 * k : 3 * k + 3] += J_k[m]
    W = sp.block_diag(list(graph.information)).toarray()
    free = pattern.free
    dense = (J.T @ W @ J)[np.ix_(free, free)]
    scale = np.abs(dense).max()
    assert np.abs(H - dense).max() < 1e-12 * scale  # measured 6e-11 on a scale of 1e5
    assert np.abs(g - (J.T @ W @ e.ravel())[free]).max() < 1e-12 * scale
    np.testing.assert_array_equal(pattern.hessian_diagonal(values), np.diag(H))


def test_a_noisy_graph_converges_and_says_so():
    graph = synthetic_graph(200, seed=4, noise=True, max_loops=60).graph
    start = synthetic_graph(200, seed=4).true_poses
    poses, report = levenberg_marquardt(graph, start)
    assert report.converged and report.stop_reason == "converged"
    assert report.chi2_end == pytest.approx(chi2(graph, poses))
    assert report.chi2_end < report.chi2_start and 1 <= report.iterations <= 20


def test_an_exact_graph_stops_at_round_off_as_converged():
    sample = synthetic_graph(100, seed=5)
    _, report = levenberg_marquardt(sample.graph, sample.true_poses)
    assert report.converged and report.iterations <= 1


def test_running_out_of_iterations_is_not_convergence():
    sample = synthetic_graph(200, seed=6, noise=True, max_loops=80)
    start = sample.true_poses + np.random.default_rng(2).normal(size=(200, 3)) * 0.3
    _, report = levenberg_marquardt(sample.graph, start, max_iterations=1)
    assert report.stop_reason == "max-iterations" and not report.converged


def test_damping_that_runs_out_is_reported_not_converged(monkeypatch):
    sample = synthetic_graph(80, seed=7, noise=True)
    start = sample.true_poses + np.random.default_rng(3).normal(size=(80, 3)) * 0.2
    first = chi2(sample.graph, start)
    calls = []

    def every_step_raises_it(graph, poses):  # the first call scores the start itself
        calls.append(1)
        return first if len(calls) == 1 else first + 1.0

    monkeypatch.setattr(lm, "chi2", every_step_raises_it)
    poses, report = levenberg_marquardt(sample.graph, start)
    assert report.stop_reason == "damping-exhausted" and not report.converged
    assert report.rejected_steps == report.iterations >= 10  # λ grows by 2, 4, 8, ...
    assert np.array_equal(poses, start)


def test_variable_projection_crosses_the_valley_that_levenberg_marquardt_creeps_along():
    # Heading σ 0.3 rad: from the linear answer, Levenberg-Marquardt alone needed 739
    # iterations on manhattan redrawn (a long curved valley); with the positions projected
    # out, a few passes lower χ² by ≥ 1e-3 each and never raise it. The start is the
    # decoupled linear stage (one heading solve, one position solve): the default linear
    # stage already takes up to three such passes itself on graphs this noisy.
    from linslam.refine import variable_projection
    from linslam.solver import solve as solve_graph
    from linslam.stress import stress_graph

    sample = stress_graph("heading-noise", 800, seed=1, heading_sigma_rad=0.3)
    linear = solve_graph(sample.graph, refine="linear", joint_headings=False)
    poses, passes = variable_projection(sample.graph, linear.poses)
    assert passes >= 2  # measured 6
    assert chi2(sample.graph, poses) < 0.3 * linear.chi2  # measured 0.095
    once, one = variable_projection(sample.graph, linear.poses, max_passes=1)
    assert one == 1 and chi2(sample.graph, poses) <= chi2(sample.graph, once)
