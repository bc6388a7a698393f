"""The online back-end: equal to the batch solve, incremental, and Processes 1-2 on arrival."""

import json
import time

import numpy as np
import pytest
from numpy.typing import NDArray
from shared_data import data_file
from streams import feed_keyframes

from linslam import SE2, GraphError, InputError, PoseGraph, chi2, read_g2o, solve
from linslam.gps import GpsOptions
from linslam.online import OnlineBackEnd, OnlineStats, stream_graph
from linslam.online.incidence import Incidence, union_of_ranges
from linslam.online.window import window_solve
from linslam.refine import express_in_frame_of, linear_positions
from linslam.se2 import between_batch, wrap_angle
from linslam.similarity import build_similarity_system
from linslam.stress import stress_graph
from linslam.structure import grow_spanning_tree, merge_coincident
from linslam.synthetic import synthetic_graph, world_graph


def relative_difference(poses, reference):
    """Largest position difference relative to the extent, and largest heading difference."""
    extent = np.ptp(reference[:, :2], axis=0).max()
    position = np.abs(poses[:, :2] - reference[:, :2]).max() / extent
    heading = np.abs(wrap_angle(poses[:, 2] - reference[:, 2])).max()
    return position, heading


def anisotropic(graph: PoseGraph, seed: int = 0) -> PoseGraph:
    """The same constraints with random anisotropic, correlated translation information."""
    rng = np.random.default_rng(seed)
    m = graph.num_edges
    angle = rng.uniform(0, np.pi, m)
    c, s = np.cos(angle), np.sin(angle)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    scale = np.stack([rng.uniform(50, 400, m), rng.uniform(400, 4000, m)], -1)
    info = graph.information.copy()
    info[:, :2, :2] = R @ (scale[:, :, None] * np.eye(2)) @ R.transpose(0, 2, 1)
    info[:, :2, 2] = info[:, 2, :2] = 0.0
    return PoseGraph.from_edges(
        graph.node_ids,
        graph.node_ids[graph.edge_i],
        graph.node_ids[graph.edge_k],
        graph.T_ik,
        information=info,
        kind=graph.kind,
    )


# --- equal to the batch ---------------------------------------------------------------------


@pytest.mark.parametrize("noise, tolerance", [(False, 1e-9), (True, 1e-6)])
def test_final_estimate_equals_the_batch_solve(noise, tolerance):
    sample = synthetic_graph(250, seed=3, noise=noise)
    graph = sample.graph
    result = stream_graph(graph)
    batch = solve(graph, refine="linear")
    position, heading = relative_difference(result.poses, batch.poses)
    assert position < tolerance and heading < tolerance
    assert result.chi2 == pytest.approx(batch.chi2, rel=tolerance, abs=1e-12)
    if not noise:  # and both are the truth
        truth = express_in_frame_of(sample.true_poses, 0)
        position, heading = relative_difference(result.poses, truth)
        assert position < 1e-9 and heading < 1e-9
    assert len(batch.coincident_sets) > 0  # the stream went through coincident sets


def test_heading_noise_stream_includes_the_joint_correction_and_equals_the_batch():
    # Heading σ 0.3 rad: the decoupled stages score 4.0x the joint linear stage (measured
    # 3437 against 856); the stream corrects its headings at every solve, as the batch.
    graph = stress_graph("heading-noise", 300, seed=0, heading_sigma_rad=0.3).graph
    ratios = []

    def score(k, poses):  # intermediate estimates carry the last correction (JOINT_GROWTH)
        sub = graph.first_keyframes(k + 1)
        ratios.append(chi2(sub, poses) / solve(sub, refine="linear").chi2)

    streamed = stream_graph(graph, checkpoint=score, checkpoint_every=30)
    assert len(ratios) == 10 and max(ratios) < 2.0  # measured 1.26 (decoupled: 25x)
    batch = solve(graph, refine="linear")
    position, heading = relative_difference(streamed.poses, batch.poses)
    assert position < 1e-9 and heading < 1e-9  # measured 1e-11 m, 1.8e-12 rad
    assert streamed.chi2 == pytest.approx(batch.chi2, rel=1e-9)
    assert streamed.stats.joint_corrections > 0
    # The decoupled stages stay an option, equal to the batch's decoupled stages.
    decoupled = stream_graph(graph, joint_headings=False)
    reference = solve(graph, refine="linear", joint_headings=False)
    position, heading = relative_difference(decoupled.poses, reference.poses)
    assert position < 1e-9 and heading < 1e-9
    assert decoupled.stats.joint_corrections == 0
    assert streamed.chi2 < 0.5 * decoupled.chi2  # measured 0.25


