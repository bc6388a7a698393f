"""Sparse Cholesky: every ordering gives the same answer, records count the factor, the
seed's Schur-complement solve equals the full normal equations, and memory runs out in one line."""

import numpy as np
import pytest
import scipy.sparse as sp

from linslam import SolverError, solve
from linslam.similarity import build_similarity_system, solve_shape
from linslam.sparse import SparseCholesky, nested_dissection, recorded_factorizations
from linslam.structure import grow_spanning_tree, merge_coincident
from linslam.synthetic import world_graph


def grid_laplacian(side: int, rng) -> sp.csc_matrix:
    """A weighted 2D grid Laplacian plus a diagonal: SPD, with real fill to reduce."""
    n = side * side
    idx = np.arange(n).reshape(side, side)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1].ravel()])
    k = np.concatenate([idx[:, 1:].ravel(), idx[1:].ravel()])
    w = rng.uniform(0.5, 2.0, len(i))
    A = sp.coo_matrix((w, (i, k)), shape=(n, n))
    A = A + A.T
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel() + 0.1) - A).tocsc()


@pytest.mark.parametrize("ordering", ["amd", "metis", "best", "given"])
def test_every_ordering_solves_the_same_system(ordering):
    rng = np.random.default_rng(0)
    A = grid_laplacian(30, rng)
    b = rng.normal(size=A.shape[0])
    lower = sp.tril(A).tocoo()
    chosen = rng.permutation(A.shape[0]) if ordering == "given" else ordering
    factor = SparseCholesky(lower.row, lower.col, lower.data, A.shape[0], "test", ordering=chosen)
    x = factor.solve(b)
    assert np.abs(A @ x - b).max() < 2e-14 * np.abs(b).max()  # measured 5.4e-15 and 6.7e-15


def test_nested_dissection_is_a_permutation_that_keeps_blocks_together():
    A = grid_laplacian(12, np.random.default_rng(1))
    H = sp.kron(A, np.ones((2, 2))).tocoo()  # 2x2 blocks per node, as positions are
    lower = H.row >= H.col
    perm = nested_dissection(H.row[lower], H.col[lower], H.shape[0], block=2)
    assert np.array_equal(np.sort(perm), np.arange(H.shape[0]))
    assert np.all(perm[1::2] == perm[0::2] + 1) and np.all(perm[0::2] % 2 == 0)


def test_records_count_the_factor_and_leave_it_usable():
    rng = np.random.default_rng(2)
    A = grid_laplacian(40, rng)
    lower = sp.tril(A).tocoo()
    b = rng.normal(size=A.shape[0])
    with recorded_factorizations() as records:
        amd = SparseCholesky(lower.row, lower.col, lower.data, A.shape[0], "amd")
        metis = SparseCholesky(
            lower.row, lower.col, lower.data, A.shape[0], "metis", ordering="metis"
        )
    SparseCholesky(lower.row, lower.col, lower.data, A.shape[0], "outside")
    assert [r.what for r in records] == ["amd", "metis"]
    for record in records:
        # A grid's factor fills in: nnz(L) exceeds the lower triangle's but stays ≪ n²/2.
        assert lower.nnz < record.nnz_factor < A.shape[0] ** 2 / 20
        assert record.analysis_seconds >= 0 and record.counting_seconds >= 0
    # Nested dissection fills less than AMD on a square grid (1600 nodes: 36.4k against 37.4k).
    assert records[1].nnz_factor < records[0].nnz_factor
    for factor in (amd, metis):
        assert np.abs(A @ factor.solve(b) - b).max() < 2e-14 * np.abs(b).max()


def full_normal_solve(system):
    """The seed's system solved over positions and virtual nodes together (the reference)."""
    G = system.num_groups
    L = system.L.tocsc()
    free = np.ones(2 * G, dtype=bool)
    free[[0, 2]] = False
    A = L[:, free]
    AhW = A.conj().T.multiply(system.weight[None, :]).tocsr()
    lower = sp.tril((AhW @ A).tocoo()).tocoo()
    factor = SparseCholesky(lower.row, lower.col, lower.data, lower.shape[0], "full")
    p = np.zeros(2 * G, dtype=complex)
    p[free] = factor.solve(-(AhW @ L[:, 2].toarray().ravel()))
    p[2] = 1.0
    return p[0::2]


