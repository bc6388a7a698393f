"""The loop closure's map-smear covariance against a Monte Carlo of its own linearisation's
premise: neighbours placed by a noisy odometry chain, a noise-free scan registered onto them."""

from __future__ import annotations

import numpy as np
import pytest

from frontends.closure_noise import adjoint, covering_covariance, map_smear_covariance
from frontends.point_to_line import align_point_to_line, inlier_terms, line_map
from linslam.se2 import SE2, compose_batch, inverse_batch


def _room_points() -> np.ndarray:
    """Walls of a 12 x 7 m room with two pillars, 2 cm apart: a scene every pose sees."""
    t = np.arange(0.0, 1.0, 0.02 / 12.0)
    walls = [((0, 0), (12, 0)), ((12, 0), (12, 7)), ((12, 7), (0, 7)), ((0, 7), (0, 0))]
    points = [np.outer(1 - t, a) + np.outer(t, b) for a, b in walls]
    for centre in ((4.0, 3.0), (8.5, 4.5)):
        angle = np.linspace(0, 2 * np.pi, 60, endpoint=False)
        points.append(np.column_stack([np.cos(angle), np.sin(angle)]) * 0.3 + centre)
    return np.concatenate(points)


def test_adjoint_moves_a_right_perturbation_to_the_left():
    T, eps = np.array([1.0, -2.0, 0.7]), np.array([1e-6, -2e-6, 3e-6])
    right = compose_batch(T, eps)
    left = compose_batch(adjoint(T) @ eps, T)
    np.testing.assert_allclose(right, left, atol=1e-11)


def test_the_smear_covariance_matches_a_monte_carlo_of_the_chains_errors():
    """Keyframes i-2..i+2 along a line 0.5 m apart, each step's error (σ 5 mm, 5 mm, 2 mrad;
    consecutive steps correlated by ρ = -0.4 per axis, a moving average) placing that
    neighbour's points; scan k registered noise-free from the truth. The closure's error
    covariance over 150 draws agrees with the linearised one (measured with 400 draws: trace
    ratio 0.88 at ρ = 0, 0.94 at ρ = -0.4; tolerance 25 %)."""
    rho = -0.4
    rng = np.random.default_rng(7)
    world = _room_points()
    poses = {j: np.array([3.0 + 0.5 * j, 3.5, 0.05 * j]) for j in range(-2, 3)}  # world frame
    i, T_w_k = 0, np.array([5.0, 2.8, 0.3])
    # each keyframe samples the walls at its own points (coincident copies have no normal)
    scans = {j: _transform(inverse_batch(p), world[j + 2 :: 5]) for j, p in poses.items()}
    scan_k = _transform(inverse_batch(T_w_k), world)[::3]
    T_ik = compose_batch(inverse_batch(poses[i]), T_w_k)
    steps = {s: compose_batch(inverse_batch(poses[s - 1]), poses[s]) for s in range(-1, 3)}
    sigma = np.array([5e-3, 5e-3, 2e-3])
    b = 0.0 if rho == 0 else (1 - np.sqrt(1 - 4 * rho**2)) / (2 * rho)  # MA(1): b/(1+b²) = ρ
    errors = []
    for _ in range(150):
        u = rng.standard_normal((5, 3))
        eps = {s: sigma * (u[s + 2] + b * u[s + 1]) / np.sqrt(1 + b * b) for s in range(-1, 3)}
        placed = {i: np.zeros(3)}
        for j in (1, 2):
            placed[j] = compose_batch(compose_batch(placed[j - 1], steps[j]), eps[j])
        for j in (-1, -2):  # T_i,j = (T_j,j+1 exp(ε_j+1) ... )⁻¹
            step = compose_batch(steps[j + 1], eps[j + 1])
            placed[j] = compose_batch(placed[j + 1], inverse_batch(step))
        map_xy = np.concatenate([_transform(placed[j], scans[j]) for j in range(-2, 3)])
        lines = line_map(map_xy)
        fit = align_point_to_line(scan_k, lines, SE2.from_array(T_ik), iterations=30)
        assert fit.usable  # converged or oscillating within 1e-4 m between matches
        errors.append(compose_batch(inverse_batch(T_ik), fit.T.as_array()))
    empirical = np.cov(np.array(errors).T)

    # the prediction from the true map (as a closure sees its own odometry-placed map)
    map_xy = np.concatenate(
        [
            _transform(compose_batch(inverse_batch(poses[i]), poses[j]), scans[j])
            for j in range(-2, 3)
        ]
    )
    sources = np.repeat(np.arange(-2, 3), [len(scans[j]) for j in range(-2, 3)])
    lines = line_map(map_xy)
    terms = inlier_terms(scan_k, lines, SE2.from_array(T_ik))
    # keyframes renumbered 0..4 (i = 2): step s (s-1 -> s) at index s - 1
    in_i = {j + 2: compose_batch(inverse_batch(poses[i]), poses[j]) for j in poses}
    covariances = [np.diag(sigma**2)] * 4
    predicted = map_smear_covariance(
        terms, map_xy, sources + 2, i + 2, in_i, covariances, np.full(3, rho)
    )
    ratio = np.trace(empirical) / np.trace(predicted)
    assert ratio == pytest.approx(1.0, abs=0.25)
    assert np.allclose(empirical, predicted, atol=0.25 * np.abs(predicted).max())


def _transform(T: np.ndarray, xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(T[2]), np.sin(T[2])
    return xy @ np.array([[c, s], [-s, c]]) + T[:2]


def test_the_covering_covariance_holds_both_and_is_either_where_that_one_holds_the_other():
    rng = np.random.default_rng(7)
    for _ in range(50):
        a_root, b_root = rng.standard_normal((2, 3, 3))
        a, b = a_root @ a_root.T + 1e-3 * np.eye(3), b_root @ b_root.T + 1e-3 * np.eye(3)
        cover = covering_covariance(a, b)
        # C - a and C - b positive semi-definite (round-off: 1e-9 of the largest eigenvalue)
        scale = max(np.linalg.eigvalsh(a)[-1], np.linalg.eigvalsh(b)[-1])
        assert np.linalg.eigvalsh(cover - a)[0] > -1e-9 * scale
        assert np.linalg.eigvalsh(cover - b)[0] > -1e-9 * scale
        np.testing.assert_allclose(cover, cover.T)
        # where one model holds the other, the cover is that one
        np.testing.assert_allclose(covering_covariance(a, 0.5 * a), a, rtol=1e-9)
        np.testing.assert_allclose(covering_covariance(a, a + b), a + b, rtol=1e-9, atol=1e-12)
    # an ellipse long in x against one long in y: the cover takes each one's long axis
    np.testing.assert_allclose(
        covering_covariance(np.diag([4.0, 1.0, 1.0]), np.diag([1.0, 9.0, 1.0])),
        np.diag([4.0, 9.0, 1.0]),
    )