def test_anisotropic_information_equals_the_batch_solve():
    graph = anisotropic(synthetic_graph(200, seed=4, noise=True).graph)
    # Lagged weights (rebuilt only after 0.5 rad of drift): the exact polish must iterate
    # (with local solves the last full solve here comes right after a rebuild: no lag left).
    streamed = stream_graph(graph, lag_tolerance=0.5, local_solves=False)
    batch = solve(graph, refine="linear")
    position, heading = relative_difference(streamed.poses, batch.poses)
    assert position < 1e-6 and heading < 1e-6
    local = stream_graph(graph, lag_tolerance=0.5)
    position, heading = relative_difference(local.poses, batch.poses)
    assert position < 1e-6 and heading < 1e-6 and local.stats.local_solves > 0
    # The 2x2-block path ran: rebuilt factors, and the exact polish iterated.
    assert streamed.stats.position_rebuilds >= 1 and streamed.stats.pcg_iterations > 0


@pytest.mark.parametrize(
    "options",
    [{"correction_max": 0}, {"reweight_max_extra": 0}, {"correction_max": 64, "max_extra": 96}],
)
def test_every_way_of_removing_lag_keeps_the_bound_and_the_exact_answer(options):
    # Refreshes only (no corrections), rebuilds only (no refactorisation on the kept
    # analysis), corrections whenever they fit: the bound holds at every solve either way.
    graph = first_keyframes(read_g2o(data_file("manhattan")), 600)
    streamed = stream_graph(graph, lag_tolerance=0.05, **options)
    stats = streamed.stats
    assert stats.max_lag_bound <= 0.05 + 1e-12
    if options.get("correction_max") == 0:
        assert stats.position_corrections == 0 and stats.position_reweights > 0
    else:
        assert stats.position_corrections > 0
    if options.get("reweight_max_extra") == 0:
        assert stats.position_reweights == 0
    batch = solve(graph, refine="linear")
    position, heading = relative_difference(streamed.poses, batch.poses)
    assert position < 1e-6 and heading < 1e-6


def test_isotropic_weights_not_proportional_to_headings_equal_the_batch_solve():
    graph = synthetic_graph(150, seed=10, noise=True).graph
    scale = np.random.default_rng(1).uniform(0.2, 5.0, graph.num_edges)
    info = graph.information.copy()
    info[:, :2, :2] *= scale[:, None, None]  # still isotropic, ratio to heading varies
    graph = PoseGraph.from_edges(
        graph.node_ids, graph.edge_i, graph.edge_k, graph.T_ik, information=info, kind=graph.kind
    )
    streamed = stream_graph(graph, max_extra=10)
    batch = solve(graph, refine="linear")
    position, heading = relative_difference(streamed.poses, batch.poses)
    assert position < 1e-9 and heading < 1e-9
    assert streamed.stats.position_rebuilds > 0 and streamed.stats.pcg_iterations == 0


def test_every_intermediate_estimate_equals_the_batch_of_the_graph_so_far():
    graph = synthetic_graph(120, seed=5, noise=True).graph
    # several factor rebuilds on the way; the joint heading correction at every solve; no
    # closure waits for a later solve
    backend = OnlineBackEnd(max_extra=5, joint_growth=0.0, defer_tolerance=0.0)
    checked = 0
    for j in feed_keyframes(backend, graph):
        estimate = backend.estimate()
        assert estimate.shape == (j + 1, 3)
        if j % 15 == 14:
            batch = solve(backend.graph(), refine="linear")
            position, heading = relative_difference(estimate, batch.poses)
            assert position < 1e-8 and heading < 1e-8, j
            checked += 1
    assert checked == 8 and backend.stats.heading_rebuilds > 0


def test_a_keyframe_attached_by_odometry_alone_needs_no_solve():
    backend = OnlineBackEnd()
    backend.add_keyframe(SE2(), np.eye(3))
    backend.add_keyframe(SE2(1.0, 0.0, 0.3), np.eye(3) * 1e-2)
    backend.add_keyframe(SE2(1.0, 0.2, -0.1), np.eye(3) * 1e-2)
    backend.add_constraint(0, 2, SE2(1.9, 0.6, 0.2), np.eye(3) * 1e-2)
    before = backend.estimate()
    assert backend.stats.solves == 1
    index = backend.add_keyframe(SE2(0.5, 0.0, 0.4), np.eye(3) * 1e-2)
    after = backend.estimate()
    assert index == 3 and backend.stats.solves == 1
    np.testing.assert_allclose(after[:3], before)
    np.testing.assert_allclose(between_batch(after[2], after[3]), [0.5, 0.0, 0.4], atol=1e-12)
    batch = solve(backend.graph(), refine="linear")
    np.testing.assert_allclose(after, batch.poses, atol=1e-12)


