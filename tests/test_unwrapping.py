"""Unwrapping integers and the joint heading correction of the linear stage."""

import numpy as np
import pytest

from linslam import chi2, solve
from linslam.refine import express_in_frame_of, joint_heading_correction
from linslam.se2 import wrap_angle
from linslam.stress import break_chain, stress_graph
from linslam.synthetic import synthetic_graph
from linslam.unwrapping import HeadingLaplacian, rotation_synchronisation, turns_from


def heading_error(theta, truth):
    d = wrap_angle(theta - truth)
    return np.abs(wrap_angle(d - d[0])).max()


@pytest.mark.parametrize("family", ["relabelled", "broken-chain"])
def test_rotation_synchronisation_is_exact_without_noise_and_needs_no_chain(family):
    sample = stress_graph(family, 400, seed=1, breaks=3, noise=False)
    theta = rotation_synchronisation(sample.graph)
    assert heading_error(theta, sample.true_poses[:, 2]) < 1e-10


def test_the_heading_least_squares_is_the_dense_solution_for_any_anchor():
    graph = synthetic_graph(80, seed=2, noise=True, parallel_edges=4).graph
    rng = np.random.default_rng(0)
    turns = rng.integers(-1, 2, graph.num_edges).astype(float)
    w = 1.0 / graph.covariance()[:, 2, 2]
    B = np.zeros((graph.num_edges, graph.num_nodes))
    B[np.arange(graph.num_edges), graph.edge_k] = 1.0
    B[np.arange(graph.num_edges), graph.edge_i] = -1.0
    target = graph.T_ik[:, 2] + 2 * np.pi * turns
    for anchor in (0, 37):
        system = HeadingLaplacian(graph, anchor)
        theta = system.solve(turns, 0.3)
        free = np.arange(graph.num_nodes) != anchor
        A = B[:, free] * np.sqrt(w)[:, None]
        b = (target - B[:, anchor] * 0.3) * np.sqrt(w)
        expected = np.linalg.lstsq(A, b, rcond=None)[0]
        np.testing.assert_allclose(theta[free], expected, atol=1e-9)
        assert theta[anchor] == 0.3
        r = B @ theta - target
        assert system.objective(theta, turns) == pytest.approx(np.sum(w * r * r), rel=1e-12)


def test_correlated_information_breaks_the_seeds_integers_and_the_linear_stage_notices():
    # The seed's map is poor under strongly correlated information (and its headings with
    # it); its integers give a heading objective far above the synchronisation's
    # (measured: 76189 against 198, 385x).
    sample = stress_graph("correlated", 500, seed=0)
    solution = solve(sample.graph, refine="linear")
    details = solution.stages[1].details
    objective = details["heading_objective"]
    assert objective["seed"] > 100 * objective["rotation-synchronisation"]
    assert details["unwrapping"] == "rotation-synchronisation"


def test_the_joint_correction_is_exact_on_exact_headings_and_measurements():
    sample = synthetic_graph(150, seed=3)
    truth = express_in_frame_of(sample.true_poses, 0)
    corrected = joint_heading_correction(sample.graph, truth[:, 2])
    assert np.abs(wrap_angle(corrected - truth[:, 2])).max() < 1e-10


def test_the_joint_correction_recovers_what_heading_noise_hides():
    # Heading σ 0.2 rad on a street grid: heading-only least squares, then positions,
    # score 5.5x the optimum here; the correction brings the linear stage to 1.13x.
    sample = stress_graph("heading-noise", 800, seed=0, heading_sigma_rad=0.2)
    graph = sample.graph
    linear = solve(graph, refine="linear")
    decoupled = solve(graph, refine="linear", joint_headings=False)
    optimum = solve(graph, refine="gauss-newton").chi2
    assert linear.chi2 < 1.3 * optimum  # measured 1.127
    assert decoupled.chi2 > 2.0 * optimum  # measured 5.49


def test_broken_chains_leave_the_integers_right():
    sample = stress_graph("broken-chain", 600, seed=4, breaks=5)
    graph = sample.graph
    assert graph.num_edges == break_chain(graph, 0, np.random.default_rng(0)).num_edges
    system = HeadingLaplacian(graph)
    truth = express_in_frame_of(sample.true_poses, 0)
    expected = system.solve(turns_from(graph, truth[:, 2]))
    seed = solve(graph, refine="none").poses
    for guess in (seed[:, 2], rotation_synchronisation(graph)):
        theta = system.solve(turns_from(graph, guess))
        assert np.abs(wrap_angle(theta - expected)).max() < 1e-9  # integers equal up to 2π
    assert chi2(graph, solve(graph).poses) < 1.01 * solve(graph, refine="gauss-newton").chi2


def test_one_keyframe_order_serves_every_system_of_the_linear_stage():
    # The heading, synchronisation, position and pose systems share the keyframes' graph:
    # factored on its one AMD order (expanded per block) they give what each system's own
    # ordering gives, to round-off (measured: 5.4e-14 rad, 6.8e-14 m over a 23 m extent;
    # 0 for the 1x1-block systems).
    from linslam.pose_system import PosePattern, PositionPattern, expand_order, keyframe_order
    from linslam.refine import linear_positions

    graph = synthetic_graph(300, seed=4, noise=True).graph
    order = keyframe_order(graph, 0)
    assert sorted(order) == list(range(graph.num_nodes - 1))
    assert list(expand_order(order[:2], 3)) == [3 * order[0] + j for j in range(3)] + [
        3 * order[1] + j for j in range(3)
    ]
    theta = solve(graph, refine="none").poses[:, 2]
    shared = PosePattern(graph, 0)
    assert shared.keyframe_order is not None
    own = PosePattern(graph, 0)
    own._ordering = None  # CHOLMOD's own AMD on the 3N pattern
    a = joint_heading_correction(graph, theta, 0, shared)
    b = joint_heading_correction(graph, theta, 0, own)
    assert np.abs(a - b).max() < 2e-13
    p = linear_positions(graph, a, pattern=PositionPattern(graph, 0, order))
    q = linear_positions(graph, a, pattern=PositionPattern(graph, 0))
    assert np.abs(p - q).max() < 2e-13
    turns = turns_from(graph, theta)
    h1 = HeadingLaplacian(graph, 0, order).solve(turns)
    h2 = HeadingLaplacian(graph, 0).solve(turns)
    assert np.abs(h1 - h2).max() < 1e-13
    s1, s2 = rotation_synchronisation(graph, 0, order), rotation_synchronisation(graph, 0)
    assert np.abs(np.angle(np.exp(1j * (s1 - s2)))).max() < 1e-13