# Measured, relative to the largest position: default 9.3e-11 (AMD) and 7.7e-11 (METIS),
# grid 5.2e-12 and 2.2e-12 (the conditioning of the seed's system, not the elimination).
@pytest.mark.parametrize(("world", "tolerance"), [("default", 3e-10), ("grid", 2e-11)])
def test_eliminating_the_virtual_nodes_gives_the_full_solution(world, tolerance):
    sample = world_graph(world, 1500, seed=3, noise=True)
    graph = sample.graph
    reduced = merge_coincident(graph, grow_spanning_tree(graph))
    system = build_similarity_system(reduced, graph.node_ids)
    reference = full_normal_solve(system)
    for ordering in ("amd", "metis"):
        phi = solve_shape(system, ordering)
        assert np.abs(phi - reference).max() < tolerance * np.abs(reference).max()


def test_running_out_of_memory_is_one_line(monkeypatch):
    import cvxopt.cholmod

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(cvxopt.cholmod, "numeric", no_memory)
    A = grid_laplacian(5, np.random.default_rng(3))
    lower = sp.tril(A).tocoo()
    with pytest.raises(SolverError) as error:
        SparseCholesky(lower.row, lower.col, lower.data, A.shape[0], "position")
    message = str(error.value)
    assert "out of memory factoring the position system (25 unknowns" in message
    assert "\n" not in message


def test_the_row_by_row_schur_assembly_equals_the_sparse_products():
    from dataclasses import replace

    from linslam.similarity import Triangles, schur_normal_matrix
    from linslam.synthetic import synthetic_graph

    graph = synthetic_graph(600, seed=4, noise=True, parallel_edges=20, loop_radius_m=2.0).graph
    reduced = merge_coincident(graph, grow_spanning_tree(graph))
    rng = np.random.default_rng(0)
    ijk = np.array([rng.choice(reduced.num_groups, 3, replace=False) for _ in range(50)])
    omega = rng.normal(size=50) + 1j * rng.normal(size=50)
    triangles = Triangles(ijk[:, 0], ijk[:, 1], ijk[:, 2], omega, rng.uniform(0.5, 2.0, 50))
    system = build_similarity_system(reduced, graph.node_ids, triangles)
    G = system.num_groups

    def dense(triplets):
        r, c, v = triplets
        assert np.all(r >= c)
        return sp.coo_matrix((v, (r, c)), shape=(G, G)).toarray()

    fast = dense(schur_normal_matrix(system))
    generic = dense(schur_normal_matrix(replace(system, canonical=False)))
    assert np.abs(fast - generic).max() < 1e-14 * np.abs(generic).max()  # measured 2.5e-15


def test_block_systems_written_in_place_give_a_fresh_factors_steps():
    """The pose and position systems refactor by writing their values in place
    (`ccs_ordered`): the same steps as a new factorisation of the new values."""
    from linslam.pose_system import PosePattern, PositionPattern

    graph = world_graph("grid", 600, seed=1, noise=True).graph
    rng = np.random.default_rng(4)
    m = graph.num_edges
    phi, a, e = rng.normal(size=m), rng.normal(size=(m, 2)), rng.normal(size=(m, 3))
    W = np.broadcast_to(np.eye(2), (m, 2, 2)).copy()
    d = rng.normal(size=(m, 2))
    shared, shared_position = PosePattern(graph, 0), PositionPattern(graph, 0)
    for turn in (0.0, 0.5):  # the second factorisation updates the values in place
        values, g = shared.assemble(phi + turn, a, graph.information, e)
        ours = shared.factor(values, np.zeros(shared.num_free), "test").solve(g)
        fresh = PosePattern(graph, 0)
        values, g = fresh.assemble(phi + turn, a, graph.information, e)
        theirs = fresh.factor(values, np.zeros(fresh.num_free), "test").solve(g)
        assert np.abs(ours - theirs).max() < 6e-14 * np.abs(theirs).max()  # measured 0 (same)
        weights = W + turn * np.eye(2)[::-1]
        ours = shared_position.solve(weights, d)
        theirs = PositionPattern(graph, 0).solve(weights, d)
        assert np.abs(ours - theirs).max() < 6e-14 * np.abs(theirs).max()