def test_closures_left_waiting_give_the_estimate_of_the_graph_without_them():
    # Closures wait for a later solve while their χ² is within defer_tolerance of the
    # estimate's: that estimate is then exactly the batch solve of the graph without them.
    graph = world_graph("spread", 400, seed=1).graph
    # the joint correction at every solve, every solve exact and full (no local solve)
    backend = OnlineBackEnd(joint_growth=0.0, solve_tolerance=0.0, local_solves=False)
    checked = 0
    for j in feed_keyframes(backend, graph):
        estimate, waiting = backend.estimate(), backend.waiting_constraints()
        if len(waiting) == 0 or j % 5:
            continue
        so_far = backend.graph()
        keep = np.ones(so_far.num_edges, dtype=bool)
        keep[waiting] = False
        solved = so_far.with_edges(keep)
        batch = solve(solved, refine="linear")
        position, heading = relative_difference(estimate, batch.poses)
        assert position < 1e-9 and heading < 1e-9, j  # measured 8.7e-14 (position)
        assert chi2(so_far, estimate) <= 1.1 * chi2(solved, estimate) * (1 + 1e-12)
        checked += 1
    assert checked >= 10  # measured 29
    assert 0 < backend.stats.max_defer_bound <= 0.1
    final = backend.estimate(exact=True)
    assert len(backend.waiting_constraints()) == 0
    position, heading = relative_difference(final, solve(graph, refine="linear").poses)
    assert position < 1e-9 and heading < 1e-9


def test_local_solves_keep_every_estimate_within_the_budget_of_the_last_full_solve():
    # When waiting closures exceed defer_tolerance, the newest keyframes (and the places
    # their closures return to) are solved with the rest held; such an estimate is kept
    # only while its χ² on the graph so far is within 1 + defer_tolerance of the last full
    # solve's estimate's on its graph, the bound a waiting estimate has.
    graph = world_graph("spread", 1500, seed=1).graph
    backend = OnlineBackEnd()
    reference, worst, against_batch = None, 0.0, []
    for j in feed_keyframes(backend, graph):
        solves = backend.stats.solves
        estimate = backend.estimate()
        so_far = backend.graph()
        score = chi2(so_far, estimate)
        if backend.stats.solves > solves:
            reference = score  # a full solve: the bound's reference
        elif reference is not None:
            worst = max(worst, score / reference)
        if j % 150 == 149:
            against_batch.append(score / solve(so_far, refine="linear").chi2)
    stats = backend.stats
    assert 1.0 < worst <= 1.1 * (1 + 1e-9)  # measured 1.0989 (1.09994 before the gain rule)
    # Against the batch linear stage of the graph so far, every 150 keyframes: measured
    # worst 1.106 (1.111 with local solves off).
    assert max(against_batch) < 1.3
    assert stats.local_solves > 0.5 * stats.solves  # measured 87 local, 72 full
    # Regions past the budget were given up for a full solve (measured 71 times).
    assert stats.local_failures > 0 and stats.local_windows > stats.local_solves
    full = stream_graph(graph, local_solves=False).stats
    assert stats.solves < 0.7 * full.solves  # measured 72 against 144
    final = backend.estimate(exact=True)
    position, heading = relative_difference(final, solve(graph, refine="linear").poses)
    assert position < 1e-9 and heading < 1e-9


def test_incidence_finds_the_constraints_touching_keyframes_as_a_mask_over_all_would():
    # A growing chain with random closures to older keyframes, queried as it grows (the
    # index rebuilt past its tail share, the newest constraints scanned in between).
    rng = np.random.default_rng(1)
    incidence, ei, ek = Incidence(), [], []
    for n in range(2, 3000):
        ei.append(n - 2)
        ek.append(n - 1)
        if rng.random() < 0.3:
            ei.append(n - 1)
            ek.append(int(rng.integers(0, n - 1)))
        if n % 7 == 0:
            i, k = np.array(ei), np.array(ek)
            nodes = np.unique(rng.integers(0, n, size=int(rng.integers(1, 50))))
            free = np.zeros(n, dtype=bool)
            free[nodes] = True
            np.testing.assert_array_equal(
                incidence.touching(i, k, n, nodes), np.flatnonzero(free[i] | free[k])
            )
    first = rng.integers(0, 100, 60)
    stop = first + rng.integers(-3, 10, 60)  # some empty
    covered = np.zeros(120, dtype=bool)
    for a, b in zip(first, stop, strict=True):
        covered[a:b] = True
    np.testing.assert_array_equal(union_of_ranges(first, stop), np.flatnonzero(covered))


def window_of(free: NDArray, n: int, i: NDArray, k: NDArray, x: NDArray, **given):
    """`window_solve` on the keyframes `free` of a graph, its constraints `(i, k)` and
    values `x` (`(n, d, c)`): gathers each constraint's ends as the online stage does."""
    local = np.full(n, -1)
    local[free] = np.arange(len(free))
    return window_solve(len(free), local[i], local[k], x_i=x[i], x_k=x[k], what="test", **given)


