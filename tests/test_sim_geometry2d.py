"""Planar obstacle tests: containment (even-odd, concave too), edge distance, disc overlap."""

from __future__ import annotations

import numpy as np
import pytest

from sim.world.geometry2d import Obstacle, ObstacleMap, circle_outline, rectangle_outline

L_SHAPE = np.array([[0, 0], [4, 0], [4, 1], [1, 1], [1, 4], [0, 4]], dtype=float)


@pytest.fixture
def obstacles() -> ObstacleMap:
    return ObstacleMap(
        [
            Obstacle("L", L_SHAPE, 2.0),
            Obstacle("box", rectangle_outline([10.0, 0.0], [2.0, 1.0], np.pi / 2), 2.0),
            Obstacle("tree", circle_outline([0.0, 10.0], 0.5), 2.0),
        ]
    )


def test_points_inside_a_concave_outline_are_found_and_its_notch_is_outside(obstacles):
    assert obstacles.containing(np.array([0.5, 3.0])) == 0
    assert obstacles.containing(np.array([3.0, 0.5])) == 0
    assert obstacles.containing(np.array([2.5, 2.5])) == -1  # the notch of the L
    assert obstacles.containing(np.array([10.0, 0.9])) == 1  # rotated: 1 x 2 m now
    assert obstacles.containing(np.array([10.6, 0.0])) == -1
    assert obstacles.containing(np.array([0.0, 10.45])) == 2


def test_the_nearest_edge_distance_and_its_owner(obstacles):
    distance, owner = obstacles.nearest_edge(np.array([2.5, 2.5]))
    assert owner == 0 and distance == pytest.approx(1.5)
    distance, owner = obstacles.nearest_edge(np.array([0.0, 12.0]))
    assert owner == 2 and distance == pytest.approx(1.5, abs=0.005)


def test_a_disc_is_blocked_when_it_overlaps_an_edge(obstacles):
    assert obstacles.blocking(np.array([2.5, 1.2]), 0.3) == 0
    assert obstacles.blocking(np.array([2.5, 1.4]), 0.3) == -1
    assert "is inside L" in obstacles.describe_overlap(np.array([0.5, 0.5]), 0.3)
    assert "0.200 m from box" in obstacles.describe_overlap(np.array([10.7, 0.0]), 0.3)
    assert obstacles.describe_overlap(np.array([2.5, 2.5]), 0.3) is None


def test_circle_outlines_stay_within_their_sagitta():
    outline = circle_outline([1.0, 2.0], 3.0)
    radii = np.hypot(*(outline - [1.0, 2.0]).T)
    assert np.allclose(radii, 3.0)
    half_side = np.pi / len(outline)
    assert 3.0 * (1 - np.cos(half_side)) <= 0.005
