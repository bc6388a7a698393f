"""The seed's distributed iteration (appendix) against the centralised solve `solve_shape`."""

from __future__ import annotations

import numpy as np
import pytest

from linslam.distributed import NodeNetwork, distributed_shape_solver, solve_shape_distributed
from linslam.errors import InputError, SolverError
from linslam.similarity import SimilaritySystem, Triangles, build_similarity_system, solve_shape
from linslam.structure import ReducedGraph, grow_spanning_tree, merge_coincident
from linslam.synthetic import synthetic_graph


def _system(
    n: int, seed: int, noise: bool, with_triangles: bool = False
) -> tuple[SimilaritySystem, ReducedGraph]:
    sample = synthetic_graph(n, seed=seed, noise=noise)
    graph = sample.graph
    reduced = merge_coincident(graph, grow_spanning_tree(graph))
    triangles = None
    if with_triangles:
        # Exact GPS-like triangles among sets, from the true positions of their first members.
        rng = np.random.default_rng(seed)
        xy = sample.true_poses[reduced.first_member, :2]
        P = xy[:, 0] + 1j * xy[:, 1]
        ijk = np.array([rng.choice(reduced.num_groups, 3, replace=False) for _ in range(8)])
        i, j, k = ijk.T
        omega = (P[k] - P[i]) / (P[j] - P[i])
        triangles = Triangles(i, j, k, omega, np.full(len(i), 100.0))
    return build_similarity_system(reduced, graph.node_ids, triangles), reduced


def _relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize(
    ("n", "seed", "noise"), [(20, 0, False), (30, 1, True), (80, 3, False), (80, 5, True)]
)
def test_momentum_converges_to_the_centralised_solution(n: int, seed: int, noise: bool):
    system, reduced = _system(n, seed, noise)
    assert reduced.coincident_sets(), "the test graph should have coincident sets (§2.3)"
    result = solve_shape_distributed(system, tol=1e-8, method="momentum")
    assert result.converged
    assert _relative_difference(result.phi, solve_shape(system)) < 1e-6
    assert result.message_rounds == 2 * result.iterations


@pytest.mark.parametrize(("n", "seed", "noise"), [(6, 0, False), (8, 1, True), (10, 1, True)])
def test_seed_plain_iteration_converges_to_the_centralised_solution(n: int, seed: int, noise: bool):
    system, _ = _system(n, seed, noise)
    result = solve_shape_distributed(system, tol=1e-9, method="seed", max_iterations=200_000)
    assert result.converged
    assert result.message_rounds == result.iterations
    assert _relative_difference(result.phi, solve_shape(system)) < 1e-6


def test_jacobi_scaling_converges_in_fewer_rounds_than_the_seed_form():
    system, _ = _system(8, 1, True)
    plain = solve_shape_distributed(system, tol=1e-9, method="seed", max_iterations=200_000)
    scaled = solve_shape_distributed(system, tol=1e-9, method="jacobi", max_iterations=200_000)
    assert scaled.converged and plain.converged
    assert _relative_difference(scaled.phi, solve_shape(system)) < 1e-6
    assert scaled.iterations < plain.iterations


def test_momentum_converges_with_gps_triangle_rows():
    system, _ = _system(30, 2, False, with_triangles=True)
    result = solve_shape_distributed(system, tol=1e-8, method="momentum")
    assert _relative_difference(result.phi, solve_shape(system)) < 1e-6


def test_a_perturbed_estimate_reaches_only_its_out_neighbours_auxiliaries():
    system, _ = _system(40, 3, True, with_triangles=True)
    net = NodeNetwork(system)
    rng = np.random.default_rng(1)
    p = rng.normal(size=2 * net.num_groups) + 1j * rng.normal(size=2 * net.num_groups)
    for node in (3, 17, net.num_groups - 1):
        bumped = p.copy()
        bumped[2 * node : 2 * node + 2] += 1.0 + 0.5j
        changed_rows = np.flatnonzero(net.gather(bumped) != net.gather(p))
        owners = set(net.row_owner[changed_rows].tolist())
        assert owners, "a node's estimate must reach some auxiliary"
        assert owners <= set(net.out_neighbours(node).tolist()) | {node}