def test_a_window_solve_is_the_least_squares_solution_with_the_rest_held():
    # On every keyframe but the anchor it is the Laplacian solve of the whole graph; on a
    # window its gradient with respect to the window's keyframes vanishes.
    graph = world_graph("spread", 300, seed=2).graph
    n, i, k = graph.num_nodes, graph.edge_i, graph.edge_k
    w = graph.information[:, 2, 2]
    x = np.random.default_rng(0).normal(size=(n, 1, 1))
    target = graph.T_ik[:, 2, None, None]
    everything = window_of(np.arange(1, n), n, i, k, x, W=w[:, None, None], target=target)
    laplacian = np.zeros((n, n))
    np.add.at(laplacian, (i, i), w)
    np.add.at(laplacian, (k, k), w)
    np.add.at(laplacian, (i, k), -w)
    np.add.at(laplacian, (k, i), -w)
    b = np.bincount(k, w * graph.T_ik[:, 2], n) - np.bincount(i, w * graph.T_ik[:, 2], n)
    exact = np.linalg.solve(laplacian[1:, 1:], b[1:] - laplacian[1:, 0] * x[0, 0, 0])
    assert np.abs(everything[:, 0, 0] - exact).max() < 1e-9  # measured 1e-13
    # A window of the newest 60 keyframes and keyframes 40..59, 2x2 anisotropic weights.
    free = np.r_[40:60, n - 60 : n]
    touching = np.isin(i, free) | np.isin(k, free)
    ei, ek = i[touching], k[touching]
    rng = np.random.default_rng(1)
    A = rng.normal(size=(len(ei), 2, 2))
    W = A @ A.transpose(0, 2, 1) + np.eye(2)
    t = graph.T_ik[touching, :2, None]
    x = rng.normal(size=(n, 2, 1))
    x[free] = window_of(free, n, ei, ek, x, W=W, target=t)
    r = x[ek] - x[ei] - t
    g = np.zeros((n, 2, 1))
    np.add.at(g, ek, W @ r)
    np.subtract.at(g, ei, W @ r)
    assert np.abs(g[free]).max() < 1e-9  # measured 1e-13


def headings_objective(graph: PoseGraph, theta) -> float:
    """The heading least squares' objective (isotropic information), wrapped residuals."""
    i, k, T = graph.edge_i, graph.edge_k, graph.T_ik
    return float(
        np.sum(graph.information[:, 2, 2] * wrap_angle(theta[k] - theta[i] - T[:, 2]) ** 2)
    )


def positions_objective(graph: PoseGraph, xy, theta) -> float:
    """The position least squares' objective given the headings (isotropic information)."""
    i, k, T = graph.edge_i, graph.edge_k, graph.T_ik
    c, s = np.cos(theta[i]), np.sin(theta[i])
    expected = np.stack([c * T[:, 0] - s * T[:, 1], s * T[:, 0] + c * T[:, 1]], -1)
    residual = xy[k] - xy[i] - expected
    return float(np.sum(graph.information[:, 0, 0, None] * residual**2))


def test_a_solve_left_to_conjugate_gradients_is_certified_within_its_tolerance():
    # Closures wait in large batches (defer_tolerance 1), so solves meet many pending
    # closures and stop by the certificate; with the decoupled stages each stage's own least
    # squares is checked against its exact minimum on the graph the estimate solved.
    graph = world_graph("grid", 1000, seed=2).graph
    backend = OnlineBackEnd(
        joint_headings=False, defer_tolerance=1.0, solve_tolerance=0.1, local_solves=False
    )
    worst, checked = [0.0, 0.0], 0
    for _ in feed_keyframes(backend, graph):
        before = backend.stats.bounded_solves
        estimate = backend.estimate()
        if backend.stats.bounded_solves < before + 2:  # not both stages by the certificate
            continue
        so_far = backend.graph()
        keep = np.ones(so_far.num_edges, dtype=bool)
        keep[backend.waiting_constraints()] = False
        solved = so_far.with_edges(keep)
        theta = estimate[:, 2]
        batch = solve(solved, refine="linear", joint_headings=False).poses
        exact_xy = linear_positions(solved, theta, 0)
        ratios = (
            headings_objective(solved, theta) / headings_objective(solved, batch[:, 2]),
            positions_objective(solved, estimate[:, :2], theta)
            / positions_objective(solved, exact_xy, theta),
        )
        worst = [max(a, b) for a, b in zip(worst, ratios, strict=True)]
        checked += 1
    assert checked >= 10  # measured 31
    assert 1.0 < worst[0] <= 1.1 and 1.0 < worst[1] <= 1.1  # measured 1.020, 1.036
    assert backend.stats.max_solve_bound <= 0.1
    final = backend.estimate(exact=True)
    reference = solve(graph, refine="linear", joint_headings=False).poses
    position, heading = relative_difference(final, reference)
    assert position < 1e-9 and heading < 1e-9


