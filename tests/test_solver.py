"""The batch solver: exact on noise-free graphs, invariant where it must be, clear on bad graphs."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from linslam import SE2, GraphError, InputError, PoseGraph, chi2, solve
from linslam.graph import EdgeKind
from linslam.headings import kabsch_rotation_2d, registration_sums
from linslam.refine import express_in_frame_of
from linslam.scale import (
    cubic_real_roots,
    quartic_coefficients,
    scale_closed_form,
    scale_from_quartic,
)
from linslam.se2 import align_batch, between_batch, wrap_angle
from linslam.solver import solve_seed
from linslam.synthetic import graph_from_trajectory, random_trajectory, synthetic_graph


def pose_errors(estimate, truth):
    """Largest position error relative to the trajectory's extent, and largest heading error."""
    truth = express_in_frame_of(truth, 0)
    extent = np.ptp(truth[:, :2], axis=0).max()
    position = np.abs(estimate[:, :2] - truth[:, :2]).max() / extent
    heading = np.abs(wrap_angle(estimate[:, 2] - truth[:, 2])).max()
    return position, heading


# --- exact answers on noise-free graphs (refine=none: the seed alone) ----------------------


@pytest.mark.parametrize(
    "options",
    [
        {},  # odometry + loop closures, with in-place spins
        {"parallel_edges": 25},  # parallel constraints
        {"node_ids": np.random.default_rng(5).permutation(300) * 3 + 7},  # ids not a chain
        {"loop_radius_m": 0.0},  # a bare odometry chain
    ],
    ids=["loops-and-spins", "parallel-edges", "ids-not-a-chain", "chain-only"],
)
def test_noise_free_graph_is_recovered_exactly_by_the_seed(options):
    sample = synthetic_graph(300, seed=1, **options)
    solution = solve(sample.graph, refine="none")
    position, heading = pose_errors(solution.poses, sample.true_poses)
    assert position < 1e-8 and heading < 1e-8


def test_in_place_spins_make_coincident_sets_of_three_or_more():
    sample = synthetic_graph(300, seed=1)
    solution = solve(sample.graph, refine="none")
    sizes = [len(s) for s in solution.coincident_sets]
    assert max(sizes) >= 3 and len(sizes) >= 5
    # Every member of a set sits where the truth has it, heading included.
    assert pose_errors(solution.poses, sample.true_poses)[1] < 1e-8


def test_the_whole_graph_turning_in_place_is_one_coincident_set():
    truth = np.zeros((6, 3))
    truth[:, 2] = np.linspace(0, 5, 6)
    graph = graph_from_trajectory(truth, np.random.default_rng(0), loop_gap=2, loop_radius_m=1)
    solution = solve(graph, refine="none")
    assert [len(s) for s in solution.coincident_sets] == [6]
    assert np.allclose(solution.poses[:, :2], 0.0)
    assert np.allclose(wrap_angle(solution.poses[:, 2] - truth[:, 2]), 0.0, atol=1e-9)


@pytest.mark.parametrize("refine", ["linear", "gauss-newton"])
def test_refinement_keeps_noise_free_answers_exact(refine):
    sample = synthetic_graph(200, seed=2)
    solution = solve(sample.graph, refine=refine)
    position, heading = pose_errors(solution.poses, sample.true_poses)
    assert position < 1e-8 and heading < 1e-8
    assert [s.name for s in solution.stages][-1] == refine


def test_each_stage_lowers_chi2_on_noisy_data():
    sample = synthetic_graph(300, seed=4, noise=True, max_loops=100)
    chi = [stage.chi2 for stage in solve(sample.graph, refine="gauss-newton").stages]
    assert chi[0] > chi[1] >= chi[2]
    # The optimum of a consistent noisy graph has χ² near its degrees of freedom.
    g = sample.graph
    dof = 3 * g.num_edges - 3 * (g.num_nodes - 1)
    assert 0.5 * dof < chi[2] < 1.5 * dof


def test_result_is_in_the_first_keyframes_frame_unless_a_prior_is_given():
    sample = synthetic_graph(100, seed=6, noise=True)
    plain = solve(sample.graph)
    assert np.allclose(plain.poses[0], 0.0)
    prior = SE2.from_xy_theta(10.0, -3.0, 2.0)
    moved = solve(sample.graph, prior=prior)
    assert np.allclose(moved.poses, align_batch(plain.poses, prior), atol=1e-9)


