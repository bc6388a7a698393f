"""Synthetic worlds: seeded, the closure search equal to brute force, the families' shapes."""

import numpy as np
import pytest

from linslam import InputError, solve
from linslam.graph import EdgeKind
from linslam.refine import express_in_frame_of
from linslam.se2 import wrap_angle
from linslam.synthetic import (
    WORLD_CHOICES,
    grid_trajectory,
    nearest_earlier_pairs,
    random_trajectory,
    revisit_pairs,
    synthetic_graph,
    world_graph,
)


def brute_force_pairs(xy, radius_m, gap):
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    return np.nonzero(
        (d < radius_m) & (np.arange(len(xy))[None] - np.arange(len(xy))[:, None] >= gap)
    )


def same_graph(a, b) -> bool:
    return all(
        np.array_equal(getattr(a, name), getattr(b, name))
        for name in ("node_ids", "edge_i", "edge_k", "T_ik", "information", "kind")
    )


@pytest.mark.parametrize("world", WORLD_CHOICES)
def test_the_same_seed_gives_the_same_graph_and_another_seed_another(world):
    a, b = world_graph(world, 400, seed=3), world_graph(world, 400, seed=3)
    assert same_graph(a.graph, b.graph) and np.array_equal(a.true_poses, b.true_poses)
    assert not np.array_equal(a.true_poses, world_graph(world, 400, seed=4).true_poses)


def test_the_default_world_is_the_graph_linslam_synth_always_wrote():
    sample = world_graph("default", 500, seed=2, noise=True)
    before = synthetic_graph(500, seed=2, noise=True, loop_radius_m=2.0, max_loops=500 // 3)
    assert same_graph(sample.graph, before.graph)


@pytest.mark.parametrize("max_loops", [None, 40])
def test_revisit_pairs_are_the_brute_force_pairs_even_in_many_chunks(monkeypatch, max_loops):
    import linslam.synthetic as synthetic

    xy = random_trajectory(600, np.random.default_rng(0))[:, :2]
    expected = brute_force_pairs(xy, 2.0, 10)
    if max_loops is not None:  # the draw the dense code made: uniform over the sorted pairs
        pick = np.sort(np.random.default_rng(1).choice(len(expected[0]), max_loops, replace=False))
        expected = (expected[0][pick], expected[1][pick])
    monkeypatch.setattr(synthetic, "_PAIRS_PER_CHUNK", 500)  # ~ 20 chunks, both passes
    a, b = revisit_pairs(xy, np.random.default_rng(1), 2.0, 10, max_loops)
    assert np.array_equal(a, expected[0]) and np.array_equal(b, expected[1])


def test_nearest_earlier_pairs_bound_each_keyframe_and_are_the_nearest():
    xy = grid_trajectory(1500, np.random.default_rng(0))[:, :2]
    a, b = nearest_earlier_pairs(xy, 0.5, 10, per_keyframe=2)
    assert len(a) > 500
    assert np.all(b - a >= 10) and np.all(np.linalg.norm(xy[a] - xy[b], axis=1) < 0.5)
    assert np.bincount(b).max() <= 2
    # Every keyframe with some earlier partner in reach got its nearest one.
    ra, rb = brute_force_pairs(xy, 0.5, 10)
    d = np.linalg.norm(xy[ra] - xy[rb], axis=1)
    nearest = {}
    for x, y, dist in zip(ra, rb, d, strict=True):
        if y not in nearest or dist < nearest[y][1]:
            nearest[y] = (x, dist)
    chosen = set(zip(a.tolist(), b.tolist(), strict=True))
    assert all((x, y) in chosen for y, (x, _) in nearest.items())


def test_the_grid_world_drives_streets_and_closes_loops_where_it_drives_them_again():
    sample = world_graph("grid", 5000, seed=1, noise=False)
    xy = sample.true_poses[:, :2]
    # Every keyframe sits on a street: one coordinate near a multiple of the block (10 m);
    # the jitter is 2 cm.
    off = np.minimum(*np.abs(np.column_stack([xy[:, 0], xy[:, 1]]) - 10 * np.round(xy / 10)).T)
    assert off.max() < 0.15
    headings = sample.true_poses[:, 2] - np.pi / 2 * np.round(sample.true_poses[:, 2] / (np.pi / 2))
    assert np.abs(headings).max() < 0.06
    graph = sample.graph
    loops = graph.kind == EdgeKind.LOOP
    assert loops.sum() > 0.5 * graph.num_nodes
    degree = np.bincount(np.concatenate([graph.edge_i, graph.edge_k]))
    assert degree.max() <= 16  # bounded: 2 odometry + 2 own closures + closures from later visits


def test_the_spread_and_grid_worlds_grow_in_area_and_the_default_does_not():
    def extent(world, n):
        return np.ptp(world_graph(world, n, seed=0, noise=False).true_poses[:, :2], axis=0).max()

    for world in ("spread", "grid"):
        assert extent(world, 8000) > 2.5 * extent(world, 500)  # sqrt(16) = 4 at best
    assert extent("default", 8000) < 1.6 * extent("default", 500)


@pytest.mark.parametrize("world", WORLD_CHOICES)
def test_a_noise_free_world_is_recovered_exactly_by_the_seed(world):
    sample = world_graph(world, 2000, seed=5, noise=False)
    solution = solve(sample.graph, refine="none")
    truth = express_in_frame_of(sample.true_poses, 0)
    extent = np.ptp(truth[:, :2], axis=0).max()
    assert np.abs(solution.poses[:, :2] - truth[:, :2]).max() / extent < 1e-8
    assert np.abs(wrap_angle(solution.poses[:, 2] - truth[:, 2])).max() < 1e-8


def test_an_unknown_world_or_a_tiny_graph_is_refused():
    with pytest.raises(InputError, match="world must be one of"):
        world_graph("moon", 100)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="3 or more keyframes"):
        world_graph("grid", 2)