def test_a_keyframe_without_a_solve_reads_back_one_pose_at_any_stream_length():
    # The work per keyframe, counted: a keyframe that brings no solve reads one pose back
    # (estimate_changes), however long the stream; solves get rarer as it grows.
    def stream(n: int) -> tuple[int, float]:
        graph = world_graph("spread", n, seed=0).graph
        backend = OnlineBackEnd()
        without_solve, trajectory = 0, np.zeros((n, 3))
        for j in feed_keyframes(backend, graph):
            solves = backend.stats.solves + backend.stats.local_solves
            first, poses = backend.estimate_changes()
            trajectory[first : j + 1] = poses
            if backend.stats.solves + backend.stats.local_solves == solves:
                assert first == j and len(poses) == 1
                without_solve += 1
        np.testing.assert_array_equal(trajectory, backend.estimate())
        return without_solve, backend.stats.solves / n

    short, long = stream(500), stream(2000)
    # Keyframes without a solve (full or local): measured 426, 1802.
    assert short[0] > 0.8 * 500 and long[0] > 0.85 * 2000
    assert long[1] < short[1]  # full solves per keyframe: measured 0.086, 0.045


# --- Processes 1 and 2 on arrival (§2.3) -------------------------------------------------------


def test_coincident_sets_and_similarity_rows_match_the_batch_structures():
    graph = synthetic_graph(150, seed=7, noise=True).graph
    backend = OnlineBackEnd()
    stream_graph_into(backend, graph)
    online_graph = backend.graph()
    tree = grow_spanning_tree(online_graph)
    reduced = merge_coincident(online_graph, tree)
    mine = backend.reduced_graph()
    assert len(reduced.coincident_sets()) > 0
    np.testing.assert_array_equal(mine.group, reduced.group)
    np.testing.assert_array_equal(mine.first_member, reduced.first_member)
    np.testing.assert_array_equal(mine.parent_edge, reduced.parent_edge)
    np.testing.assert_allclose(mine.T_first_node, reduced.T_first_node, atol=1e-12)
    np.testing.assert_allclose(mine.T_ab, reduced.T_ab, atol=1e-12)
    np.testing.assert_allclose(mine.variance, reduced.variance, rtol=1e-12)
    # The rows appended on arrival span the batch's system: same normal matrix.
    batch = build_similarity_system(reduced, online_graph.node_ids)
    online = backend.similarity_system()

    def normal(system):
        return (system.L.conj().T @ (system.L.multiply(system.weight[:, None]))).toarray()

    np.testing.assert_allclose(normal(online), normal(batch), rtol=1e-10, atol=1e-10)


def test_the_seed_asked_mid_stream_equals_the_seed_asked_only_at_the_end():
    # Processes 1-2 run over the arrivals when the seed is asked for; asking early (then
    # going on) and asking only at the end give the same sets and rows, and the same
    # estimate up to the incremental solve's round-off (measured 1.8e-13).
    graph = synthetic_graph(120, seed=9, noise=True).graph
    early, late = OnlineBackEnd(), OnlineBackEnd()
    for j in feed_keyframes(early, graph):
        if j % 17 == 0:
            early.seed_estimate()
    stream_graph_into(late, graph)
    np.testing.assert_array_equal(early.reduced_graph().group, late.reduced_graph().group)
    np.testing.assert_array_equal(
        early.similarity_system().L.toarray(), late.similarity_system().L.toarray()
    )
    np.testing.assert_allclose(early.seed_estimate(), late.seed_estimate(), rtol=0, atol=1e-12)


def test_a_keyframe_that_joins_a_set_adds_no_position_unknown():
    backend = OnlineBackEnd()
    cov = np.diag([1e-4, 1e-4, 1e-4])
    backend.add_keyframe(SE2(), cov)
    backend.add_keyframe(SE2(1.0, 0.0, 0.0), cov)
    assert backend.num_sets == 2
    rows = backend.similarity_system().L.shape[0]
    backend.add_keyframe(SE2(0.0, 0.0, 1.2), cov)  # rotation in place: 0 m < 3σ = 3 cm
    assert backend.num_sets == 2 and backend.similarity_system().L.shape == (rows, 4)
    backend.add_keyframe(SE2(1.0, 0.0, 0.0), cov)
    assert backend.num_sets == 3
    expected = [1.0 + np.cos(1.2), np.sin(1.2), 1.2]  # keyframe 2's pose composed with 1 m
    np.testing.assert_allclose(backend.estimate()[3], expected, atol=1e-12)


def test_seed_and_gauss_newton_stages_equal_the_batch():
    graph = synthetic_graph(100, seed=8, noise=True).graph
    for refine in ("none", "gauss-newton"):
        result = stream_graph(graph, refine=refine)
        batch = solve(graph, refine=refine)
        position, heading = relative_difference(result.poses, batch.poses)
        assert position < 1e-6 and heading < 1e-6, refine