# --- properties --------------------------------------------------------------------------


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    x=st.floats(-1e3, 1e3),
    y=st.floats(-1e3, 1e3),
    theta=st.floats(-np.pi, np.pi),
)
def test_moving_the_ground_truth_rigidly_changes_nothing_relative(seed, x, y, theta):
    rng = np.random.default_rng(seed)
    truth = random_trajectory(60, rng)
    moved = align_batch(truth, SE2.from_xy_theta(x, y, theta))
    graph_a = graph_from_trajectory(truth, np.random.default_rng(seed), noise=True)
    graph_b = graph_from_trajectory(moved, np.random.default_rng(seed), noise=True)
    a = solve(graph_a, refine="linear").poses
    b = solve(graph_b, refine="linear").poses
    rel_a = between_batch(a[:-1], a[1:])
    rel_b = between_batch(b[:-1], b[1:])
    assert np.allclose(rel_a[:, :2], rel_b[:, :2], atol=1e-6)
    assert np.allclose(wrap_angle(rel_a[:, 2] - rel_b[:, 2]), 0.0, atol=1e-8)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), refine=st.sampled_from(["none", "linear", "gauss-newton"]))
def test_permuting_the_edge_order_gives_the_same_answer(seed, refine):
    sample = synthetic_graph(80, seed=seed, noise=True, parallel_edges=5)
    g = sample.graph
    order = np.random.default_rng(seed).permutation(g.num_edges)
    ids = g.node_ids
    shuffled = PoseGraph.from_edges(
        ids,
        ids[g.edge_i[order]],
        ids[g.edge_k[order]],
        g.T_ik[order],
        information=g.information[order],
        kind=g.kind[order],
    )
    a = solve(g, refine=refine).poses
    b = solve(shuffled, refine=refine).poses
    # Only round-off may differ (sums in another order), amplified by the seed's conditioning.
    scale = max(1.0, np.abs(a[:, :2]).max())
    assert np.abs(a[:, :2] - b[:, :2]).max() < 1e-7 * scale
    assert np.abs(wrap_angle(a[:, 2] - b[:, 2])).max() < 1e-7


# --- the seed's pieces -------------------------------------------------------------------


def test_cubic_formula_matches_numpy_roots():
    rng = np.random.default_rng(0)
    for _ in range(200):
        c = rng.normal(size=4)
        expected = np.sort(np.roots(c)[np.abs(np.roots(c).imag) < 1e-9].real)
        got = np.sort(cubic_real_roots(*c))
        assert len(got) == len(expected)
        assert np.allclose(got, expected, atol=1e-7)


def test_quartic_scale_agrees_with_the_closed_form_in_x_squared():
    rng = np.random.default_rng(1)
    a = rng.normal(size=50) + 1j * rng.normal(size=50)
    rho = 3.0 * np.abs(a) * (1 + 0.1 * rng.normal(size=50))
    x = scale_from_quartic(quartic_coefficients(a, np.zeros_like(a), rho))
    assert x == pytest.approx(scale_closed_form(a, rho), rel=1e-10)


def test_quartic_scale_handles_an_affine_parametrisation():
    # With b != 0 the quartic is not even in x; its minimum is checked by brute force.
    rng = np.random.default_rng(2)
    a = rng.normal(size=30) + 1j * rng.normal(size=30)
    b = rng.normal(size=30) + 1j * rng.normal(size=30)
    rho = rng.uniform(1, 5, 30)
    coefficients = quartic_coefficients(a, b, rho)
    x = scale_from_quartic(coefficients)
    grid = np.linspace(-20, 20, 400_001)
    J = np.sum((np.abs(np.outer(grid, a) + b) ** 2 - rho**2) ** 2, axis=1)
    assert x == pytest.approx(grid[np.argmin(J)], abs=1e-3)
    assert np.polyval(coefficients, x) <= J.min() + 1e-9


def test_complex_registration_is_the_seeds_kabsch_with_the_reflection_fix():
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 20):  # one point or a collinear set: SVD alone could give a reflection
        theta = rng.uniform(-np.pi, np.pi)
        P = rng.normal(size=(n, 2))
        if n == 2:
            P[1] = 2.5 * P[0]
        c, s = np.cos(-theta), np.sin(-theta)
        Q = P @ np.array([[c, -s], [s, c]]).T + 0.01 * rng.normal(size=(n, 2))
        w = rng.uniform(0.5, 2, n)
        reference = kabsch_rotation_2d(P, Q, w)
        fast = np.angle(
            registration_sums(
                np.zeros(n, int), P[:, 0] + 1j * P[:, 1], Q[:, 0] + 1j * Q[:, 1], w, 1
            )
        )[0]
        assert abs(wrap_angle(reference - fast)) < 1e-9
        if n > 2:
            assert abs(wrap_angle(reference - theta)) < 0.05


