"""The grown Laplacian solver against dense linear algebra: chain, low-rank terms, corrections."""

import numpy as np
import pytest

from linslam.errors import SolverError
from linslam.online.growing import GrowingLaplacian


def random_spd(rng, d: int) -> np.ndarray:
    A = rng.normal(size=(d, d))
    return A @ A.T + 0.5 * np.eye(d)


def dense_laplacian(n: int, edges, d: int) -> np.ndarray:
    """`Σ B_eᵀ W_e B_e` over nodes 1..n-1 (node 0 anchored), dense."""
    A = np.zeros((n * d, n * d))
    for i, k, W in edges:
        for a, b, sign in ((i, i, 1), (k, k, 1), (i, k, -1), (k, i, -1)):
            A[a * d : a * d + d, b * d : b * d + d] += sign * W
    return A[d:, d:]


def dense_solve(n: int, edges, d: int, b: np.ndarray) -> np.ndarray:
    x = np.zeros((n, d, b.shape[2]))
    x[1:] = np.linalg.solve(dense_laplacian(n, edges, d), b[1:].reshape((n - 1) * d, -1)).reshape(
        n - 1, d, -1
    )
    return x


@pytest.mark.parametrize("d", [1, 2])
def test_chain_low_rank_terms_and_corrections_solve_exactly(d):
    rng = np.random.default_rng(d)
    solver = GrowingLaplacian(d, "test", max_extra=30)
    edges = []  # (i, k, W) of the system as it should be
    n = 12
    for j in range(1, n):
        edges.append((j - 1, j, random_spd(rng, d)))
    for _ in range(6):
        i, k = rng.choice(n, 2, replace=False)
        edges.append((int(i), int(k), random_spd(rng, d)))
    ei = np.array([e[0] for e in edges])
    ek = np.array([e[1] for e in edges])
    W = np.array([e[2] for e in edges])
    chain_winv = np.concatenate([np.eye(d)[None], np.linalg.inv(W[: n - 1])])
    solver.rebuild(n, ei, ek, W, chain_winv)

    def check(n_now: int) -> None:
        b = rng.normal(size=(n_now, d, 2))
        x = solver.solve(b)
        assert np.abs(x - dense_solve(n_now, edges, d, b)).max() < 1e-9

    check(n)
    # A pendant chain: three nodes, each by its edge to the previous one.
    for j in range(n, n + 3):
        W_j = random_spd(rng, d)
        edges.append((j - 1, j, W_j))
        solver.add_node(np.linalg.inv(W_j))
    n += 3
    check(n)
    # Loop closures as low-rank terms: one within the chain (its columns vanish on the
    # factor's nodes, no factor solve), one from the factor to the chain, one in the factor.
    for i, k in ((n - 3, n - 1), (2, n - 1), (5, 9)):
        W_e = random_spd(rng, d)
        edges.append((i, k, W_e))
        term = solver.add_extra(i, k, np.linalg.inv(W_e))
        check(n)
    # A new weight for the last low-rank term: only the small matrix changes.
    W_new = random_spd(rng, d)
    edges[-1] = (5, 9, W_new)
    solver.set_winv(term, np.linalg.inv(W_new))
    check(n)
    # A correction to an edge inside the factor: symmetric and indefinite.
    i, k, W_old = edges[3]
    delta = random_spd(rng, d) - random_spd(rng, d)
    edges[3] = (i, k, W_old + delta)
    solver.add_extra(i, k, np.linalg.inv(delta), correction=True)
    check(n)
    # More chain after the low-rank terms: their columns extend exactly.
    W_j = random_spd(rng, d)
    edges.append((n - 1, n, W_j))
    solver.add_node(np.linalg.inv(W_j))
    check(n + 1)


def test_reweight_drops_the_corrections_and_keeps_the_other_terms():
    rng = np.random.default_rng(5)
    d, n = 2, 8
    edges = [(j - 1, j, random_spd(rng, d)) for j in range(1, n)] + [(0, 4, random_spd(rng, d))]
    ei, ek = np.array([e[0] for e in edges]), np.array([e[1] for e in edges])
    W = np.array([e[2] for e in edges])
    solver = GrowingLaplacian(d, "test", max_extra=10)
    solver.rebuild(n, ei, ek, W, np.concatenate([np.eye(d)[None], np.linalg.inv(W[: n - 1])]))
    W_loop = random_spd(rng, d)
    solver.add_extra(2, 7, np.linalg.inv(W_loop), edge=len(edges))
    solver.add_extra(1, 2, np.linalg.inv(np.diag([1.0, -0.5])), edge=1, correction=True)
    edges.append((2, 7, W_loop))
    # Every weight anew (the corrections' are now inside the factor's values).
    W_all = np.array([random_spd(rng, d) for _ in edges])
    edges = [(i, k, W_all[e]) for e, (i, k, _) in enumerate(edges)]
    W_inv = np.linalg.inv(W_all)
    solver.reweight(W_all, np.concatenate([np.eye(d)[None], W_inv[: n - 1]]), W_inv)
    assert solver.num_extra == 1 and solver.extra_edge == [len(edges) - 1]
    b = rng.normal(size=(n, d, 1))
    assert np.abs(solver.solve(b) - dense_solve(n, edges, d, b)).max() < 1e-9


def test_a_singular_update_is_a_clear_error():
    d, n = 1, 4
    edges = [(j - 1, j, np.eye(1)) for j in range(1, n)]
    ei, ek = np.array([e[0] for e in edges]), np.array([e[1] for e in edges])
    W = np.array([e[2] for e in edges])
    solver = GrowingLaplacian(d, "heading", max_extra=4)
    solver.rebuild(n, ei, ek, W, np.concatenate([np.eye(1)[None], W]))
    # Removing an edge of the tree (a correction of -W) disconnects the graph.
    solver.add_extra(1, 2, -np.eye(1), correction=True)
    with pytest.raises(SolverError, match="heading system became singular"):
        solver.solve(np.ones((n, d, 1)))


@pytest.mark.parametrize("where", ["chain", "term"])
def test_a_non_finite_solution_is_a_clear_error(where):
    d, n = 2, 5
    edges = [(j - 1, j, np.eye(d)) for j in range(1, n)]
    ei, ek = np.array([e[0] for e in edges]), np.array([e[1] for e in edges])
    W = np.array([e[2] for e in edges])
    solver = GrowingLaplacian(d, "position", max_extra=4)
    solver.rebuild(n, ei, ek, W, np.concatenate([np.eye(d)[None], W]))
    if where == "chain":  # a keyframe whose odometry weight is not finite
        solver.add_node(np.full((d, d), np.inf))
        n += 1
    else:  # a low-rank term whose weight is not finite
        solver.add_extra(0, 3, np.full((d, d), np.nan))
    with pytest.raises(SolverError, match="position system gave a non-finite solution"):
        solver.solve(np.ones((n, d, 1)))