def test_an_auxiliary_reaches_only_the_updates_of_its_owners_in_neighbours():
    system, _ = _system(40, 3, True, with_triangles=True)
    net = NodeNetwork(system)
    zeta = net.gather(net.initial_estimate())
    for node in (2, 11, 25):
        bumped = zeta.copy()
        bumped[net.row_owner == node] += 1.0
        changed = np.flatnonzero(net.scatter(bumped) != net.scatter(zeta))
        assert set((changed // 2).tolist()) <= set(net.in_neighbours(node).tolist()) | {node}


def test_neighbours_follow_the_constraints_at_both_ends():
    system, reduced = _system(20, 3, False)
    net = NodeNetwork(system)
    inter = reduced.inter
    for a, b in zip(reduced.edge_a[inter], reduced.edge_b[inter], strict=True):
        assert b in net.in_neighbours(a) and a in net.in_neighbours(b)
        assert b in net.out_neighbours(a) and a in net.out_neighbours(b)


def test_the_seed_round_lags_one_step_so_its_stability_bound_is_one_over_lambda_max():
    # Undelayed gradient descent is stable up to ε λ_max < 2; the seed's round, whose
    # gradient is one round old, only up to ε λ_max < 1 (module docstring).
    system, _ = _system(8, 1, True)
    net = NodeNetwork(system)
    B = net.B[:, net.free].toarray()
    lam_max = float(np.linalg.eigvalsh(B.conj().T @ B)[-1])
    stable = solve_shape_distributed(system, step=0.95 / lam_max, tol=1e-9, max_iterations=200_000)
    assert _relative_difference(stable.phi, solve_shape(system)) < 1e-6
    with pytest.raises(SolverError, match="diverged"):
        solve_shape_distributed(system, step=1.3 / lam_max, max_iterations=200_000)


def test_the_iteration_is_deterministic():
    system, _ = _system(20, 3, True)
    first = solve_shape_distributed(system, tol=1e-8, method="momentum")
    second = solve_shape_distributed(system, tol=1e-8, method="momentum")
    assert first.iterations == second.iterations
    np.testing.assert_array_equal(first.phi, second.phi)


def test_running_out_of_iterations_is_reported_not_hidden():
    system, _ = _system(20, 3, True)
    result = solve_shape_distributed(system, method="seed", max_iterations=500)
    assert not result.converged
    assert result.iterations == 500
    assert result.estimated_error > 1e-10


@pytest.mark.parametrize(
    "options",
    [{"method": "cg"}, {"tol": 0.0}, {"tol": float("nan")}, {"step": -1.0}, {"max_iterations": 0}],
)
def test_bad_options_are_refused(options: dict):
    system, _ = _system(6, 0, False)
    with pytest.raises(InputError):
        solve_shape_distributed(system, **options)


def test_the_drop_in_shape_solver_matches_solve_shape_and_refuses_to_stop_short():
    system, _ = _system(20, 0, True)
    phi = distributed_shape_solver()(system)
    assert _relative_difference(phi, solve_shape(system)) < 1e-6
    with pytest.raises(SolverError, match="did not converge"):
        distributed_shape_solver(method="seed", max_iterations=300)(system)


def test_the_distributed_iteration_plugs_into_the_whole_solve():
    from linslam import solve
    from linslam.distributed import distributed_shape_solver
    from linslam.synthetic import synthetic_graph

    sample = synthetic_graph(40, seed=11, noise=True)
    direct = solve(sample.graph, refine="none")
    iterative = solve(
        sample.graph, refine="none", shape_solver=distributed_shape_solver("momentum", tol=1e-10)
    )
    scale = np.abs(direct.poses[:, :2]).max()
    assert np.abs(iterative.poses[:, :2] - direct.poses[:, :2]).max() < 1e-6 * scale