def test_ratio_rows_keep_middle_members_exact_on_noise_free_spins():
    sample = synthetic_graph(200, seed=7)
    solution = solve(sample.graph, refine="none", lambda_ratio=1.0)
    assert pose_errors(solution.poses, sample.true_poses)[1] < 1e-8


def test_ratio_rows_matter_on_noisy_spins_and_a_moderate_lambda_helps():
    """§6.2's λ rows on noisy data, where λ changes the answer (noise-free, any λ is exact).

    Error: the middle members' headings relative to their set's first member, RMSE over the
    coincident sets of 12 noisy 200-keyframe graphs. Measured: 0.02647 rad at λ = 0, 0.02501
    at λ = 1 (5.5 % lower), 0.0420 at λ = 10 (the rows then outweigh the measurements). The
    seed's rows help little: a modest gain, and only near λ = 1.
    """

    def middle_heading_rmse(lambda_ratio: float) -> float:
        errors = []
        for seed in range(12):
            sample = synthetic_graph(200, seed=seed, noise=True)
            solution = solve(sample.graph, refine="none", lambda_ratio=lambda_ratio)
            for members in solution.coincident_sets:
                if len(members) > 2:
                    est = solution.poses[members, 2] - solution.poses[members[0], 2]
                    true = sample.true_poses[members, 2] - sample.true_poses[members[0], 2]
                    errors.extend(wrap_angle(est - true)[1:-1])
        return float(np.sqrt(np.mean(np.square(errors))))

    without, moderate, heavy = (middle_heading_rmse(lam) for lam in (0.0, 1.0, 10.0))
    assert moderate < 0.98 * without  # measured 0.945
    assert heavy > 1.3 * without  # measured 1.59


def test_explicit_eps_merges_more_keyframes():
    sample = synthetic_graph(200, seed=8)
    few = solve(sample.graph, refine="none").coincident_sets
    many = solve(sample.graph, refine="none", eps=1.5).coincident_sets
    assert sum(map(len, many)) > sum(map(len, few))


# --- graphs the method refuses ------------------------------------------------------------


def two_islands() -> PoseGraph:
    T = [[1, 0, 0]] * 4
    return PoseGraph.from_edges(None, [0, 1, 5, 6], [1, 2, 6, 7], T, variance=0.01)


def test_disconnected_graph_names_the_unreachable_keyframes():
    with pytest.raises(GraphError, match=r"not connected: 3 keyframes .*\(5, 6, 7\)") as error:
        solve(two_islands())
    assert error.value.nodes == (5, 6, 7)


def test_exactly_coincident_keyframes_without_eps_are_not_localizable():
    truth = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1.0], [2, 1, 1.0]])
    graph = graph_from_trajectory(truth, np.random.default_rng(0), loop_radius_m=0)
    with pytest.raises(GraphError, match=r"keyframes 2 coincide .* not localizable \(seed §2.4\)"):
        solve(graph, eps=0.0)
    solve(graph)  # the default eps merges them


def test_bad_options_are_input_errors():
    sample = synthetic_graph(20, seed=0)
    with pytest.raises(InputError, match="refine must be one of"):
        solve(sample.graph, refine="newton")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="eps must be"):
        solve(sample.graph, eps=-1.0)


def test_kinds_default_to_odometry_between_consecutive_keyframes():
    g = synthetic_graph(50, seed=0).graph
    consecutive = g.edge_k - g.edge_i == 1
    assert np.all(g.kind[consecutive] == EdgeKind.ODOMETRY)
    assert np.all(g.kind[~consecutive] == EdgeKind.LOOP)


def test_seed_result_chi2_is_zero_on_noise_free_data():
    sample = synthetic_graph(150, seed=9)
    assert chi2(sample.graph, solve_seed(sample.graph).poses) < 1e-12


# --- the polish: starts, stop reasons, degenerate input (issue 11) ------------------------


def test_a_polish_stuck_in_a_local_minimum_finds_out_and_takes_chained_odometry():
    from linslam.solver import polish
    from linslam.structure import grow_spanning_tree

    graph = synthetic_graph(200, seed=11, noise=True, max_loops=80).graph
    good = solve(graph, refine="gauss-newton")
    twisted = good.poses.copy()
    twisted[60:120, 2] = wrap_angle(twisted[60:120, 2] + np.pi)  # half a turn: a far basin
    poses, details = polish(graph, twisted, grow_spanning_tree(graph))
    assert not details["consistency"]["consistent"]  # measured: χ² 1.56e6 for 237 dof
    assert details["start"] == "odometry"
    assert chi2(graph, poses) == pytest.approx(good.chi2, rel=1e-9)
    assert details["starts"]["linear"]["chi2"] > 1e3 * good.chi2
    _, only = polish(graph, twisted, grow_spanning_tree(graph), other_starts=False)
    assert list(only["starts"]) == ["linear"]