@pytest.mark.parametrize("noise", [False, True])
def test_the_seed_online_equals_the_batch_seed_after_every_keyframe(noise):
    sample = synthetic_graph(160, seed=5, noise=noise, max_loops=40)
    backend = OnlineBackEnd(refine="none")
    worst = 0.0
    for n in feed_keyframes(backend, sample.graph):
        online = backend.estimate()
        if n % 20 == 19:
            batch = solve(backend.graph(), refine="none").poses
            worst = max(worst, *relative_difference(online, batch))
    assert worst < 3e-10  # relative to the extent; measured 8.0e-11 noise-free, 1.1e-10 noisy
    if not noise:  # the seed alone is exact on noise-free data
        truth = express_in_frame_of(sample.true_poses, 0)
        assert max(relative_difference(online, truth)) < 3e-10


def test_the_seed_online_extends_the_chain_without_a_solve():
    """Processes 1-2 incrementally: a keyframe attached by odometry alone is placed along the
    chain (its two similarity rows satisfied exactly), so only closures cost a solve, on the
    kept factor."""
    sample = synthetic_graph(200, seed=9, noise=True, max_loops=20)
    backend = OnlineBackEnd(refine="none")
    for _ in feed_keyframes(backend, sample.graph):
        backend.estimate()
    closures = sample.graph.num_edges - (sample.graph.num_nodes - 1)
    stats = backend.seed_stats
    assert stats.solves <= closures  # measured 19 solves for 20 closures
    assert stats.refactorisations <= stats.solves / 3  # measured 4
    batch = solve(backend.graph(), refine="none").poses
    assert max(relative_difference(backend.estimate(), batch)) < 3e-10  # measured 1.7e-10


# --- real data ---------------------------------------------------------------------------


def first_keyframes(graph: PoseGraph, limit: int) -> PoseGraph:
    return graph.first_keyframes(limit)


@pytest.mark.parametrize("name, limit", [("intel", None), ("manhattan", 1500)])
def test_real_data_stream_equals_the_batch(name, limit):
    graph = read_g2o(data_file(name))
    if limit is not None:
        graph = first_keyframes(graph, limit)
    result = stream_graph(graph)
    batch = solve(graph, refine="linear")
    position, heading = relative_difference(result.poses, batch.poses)
    assert position < 1e-6 and heading < 1e-6
    assert result.chi2 == pytest.approx(batch.chi2, rel=1e-6)
    assert result.stats.rewraps == 0  # arrival unwrapping agreed with the seed's


def test_lagged_anisotropic_weights_keep_intermediate_estimates_within_the_tolerance():
    # manhattan: translation information anisotropic up to 2e4:1, so the position weights
    # rotate with every heading correction and the solver lags them. Every 100 keyframes the
    # whole estimate is scored against the exact linear solve of the graph so far: the lag's
    # bound (a fraction of the position objective) must hold for the whole χ².
    graph = first_keyframes(read_g2o(data_file("manhattan")), 1000)

    def worst_ratio(tolerance: float) -> tuple[float, OnlineStats]:
        ratios = []

        def score(k, poses):
            assert poses.shape == (k + 1, 3)
            sub = graph.first_keyframes(k + 1)
            ratios.append(chi2(sub, poses) / solve(sub, refine="linear").chi2)

        result = stream_graph(  # no closure waits for a later solve: the lag alone
            graph, checkpoint=score, checkpoint_every=100, lag_tolerance=tolerance,
            defer_tolerance=0.0,
        )  # fmt: skip
        assert len(ratios) == 10
        assert result.stats.max_lag_bound <= tolerance + 1e-12
        return max(ratios), result.stats

    # Measured worst ratios: 1.0000, 1.0008, 1.0144; without the bound 1.171.
    for tolerance in (0.001, 0.05, 0.3):
        ratio, stats = worst_ratio(tolerance)
        assert ratio <= 1.0 + tolerance, tolerance
        if tolerance == 0.05:  # the cheap corrections did most of the work, not refreshes
            assert stats.position_corrections > 2 * stats.position_reweights
    unbounded, _ = worst_ratio(1e6)
    assert unbounded > 1.1


def test_noise_free_checkpoints_are_the_truth_and_leave_the_timing():
    sample = synthetic_graph(120, seed=6, noise=False)
    truth = express_in_frame_of(sample.true_poses, 0)
    seen = []

    def slow_checkpoint(k, poses):
        position, heading = relative_difference(poses, truth[: k + 1])
        assert position < 1e-9 and heading < 1e-9
        seen.append(k)
        time.sleep(0.1)

    start = time.perf_counter()
    result = stream_graph(sample.graph, checkpoint=slow_checkpoint, checkpoint_every=30)
    wall = time.perf_counter() - start
    assert seen == [29, 59, 89, 119]
    assert result.seconds <= wall - 0.4  # the checkpoints' time is not the stream's


