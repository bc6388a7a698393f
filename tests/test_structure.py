"""Coincident sets by significance (§2.3): the full 2x2 block, the motion cap, the verdicts."""

import math

import numpy as np
import pytest

from linslam import PoseGraph, solve
from linslam.refine import express_in_frame_of
from linslam.stress import correlated_information, stress_graph
from linslam.structure import (
    COINCIDENCE_CHI2,
    RunningMotionCap,
    coincident_steps,
    grow_spanning_tree,
    merge_coincident,
    motion_cap,
    step_is_coincident,
    step_mahalanobis2,
    step_mahalanobis2_scalar,
    tree_poses,
)


def chain(steps, information) -> PoseGraph:
    n = len(steps) + 1
    ids = np.arange(n)
    return PoseGraph.from_edges(ids, ids[:-1], ids[1:], steps, information=information)


def covariance(sigma_a, sigma_b, angle):
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    cov = np.eye(3) * 1e-4
    cov[:2, :2] = R @ np.diag([sigma_a**2, sigma_b**2]) @ R.T
    return cov


def test_the_threshold_is_the_99_percent_point_of_chi2_with_two_dof():
    # P(χ²(2) > x) = exp(-x/2).
    assert math.exp(-COINCIDENCE_CHI2 / 2) == pytest.approx(0.01)


def test_mahalanobis_distance_uses_the_full_block_in_the_measurements_frame():
    rng = np.random.default_rng(0)
    T = rng.normal(size=(20, 3))
    A = rng.normal(size=(20, 3, 3))
    cov = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    c, s = np.cos(T[:, 2]), np.sin(T[:, 2])
    # g2o's error R_mᵀ(...) rotates the translation by -θ_m before its covariance applies.
    u = np.column_stack([c * T[:, 0] + s * T[:, 1], -s * T[:, 0] + c * T[:, 1]])
    expected = np.einsum("mi,mij,mj->m", u, np.linalg.inv(cov[:, :2, :2]), u)
    np.testing.assert_allclose(step_mahalanobis2(T, cov), expected, rtol=1e-12)
    scalar = [step_mahalanobis2_scalar(T[m], cov[m]) for m in range(20)]
    np.testing.assert_allclose(scalar, expected, rtol=1e-12)


def test_a_short_step_along_the_strong_axis_of_correlated_information_is_motion():
    # σ 0.15 m along the weak axis, correlation 0.95 at 45°: the old "3σ of the largest
    # axis" (0.45 m) merged every 8 cm step; along the strong axis (σ ≈ 0.024 m) 8 cm is
    # 3.3σ, d² ≈ 11 > 9.21: significant, a keyframe of its own.
    info = correlated_information(1, np.random.default_rng(0))[0]
    strong = np.array([1.0, -1.0]) / math.sqrt(2.0)
    steps = np.array([[*(0.08 * strong), 0.0], [1.0, 0.0, 0.0]])
    graph = chain(steps, np.stack([info, info]))
    verdict = coincident_steps(graph, grow_spanning_tree(graph))
    assert verdict.mahalanobis2[1] == pytest.approx(11.2, rel=0.05)
    assert not verdict.joined[1]


def test_a_long_step_that_is_not_significant_is_still_motion():
    # Information 1e4:1 with the weak axis along the motion: a 1 m step is 0.5σ there
    # (d² = 0.25), but it is the typical step: the motion cap (half of it) keeps it apart.
    info = np.linalg.inv(covariance(2.0, 0.02, 0.0))
    steps = np.array([[1.0, 0.0, 0.1]] * 5 + [[0.0, 0.0, 1.0]] * 3 + [[1.0, 0.0, 0.0]] * 2)
    steps[:, 1] = 0.2  # significant across the strong axis: d² = 100 on the motion steps
    steps[5:8, 1] = 0.0
    graph = chain(steps, np.broadcast_to(info, (len(steps), 3, 3)).copy())
    verdict = coincident_steps(graph, grow_spanning_tree(graph))
    assert verdict.cap_m == pytest.approx(0.5 * math.hypot(1.0, 0.2))
    # The three spins in place join keyframe 5's set; every moving keyframe is its own.
    np.testing.assert_array_equal(np.flatnonzero(verdict.joined), [6, 7, 8])
    weak_only = steps.copy()
    # Now no step is significant (the turns too would show across the strong axis, since
    # g2o's error is in the measurement's frame): the cap is half the median step.
    weak_only[:, 1] = 0.0
    weak_only[:5, 2] = 0.0
    graph = chain(weak_only, np.broadcast_to(info, (len(steps), 3, 3)).copy())
    verdict = coincident_steps(graph, grow_spanning_tree(graph))
    assert np.all(verdict.mahalanobis2[1:] < COINCIDENCE_CHI2)
    np.testing.assert_array_equal(np.flatnonzero(verdict.joined), [6, 7, 8])


def test_no_set_reaches_farther_than_the_cap_from_its_first_member():
    sample = stress_graph("correlated", 600, seed=1)
    tree = grow_spanning_tree(sample.graph)
    reduced = merge_coincident(sample.graph, tree)
    c = reduced.coincidence
    assert c.rule == "significance" and len(reduced.coincident_sets()) > 0
    reach = np.hypot(reduced.T_first_node[:, 0], reduced.T_first_node[:, 1])
    assert reach.max() <= c.cap_m + 1e-12
    assert np.all(c.mahalanobis2[c.joined] < COINCIDENCE_CHI2)
    # Measured on this seed: 23% of the keyframes merged (the 3σ rule merged 96% of a
    # 2000-keyframe graph of this family into 15 sets).
    assert c.joined.mean() < 0.35


def test_the_running_cap_of_a_growing_graph_ends_at_the_batch_cap():
    rng = np.random.default_rng(3)
    steps = rng.uniform(0.0, 2.0, 101)
    d2 = rng.uniform(0.0, 30.0, 101)
    running = RunningMotionCap()
    for step, m2 in zip(steps, d2, strict=True):
        running.add(step, m2)
    assert running.cap_m == pytest.approx(motion_cap(steps, d2))
    assert RunningMotionCap().cap_m == math.inf
    assert step_is_coincident(30.0, 0.0, 0.0)  # exact coincidence always merges


def test_an_explicit_eps_overrides_the_significance_test():
    sample = stress_graph("correlated", 300, seed=2)
    solution = solve(sample.graph, refine="none", eps=0.02)
    c = solution.coincidence
    assert c.rule == "eps" and c.eps_m == 0.02
    np.testing.assert_array_equal(c.joined, (c.step_m < 0.02) & (np.arange(300) > 0))


def test_tree_poses_chain_the_odometry_along_any_tree():
    sample = stress_graph("relabelled", 200, seed=0, noise=False)
    graph = sample.graph
    tree = grow_spanning_tree(graph)
    assert not np.array_equal(tree.order, np.arange(200))  # ids are not the chain
    # Chained exact odometry is the truth seen from the root's frame.
    np.testing.assert_allclose(
        tree_poses(tree), express_in_frame_of(sample.true_poses, 0), atol=1e-9
    )