def test_the_gauss_newton_stage_reports_its_start_iterations_and_stop_reason():
    sample = synthetic_graph(150, seed=12, noise=True, max_loops=50)
    stage = solve(sample.graph, refine="gauss-newton").stages[-1]
    assert stage.stop_reason == "converged" and 1 <= stage.iterations <= 10
    assert stage.details["start"] == "linear" and stage.details["consistency"]["consistent"]
    forced = solve(sample.graph, refine="gauss-newton", other_starts=True).stages[-1]
    assert set(forced.details["starts"]) == {"linear", "odometry"}
    assert forced.chi2 == pytest.approx(stage.chi2, rel=1e-9)


def test_overflowing_chi2_is_refused_in_one_line():
    T = [[1e300, 0.0, 0.0], [1e300, 0.0, 0.5], [-1e300, 1e300, 0.1]]
    graph = PoseGraph.from_edges(None, [0, 1, 2], [1, 2, 0], T, variance=1.0)
    with pytest.raises(InputError, match=r"up to 1\.41e\+300 m.*overflow double precision"):
        solve(graph)


def test_gps_fixes_at_keyframes_the_graph_lacks_are_one_clear_error():
    from linslam import GpsMeasurements

    graph = synthetic_graph(30, seed=0).graph
    gps = GpsMeasurements.from_fixes([3, 12, 30], [[0, 0], [5, 5], [9, 9]], 1.0)
    with pytest.raises(InputError, match=r"keyframe index 30, beyond the graph \(indices 0\.\.29"):
        solve(graph, gps=gps)


def test_normal_equations_from_rows_are_the_sparse_product():
    """Process 5's least squares builds `AᵀA` and `Aᵀb` from its rows' triplets (two or three
    entries a row, one unknown possibly twice): the same as the sparse product."""
    import scipy.sparse as sp

    from linslam.headings import normal_equations_from_rows

    rng = np.random.default_rng(8)
    size, num_rows = 40, 120
    per_row = rng.integers(1, 4, num_rows)
    row = np.repeat(np.arange(num_rows), per_row)
    col = rng.integers(0, size, len(row))  # repeats within a row happen
    val = rng.normal(size=len(row))
    rhs = rng.normal(size=num_rows)
    shuffle = rng.permutation(len(row))
    hi, lo, values, g = normal_equations_from_rows(
        row[shuffle], col[shuffle], val[shuffle], rhs, size
    )
    assert np.all(hi >= lo)
    A = sp.csr_matrix((val, (row, col)), shape=(num_rows, size)).toarray()
    lower = np.zeros((size, size))
    np.add.at(lower, (hi, lo), values)
    expected = A.T @ A
    assert np.abs(lower - np.tril(expected)).max() < 4e-16 * np.abs(expected).max()  # 1.3e-16
    assert np.abs(g - A.T @ rhs).max() < 4e-16 * np.abs(A.T @ rhs).max()  # measured 1.2e-16


def test_edge_errors_in_closed_form_are_the_composed_se2_errors():
    """χ²'s errors `R_mᵀ(R_iᵀ(p_k - p_i) - t_m)`, `wrap(θ_k - θ_i - θ_m)` are the composition
    `T_m⁻¹ (T_i⁻¹ T_k)` to round-off, headings near ±π included."""
    from linslam.cost import edge_errors

    graph = synthetic_graph(300, seed=4, noise=True).graph
    rng = np.random.default_rng(9)
    poses = np.column_stack(
        [rng.normal(size=(graph.num_nodes, 2)) * 50.0, rng.uniform(-10, 10, graph.num_nodes)]
    )
    poses[::7, 2] = np.pi - 1e-12
    composed = between_batch(graph.T_ik, between_batch(poses[graph.edge_i], poses[graph.edge_k]))
    ours = edge_errors(graph, poses)
    assert np.abs(ours[:, :2] - composed[:, :2]).max() < 3e-13  # measured 9.9e-14 m
    assert np.abs(wrap_angle(ours[:, 2] - composed[:, 2])).max() < 1e-14  # measured 3.6e-15