def test_isotropic_weights_keep_the_position_factor(monkeypatch):
    """With information a multiple of I the position weights do not depend on the headings:
    a shared pattern solves new headings on its first factor, exactly as a fresh one."""
    from linslam.pose_system import PositionPattern
    from linslam.refine import linear_positions
    from linslam.sparse import SparseCholesky

    graph = world_graph("grid", 500, seed=2, noise=True).graph  # isotropic information
    calls = []
    original = SparseCholesky.update_values
    monkeypatch.setattr(
        SparseCholesky, "update_values", lambda self, v: calls.append(1) or original(self, v)
    )
    shared = PositionPattern(graph, 0)
    rng = np.random.default_rng(5)
    for _ in range(3):
        theta = rng.uniform(-np.pi, np.pi, graph.num_nodes)
        xy = linear_positions(graph, theta, 0, pattern=shared)
        assert np.array_equal(xy, linear_positions(graph, theta, 0))  # bit for bit
    assert calls == []


@pytest.mark.parametrize("simplicial", [True, False, "auto"])
def test_every_factor_type_solves_the_same_system(simplicial):
    rng = np.random.default_rng(6)
    A = grid_laplacian(30, rng)
    b = rng.normal(size=A.shape[0])
    lower = sp.tril(A).tocoo()
    factor = SparseCholesky(
        lower.row, lower.col, lower.data, A.shape[0], "test", simplicial=simplicial
    )
    x = factor.solve(b)
    assert np.abs(A @ x - b).max() < 2e-14 * np.abs(b).max()  # as above: round-off


def test_isotropic_positions_solve_the_block_system_on_the_keyframe_laplacian():
    """Weights `w I` make the 2N position system the weighted Laplacian ⊗ I₂: x and y are
    solved on one N-1 factor, the same minimiser as the 2x2-block system to round-off."""
    from linslam.pose_system import PositionPattern
    from linslam.sparse import recorded_factorizations

    graph = world_graph("grid", 600, seed=3, noise=True).graph
    rng = np.random.default_rng(7)
    m = graph.num_edges
    w = rng.uniform(0.5, 20.0, m)  # per-constraint, isotropic
    W = w[:, None, None] * np.eye(2)
    d = rng.normal(size=(m, 2))
    with recorded_factorizations() as records:
        ours = PositionPattern(graph, 0).solve(W, d)
    assert [(r.what, r.size) for r in records] == [("position (isotropic)", graph.num_nodes - 1)]
    # A prior of weight 0 is the same system, solved on the 2x2 blocks.
    theirs = PositionPattern(graph, 0).solve(W, d, np.array([2]), np.zeros(1), np.zeros(1))
    assert np.abs(ours - theirs).max() < 1e-13 * np.abs(theirs).max()  # measured 2.6e-14


def test_positions_in_the_heading_ratio_are_solved_on_the_heading_factor():
    """Translation information `c` times the heading precision on every constraint makes the
    isotropic position Laplacian the heading Laplacian times `c`: solved on the heading
    factor (no factorisation of its own), the answer of a factorisation of its own to
    round-off; weights out of that ratio on one constraint get their own factor."""
    from linslam.pose_system import BlockLayout, PositionPattern, keyframe_order
    from linslam.unwrapping import HeadingLaplacian

    graph = world_graph("grid", 600, seed=3, noise=True).graph
    order = keyframe_order(graph, 0)
    layout = BlockLayout(graph, 0, 1)
    heading = HeadingLaplacian(graph, 0, order, layout)
    rng = np.random.default_rng(8)
    d = rng.normal(size=(graph.num_edges, 2))
    for c in (0.04, 1.0 / 3.0):  # the grid family's ratio, and another
        w = c * heading.weight
        W = w[:, None, None] * np.eye(2)
        with recorded_factorizations() as records:
            shared = PositionPattern(graph, 0, order, layout, (heading.weight, heading.factor))
            ours = shared.solve(W, d)
        assert records == []
        theirs = PositionPattern(graph, 0, order, layout).solve(W, d)
        # Measured 1.3e-14 and 3.7e-14 relative.
        assert np.abs(ours - theirs).max() < 1e-13 * np.abs(theirs).max()
        w[7] *= 1.0 + 1e-12  # out of the ratio: its own factor, exactly as without sharing
        W = w[:, None, None] * np.eye(2)
        with recorded_factorizations() as records:
            ours = PositionPattern(graph, 0, order, layout, (heading.weight, heading.factor))
            ours = ours.solve(W, d)
        assert [r.what for r in records] == ["position (isotropic)"]
        assert np.array_equal(ours, PositionPattern(graph, 0, order, layout).solve(W, d))
    # The linear stage shares it: on the grid family no position system is factored.
    with recorded_factorizations() as records:
        solve(graph, refine="linear")
    factored = [r.what for r in records]
    assert "heading" in factored and not any(w.startswith("position") for w in factored)