# --- bad input, hooks, CLI ---------------------------------------------------------------------


def test_bad_input_is_refused_with_a_clear_error():
    backend = OnlineBackEnd()
    backend.add_keyframe(SE2(), np.eye(3))
    backend.add_keyframe(SE2(1.0, 0.0, 0.0), np.eye(3))
    with pytest.raises(InputError, match="both keyframes must exist"):
        backend.add_constraint(0, 5, SE2(), np.eye(3))
    with pytest.raises(InputError, match="itself"):
        backend.add_constraint(1, 1, SE2(), np.eye(3))
    with pytest.raises(InputError, match="positive definite"):
        backend.add_constraint(0, 1, SE2(), np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(InputError, match="3x3"):
        backend.add_keyframe(SE2(), np.eye(2))
    with pytest.raises(InputError, match="refine"):
        OnlineBackEnd(refine="magic")
    with pytest.raises(InputError, match="max_extra must be an integer >= 1"):
        OnlineBackEnd(max_extra=0)
    with pytest.raises(InputError, match="correction_max must be an integer >= 0"):
        OnlineBackEnd(correction_max=-1)
    with pytest.raises(InputError, match="reweight_max_extra must be an integer >= 0"):
        OnlineBackEnd(reweight_max_extra=2.5)
    with pytest.raises(InputError, match="does not exist"):
        backend.add_gps(7, 45.0, 7.0, 2.0)
    backend.add_gps(1, 45.0, 7.0, 2.0)
    assert backend.gps_fixes[0].keyframe == 1


def test_a_graph_that_is_not_a_chain_cannot_be_streamed():
    graph = PoseGraph.from_edges(None, [0, 0], [2, 1], np.tile([1.0, 0, 0], (2, 1)), variance=1.0)
    with pytest.raises(GraphError, match="previous keyframe"):
        stream_graph(graph)


def test_cli_online_json_reports_stream_timings(tmp_path, capsys):
    from linslam.cli import main
    from linslam.formats import write_g2o

    sample = synthetic_graph(60, seed=9, noise=True)
    path = tmp_path / "in.g2o"
    write_g2o(path, sample.graph, sample.true_poses)
    assert main(["solve", str(path), "--online", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["nodes"] == 60 and summary["seconds"] > 0
    assert set(summary["update_ms"]) == {"median", "p99", "max"}
    # the stream's final estimate is the batch solve: measured 1.3e-14 relative in χ²
    assert summary["chi2"] == pytest.approx(solve(read_g2o(path)).chi2, rel=1e-12)
    # isotropic translation information: the weights do not depend on the headings, so
    # nothing lags (measured exactly 0)
    assert summary["lag_bound_max"] == 0.0


def stream_graph_into(backend: OnlineBackEnd, graph: PoseGraph) -> None:
    """Feed a chain graph through the public API, reading the estimate after each keyframe."""
    for _ in feed_keyframes(backend, graph):
        backend.estimate()


def test_sparse_cholesky_update_values_equals_a_fresh_factorisation():
    from linslam.sparse import SparseCholesky

    rng = np.random.default_rng(2)
    n = 30
    rows = np.concatenate([np.arange(n), np.arange(1, n), np.arange(1, n)])  # a duplicate band
    cols = np.concatenate([np.arange(n), np.arange(n - 1), np.arange(n - 1)])
    values = np.concatenate([np.full(n, 4.0), np.full(2 * (n - 1), -0.5)])
    factor = SparseCholesky(rows, cols, values, n, "test", simplicial=True)
    new = values * rng.uniform(0.8, 1.2, len(values))
    new[:n] += 2.0
    factor.update_values(new)
    fresh = SparseCholesky(rows, cols, new, n, "test")
    b = rng.normal(size=n)
    np.testing.assert_allclose(factor.solve(b), fresh.solve(b), rtol=1e-12)


def test_with_gps_the_online_estimate_is_the_batch_gps_solve_in_enu():
    import pymap3d

    from linslam import solve
    from linslam.gps import GeodeticOrigin, GpsMeasurements
    from linslam.synthetic import synthetic_graph

    origin = GeodeticOrigin(47.3769, 8.5417, 408.0)
    sample = synthetic_graph(120, seed=21, noise=True, max_loops=30)
    g = sample.graph
    truth = sample.true_poses
    fix_keyframes = np.arange(0, g.num_nodes, 6)
    rng = np.random.default_rng(0)
    enu = truth[fix_keyframes, :2] + rng.normal(size=(len(fix_keyframes), 2)) * 0.5
    lat, lon, _ = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], 0.0, *vars(origin).values())
    backend = OnlineBackEnd(gps_origin=origin)
    for n in feed_keyframes(backend, g):
        for f in np.flatnonzero(fix_keyframes == n):
            backend.add_gps(n, lat[f], lon[f], 0.5)
    online = backend.estimate()
    # a planar robot's fixes are taken at the origin's altitude (`OnlineBackEnd.add_gps`)
    alt = np.full(len(lat), origin.alt_m)
    gps, _ = GpsMeasurements.from_geodetic(fix_keyframes, lat, lon, 0.5, alt, origin=origin)
    batch = solve(backend.graph(), gps=gps).poses
    assert np.abs(online - batch).max() < 1e-9
    # the final (exact) estimate recomputes the joint heading correction: the batch's too
    assert np.abs(backend.estimate(exact=True) - batch).max() < 1e-9
    assert np.sqrt(np.mean(np.sum((online[:, :2] - truth[:, :2]) ** 2, axis=1))) < 1.0


NO_GATE = GpsOptions(gate_chi2=None)


def test_with_gps_every_estimate_is_the_batch_gps_solve_without_refactorising_each_time():
    import pymap3d

    from linslam.gps import GeodeticOrigin

    origin = GeodeticOrigin(47.3769, 8.5417, 408.0)
    sample = synthetic_graph(200, seed=22, noise=True, max_loops=50)
    g, truth = sample.graph, sample.true_poses
    fix_keyframes = np.arange(0, g.num_nodes, 4)
    rng = np.random.default_rng(1)
    enu = truth[fix_keyframes, :2] + rng.normal(size=(len(fix_keyframes), 2)) * 0.5
    spoiled = rng.choice(len(fix_keyframes), 4, replace=False)
    enu[spoiled] += 30.0  # multipath, claimed 0.5 m: the gate must leave them out
    lat, lon, _ = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], 0.0, *vars(origin).values())
    # joint_growth=0: the joint heading correction at every solve, so that every estimate
    # is exact (between recomputations it is carried, as without GPS)
    backend = OnlineBackEnd(gps_origin=origin, joint_growth=0.0)
    checked = changed = constraints = 0
    for n in feed_keyframes(backend, g):
        for f in np.flatnonzero(fix_keyframes == n):
            backend.add_gps(n, lat[f], lon[f], 0.5)
        # a keyframe that brings a fix or a closure needs a solve; one that only extends
        # the chain does not
        changed += n > 1 and (n in fix_keyframes or backend.num_constraints > constraints + 1)
        constraints = backend.num_constraints
        online = backend.estimate()
        if n % 40 == 39:
            # The online gate starts from its last verdicts and stops where they hold (every
            # fix admitted passes, every one left out fails, unless fewer than two would
            # pass: then all are kept); the estimate is the batch solve with the fixes it
            # admitted.
            gps, rejected = backend.gps_measurements(), backend.gps_rejected
            batch = solve(backend.graph(), gps=gps.subset(~rejected), gps_options=NO_GATE)
            assert np.abs(online - batch.poses).max() < 1e-8, n
            fails = gps.chi2_of(online) > GpsOptions().gate_chi2
            assert np.array_equal(fails if np.sum(~fails) >= 2 else fails & False, rejected), n
            checked += 1
    assert checked == 5
    assert set(np.flatnonzero(backend.gps_rejected)) >= set(spoiled.tolist())
    stats = backend.gps_stats
    # Incremental: solves (two stages per round of the gate) only where something beyond the
    # chain arrived, PCG warm-started on kept factors, refactorised a small fraction of times.
    assert changed <= stats.solves / 2 <= GpsOptions().gate_rounds * changed
    assert stats.refactorisations < stats.solves / 5


def test_with_gps_a_stalling_stale_factor_is_replaced_and_the_estimate_stays_exact(monkeypatch):
    import linslam.online.chain as chain

    monkeypatch.setattr(chain, "MAX_ITERATIONS", 10**6)  # never refactor for slowness
    monkeypatch.setattr(chain, "STALL_ITERATIONS", 2)  # but give up after 2 iterations
    sample = synthetic_graph(80, seed=23, noise=True, max_loops=20)
    g = sample.graph
    backend = OnlineBackEnd(gps_origin=None)
    rng = np.random.default_rng(2)
    for n in feed_keyframes(backend, g):
        if n % 5 == 0:  # fixes around a point near Zurich, 1e-4 deg ≈ 10 m of scatter
            lat, lon = 47.3769 + 1e-4 * rng.normal(), 8.5417 + 1e-4 * rng.normal()
            backend.add_gps(n, lat, lon, 5.0)
        backend.estimate()
    batch = solve(backend.graph(), gps=backend.gps_measurements())
    assert np.abs(backend.estimate() - batch.poses).max() < 1e-8
    assert backend.gps_stats.refactorisations > 3  # the stalls were caught
