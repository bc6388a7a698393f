"""Normal equations of linearised g2o errors over all poses, in one fixed sparsity pattern.

Every method that linearises g2o's error `e = (x, y, θ)` of `T_ik⁻¹ · T_i⁻¹ · T_k` around
some point — the joint heading correction of the linear stage, Levenberg-Marquardt — solves
`H δ = -g` with `H = Σ Jᵀ Ω J` and `g = Σ Jᵀ Ω e`. Both linearise the same way: with
`P = diag(R(φ), 1)`, `φ = -(θ_i + θ_m)`, the Jacobians are `J_k = P` and
`J_i = -P + u e₃ᵀ`, `u = (a, 0)` (`a`: how the translation error turns with `θ_i`), so
every block of `H` is the information rotated once, `Ω' = Pᵀ Ω P`, plus rank-one terms
in the heading:

    H_kk = Ω',  H_ii = Ω' - v e₃ᵀ - e₃ vᵀ + s e₃ e₃ᵀ,  H_ik = -Ω' + e₃ vᵀ,
    v = Pᵀ Ω u,  s = uᵀ Ω u,   g_k = Pᵀ Ω e,  g_i = -g_k + e₃ uᵀ Ω e,

computed elementwise over the edges. `PosePattern` holds the lower triangle of `H` over
the free unknowns as unique triplets in compressed-column order (3x3 blocks of the graph's
adjacency), built once per graph, so that every linearisation is assembled by a few
vectorised sums and factored on one symbolic analysis.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linslam.graph import PoseGraph
from linslam.sparse import SparseCholesky, amd_order

#: Relative deviation within which two weight vectors count as proportional (~50 ulp: each
#: weight is an inverted covariance, a few roundings from the information it came from).
PROPORTIONAL = 1e-14

#: Every entry of a 3x3 block: (row, column) pairs.
_FULL = tuple((r, c) for r in range(3) for c in range(3))


def _lower_entries(d: int) -> tuple[tuple[int, int], ...]:
    return tuple((r, c) for r in range(d) for c in range(r + 1))


def keyframe_order(graph: PoseGraph, anchor: int) -> NDArray[np.int_]:
    """A fill-reducing order (AMD) of the free keyframes, for every system on their graph.

    The heading Laplacian, the rotation synchronisation, the position system and the pose
    system of one graph (keyframe `anchor` held) all have the keyframes' adjacency as their
    pattern, in blocks of 1, 1, 2 and 3 unknowns: one ordering of that small graph, expanded
    per block (`expand_order`), spares each system its own analysis of a pattern 4-9x
    larger, at the same fill to within a fraction of a percent (docs/decisions.md).
    """
    n = graph.num_nodes
    if n <= 1:
        return np.zeros(0, dtype=np.int_)
    free = np.arange(n) - (np.arange(n) > anchor)
    free[anchor] = -1
    a, b = free[graph.edge_i], free[graph.edge_k]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    off = (lo >= 0) & (lo != hi)
    size = n - 1
    rows = np.concatenate([hi[off], np.arange(size)])
    cols = np.concatenate([lo[off], np.arange(size)])
    return amd_order(rows, cols, size)


def expand_order(order: NDArray[np.int_], d: int) -> NDArray[np.int_]:
    """The keyframe order for `d` unknowns per keyframe, each keyframe's kept together."""
    return (d * order[:, None] + np.arange(d, dtype=np.int_)).ravel()


class BlockLayout:
    """Unique lower-triangle triplets of a `d x d`-block matrix over a graph's keyframes.

    One block per keyframe and one per pair of keyframes joined by constraints (parallel
    constraints share it, stored at (larger index, smaller)); keyframe `anchor`'s unknowns
    removed (None: none). Triplets are in compressed-column order, so a factor's values can
    be replaced in place. Values come in as sums per keyframe (each entry of the lower
    triangle of a diagonal block, `lower_entries` order) and per pair (every entry).
    """

    def __init__(
        self, graph: PoseGraph, anchor: int | None, d: int, like: BlockLayout | None = None
    ):
        """`like`: a layout of the same graph and anchor (any `d`) whose pairs to reuse."""
        n = graph.num_nodes
        i, k = graph.edge_i, graph.edge_k
        self.graph, self.anchor = graph, anchor
        self.d = d
        self.lower_entries = _lower_entries(d)
        node_free = np.arange(n) - (0 if anchor is None else (np.arange(n) > anchor))
        if anchor is not None:
            node_free[anchor] = -1
        free_index = np.repeat(d * node_free, d) + np.tile(np.arange(d), n)
        free_index[np.repeat(node_free < 0, d)] = -1
        self.free_index = free_index
        self.free = free_index >= 0
        self.num_free = int(self.free.sum())
        if like is not None and like.graph is graph and like.anchor == anchor:
            pairs, self.edge_pair, self.k_is_hi = like._pairs, like.edge_pair, like.k_is_hi
        else:
            lo, hi = np.minimum(i, k), np.maximum(i, k)
            pairs, self.edge_pair = np.unique(lo.astype(np.int64) * n + hi, return_inverse=True)
            self.k_is_hi = k == hi
        self._pairs = pairs
        self.num_pairs = len(pairs)
        pair_lo, pair_hi = pairs // n, pairs % n
        free_nodes = np.flatnonzero(node_free >= 0)
        free_pairs = np.flatnonzero((node_free[pair_lo] >= 0) & (node_free[pair_hi] >= 0))
        self._free_nodes, self._free_pairs = free_nodes, free_pairs
        # Compressed-column order, built directly (no sort): column `(j, c)` of keyframe j
        # holds its own block's rows r >= c, then every pair (hi, j) by increasing hi (the
        # pairs come sorted by (lo, hi) from np.unique), rows 0..d-1 each.
        m_nodes, m_pairs = len(free_nodes), len(free_pairs)
        lo_free = node_free[pair_lo[free_pairs]]  # column block of each kept pair, ascending
        hi_free = node_free[pair_hi[free_pairs]]
        per_node = np.bincount(lo_free, minlength=m_nodes)
        first_pair = np.concatenate([[0], np.cumsum(per_node)[:-1]])
        own = [d - c for c in range(d)]
        column_length = np.array(own)[None, :] + d * per_node[:, None]  # (m_nodes, d)
        column_start = np.concatenate([[0], np.cumsum(column_length.ravel())[:-1]])
        column_start = column_start.reshape(m_nodes, d)
        self.nnz = int(column_length.sum())
        # Values arrive as [node parts (lower_entries order)] + [pair parts (r, c) order];
        # `_order[t]` is the value index of triplet t.
        r_node = np.array([r for r, _ in self.lower_entries])
        c_node = np.array([c for _, c in self.lower_entries])
        node_slot = (column_start[:, c_node] + (r_node - c_node)).T  # (parts, m_nodes)
        r_pair, c_pair = np.repeat(np.arange(d), d), np.tile(np.arange(d), d)
        rank = np.arange(m_pairs) - first_pair[lo_free]  # position among its column's pairs
        pair_slot = (
            column_start[lo_free][:, c_pair] + np.array(own)[c_pair] + (d * rank)[:, None] + r_pair
        ).T  # (d·d, m_pairs)
        slot = np.concatenate([node_slot.ravel(), pair_slot.ravel()])
        self._order = np.empty(self.nnz, dtype=np.intp)
        self._order[slot] = np.arange(self.nnz)
        nodes = np.arange(m_nodes)
        rows = np.concatenate([(d * nodes + r_node[:, None]).ravel(),
                               (d * hi_free + r_pair[:, None]).ravel()])  # fmt: skip
        cols = np.concatenate([(d * nodes + c_node[:, None]).ravel(),
                               (d * lo_free + c_pair[:, None]).ravel()])  # fmt: skip
        self.rows = np.empty(self.nnz, dtype=np.intp)
        self.cols = np.empty(self.nnz, dtype=np.intp)
        self.rows[slot], self.cols[slot] = rows, cols
        self.diagonal_slot = column_start[:, :].ravel()  # column (j, c) starts at entry (c, c)

    def sum_by_pair(self, value: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(num_pairs,)` per-constraint values summed over each pair's parallel constraints."""
        return np.bincount(self.edge_pair, value, self.num_pairs)

    def ordered(self, node_values, pair_values) -> NDArray[np.float64]:
        """The triplets' values from per-keyframe and per-pair sums (see the class)."""
        return np.concatenate(
            [part[self._free_nodes] for part in node_values]
            + [part[self._free_pairs] for part in pair_values]
        )[self._order]


class PosePattern:
    """The lower triangle of `H` for a graph, keyframe `anchor` held fixed.

    Unknowns are `(x, y, θ)` per keyframe in keyframe order, the anchor's three removed
    (None: every keyframe free, for callers with priors that fix the gauge).
    """

    def __init__(
        self,
        graph: PoseGraph,
        anchor: int | None = 0,
        order: NDArray[np.int_] | None = None,
    ):
        self.num_nodes = graph.num_nodes
        self.edge_i, self.edge_k = graph.edge_i, graph.edge_k
        self.blocks = BlockLayout(graph, anchor, 3)
        self.free_index, self.free = self.blocks.free_index, self.blocks.free
        self.num_free = self.blocks.num_free
        self._factor: SparseCholesky | None = None
        # The free keyframes' order (`keyframe_order`), shared with the graph's other systems.
        self.keyframe_order = order
        if order is None and anchor is not None and graph.num_nodes > 1:
            self.keyframe_order = keyframe_order(graph, anchor)
        self._ordering = (
            None if self.keyframe_order is None else expand_order(self.keyframe_order, 3)
        )

    def assemble(
        self,
        phi: NDArray[np.float64],
        a: NDArray[np.float64],
        information: NDArray[np.float64],
        e: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The values of `H`'s triplets and the gradient `g` over the free unknowns.

        Args:
            phi: `(M,)` the rotation of each error's translation part, `J_k = diag(R(φ), 1)`.
            a: `(M, 2)` the translation error's derivative w.r.t. `θ_i`.
            information: `(M, 3, 3)`; e: `(M, 3)` the errors at the linearisation point.
        """
        n, i, k = self.num_nodes, self.edge_i, self.edge_k
        c, s = np.cos(phi), np.sin(phi)
        info = information
        a00, a01, a11 = info[:, 0, 0], info[:, 0, 1], info[:, 1, 1]
        b0, b1, w = info[:, 0, 2], info[:, 1, 2], info[:, 2, 2]
        # Ω' = Pᵀ Ω P (symmetric): Qᵀ A Q, Qᵀ b, and w.
        cc, ss, cs = c * c, s * s, c * s
        r00 = cc * a00 + 2.0 * cs * a01 + ss * a11
        r11 = ss * a00 - 2.0 * cs * a01 + cc * a11
        r01 = -cs * a00 + (cc - ss) * a01 + cs * a11
        q0, q1 = c * b0 + s * b1, -s * b0 + c * b1
        # v = Pᵀ Ω u with u = (a, 0): (Qᵀ A a, bᵀ a); s = aᵀ A a.
        Aa0, Aa1 = a00 * a[:, 0] + a01 * a[:, 1], a01 * a[:, 0] + a11 * a[:, 1]
        v0, v1, v2 = c * Aa0 + s * Aa1, -s * Aa0 + c * Aa1, b0 * a[:, 0] + b1 * a[:, 1]
        s_u = a[:, 0] * Aa0 + a[:, 1] * Aa1
        R = ((r00, r01, q0), (r01, r11, q1), (q0, q1, w))  # Ω' by (row, column)
        H_ii = {(0, 0): r00, (1, 0): r01, (2, 0): q0 - v0, (1, 1): r11, (2, 1): q1 - v1,
                (2, 2): w - 2.0 * v2 + s_u}  # fmt: skip
        node_values = [
            np.bincount(i, H_ii[(r, c)], n) + np.bincount(k, R[r][c], n)
            for r, c in self.blocks.lower_entries
        ]
        # The block at (hi, lo) is J_hiᵀ Ω J_lo: H_ki = -Ω' + v e₃ᵀ when k is hi, else H_ik
        # = -Ω' + e₃ vᵀ. Row r, column c of it:
        v = (v0, v1, v2)
        pair_values = []
        for r, col in _FULL:
            base = -R[r][col]
            value = np.where(
                self.blocks.k_is_hi,
                base + (v[r] if col == 2 else 0.0),
                base + (v[col] if r == 2 else 0.0),
            )
            pair_values.append(self.blocks.sum_by_pair(value))
        values = self.blocks.ordered(node_values, pair_values)
        # g_k = Pᵀ Ω e, g_i = -g_k + e₃ aᵀ (Ω e)_{xy}.
        Oe = np.einsum("mij,mj->mi", info, e)
        g0, g1, g2 = c * Oe[:, 0] + s * Oe[:, 1], -s * Oe[:, 0] + c * Oe[:, 1], Oe[:, 2]
        extra = a[:, 0] * Oe[:, 0] + a[:, 1] * Oe[:, 1]
        g_full = np.concatenate(
            [np.bincount(k, gk, n) - np.bincount(i, gk, n) for gk in (g0, g1, g2)]
        ).reshape(3, n)
        g_full[2] += np.bincount(i, extra, n)
        return values, g_full.T.ravel()[self.free]

    def hessian_diagonal(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(num_free,)` the diagonal of `H` from its triplet values."""
        return values[self.blocks.diagonal_slot]

    def factor(self, values: NDArray[np.float64], diagonal: NDArray[np.float64], what: str):
        """Factor `H + diag(diagonal)`, reusing the symbolic analysis of earlier calls."""
        values = values.copy()
        values[self.blocks.diagonal_slot] += diagonal
        if self._factor is None:
            rows, cols = self.blocks.rows, self.blocks.cols
            ordering = "amd" if self._ordering is None else self._ordering
            self._factor = SparseCholesky(
                rows, cols, values, self.num_free, what, ordering=ordering, ccs_ordered=True
            )
        else:
            self._factor.what = what
            self._factor.update_values(values)
        return self._factor

    def full_step(self, step_free: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(N, 3)` a step over the free unknowns, zero at the anchor."""
        step = np.zeros(3 * self.num_nodes)
        step[self.free] = step_free
        return step.reshape(self.num_nodes, 3)


class PositionPattern:
    """The positions-given-headings least squares of a graph, in one `BlockLayout` (2x2).

    `solve(W, d)` minimises `Σ (p_k - p_i - d)ᵀ W (p_k - p_i - d)` over the positions, with
    `(M, 2, 2)` world-frame weights `W` and `(M, 2)` expected offsets `d`; keyframe `anchor`
    at the origin, or (anchor None) position priors fixing the gauge.
    """

    def __init__(
        self,
        graph: PoseGraph,
        anchor: int | None = 0,
        order: NDArray[np.int_] | None = None,
        laplacian: BlockLayout | None = None,
        factored_laplacian: tuple[NDArray[np.float64], SparseCholesky] | None = None,
    ):
        """`order`: the free keyframes' `keyframe_order` for this anchor, if already known;
        `laplacian`: the graph's `BlockLayout(graph, anchor, 1)`, if already built;
        `factored_laplacian`: per-constraint weights and a factor of the Laplacian they
        weight over `laplacian` (e.g. `unwrapping.HeadingLaplacian`'s), solved on instead of
        a factorisation of its own when isotropic weights are a constant multiple of them."""
        self.num_nodes = graph.num_nodes
        self.edge_i, self.edge_k = graph.edge_i, graph.edge_k
        self._graph, self._anchor, self._order = graph, anchor, order
        self._blocks: BlockLayout | None = None
        self._factor: SparseCholesky | None = None
        self._values: NDArray[np.float64] | None = None
        self._ordering: NDArray[np.int_] | str = "amd" if order is None else expand_order(order, 2)
        self._laplacian = laplacian
        self._laplacian_factor: SparseCholesky | None = None
        self._laplacian_values: NDArray[np.float64] | None = None
        self._factored_laplacian = factored_laplacian

    @property
    def blocks(self) -> BlockLayout:
        """The 2x2-block layout, built on first use (isotropic weights never need it)."""
        if self._blocks is None:
            self._blocks = BlockLayout(self._graph, self._anchor, 2, self._laplacian)
        return self._blocks

    def solve(
        self,
        W: NDArray[np.float64],
        d: NDArray[np.float64],
        prior_dofs: NDArray[np.intp] | None = None,
        prior_weight: NDArray[np.float64] | None = None,
        prior_value: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """`(N, 2)` positions; priors `x[dof] ≈ value` with weights (dofs over all 2N)."""
        w00, w01, w11 = W[:, 0, 0], W[:, 0, 1], W[:, 1, 1]
        if (
            prior_dofs is None
            and self._anchor is not None
            and not np.any(w01)
            and np.array_equal(w00, w11)
        ):
            return self._solve_isotropic(w00, d)
        n, i, k, blocks = self.num_nodes, self.edge_i, self.edge_k, self.blocks
        entry = {(0, 0): w00, (1, 0): w01, (0, 1): w01, (1, 1): w11}
        node_values = [
            np.bincount(i, entry[rc], n) + np.bincount(k, entry[rc], n)
            for rc in blocks.lower_entries
        ]
        pair_values = [blocks.sum_by_pair(-entry[(r, c)]) for r in range(2) for c in range(2)]
        values = blocks.ordered(node_values, pair_values)
        Wd0, Wd1 = w00 * d[:, 0] + w01 * d[:, 1], w01 * d[:, 0] + w11 * d[:, 1]
        g = np.column_stack(
            [np.bincount(k, Wd0, n) - np.bincount(i, Wd0, n),
             np.bincount(k, Wd1, n) - np.bincount(i, Wd1, n)]
        ).ravel()  # fmt: skip
        if prior_dofs is not None and len(prior_dofs):
            g = g + np.bincount(prior_dofs, prior_weight * prior_value, 2 * n)
            at = blocks.free_index[prior_dofs]
            keep = at >= 0
            np.add.at(values, blocks.diagonal_slot[at[keep]], prior_weight[keep])
        xy = np.zeros(2 * n)
        if blocks.num_free:
            if self._factor is None:
                self._factor = SparseCholesky(
                    blocks.rows, blocks.cols, values, blocks.num_free, "position",
                    ordering=self._ordering, ccs_ordered=True,
                )  # fmt: skip
            elif not np.array_equal(values, self._values):  # same weights: same factor
                self._factor.update_values(values)
            self._values = values
            xy[blocks.free] = self._factor.solve(g[blocks.free])
        return xy.reshape(n, 2)

    def _solve_isotropic(self, w: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray:
        """`solve` when every weight is `w I`: the 2N normal matrix is then the weighted graph
        Laplacian ⊗ I₂, so x and y are two right-hand sides of one N-1 Laplacian (a quarter
        of the non-zeros, a simplicial factor like the heading system's); the same minimiser
        to round-off."""
        n, i, k = self.num_nodes, self.edge_i, self.edge_k
        xy = np.zeros((n, 2))
        if n == 1:
            return xy
        if self._laplacian is None:
            self._laplacian = BlockLayout(self._graph, self._anchor, 1, self._blocks)
        layout = self._laplacian
        wd = w[:, None] * d
        g = np.column_stack(
            [np.bincount(k, wd[:, c], n) - np.bincount(i, wd[:, c], n) for c in range(2)]
        )
        scale = self._scale_of_factored(w)
        if scale is not None:  # w = scale · w_ref: the factored Laplacian, scaled
            xy[layout.free] = self._factored_laplacian[1].solve(g[layout.free]) / scale
            return xy
        degree = np.bincount(i, w, n) + np.bincount(k, w, n)
        values = layout.ordered([degree], [layout.sum_by_pair(-w)])
        if self._laplacian_factor is None:
            self._laplacian_factor = SparseCholesky(
                layout.rows, layout.cols, values, layout.num_free, "position (isotropic)",
                simplicial="auto", ordering="amd" if self._order is None else self._order,
                ccs_ordered=True,
            )  # fmt: skip
        elif not np.array_equal(values, self._laplacian_values):  # same weights: same factor
            self._laplacian_factor.update_values(values)
        self._laplacian_values = values
        xy[layout.free] = self._laplacian_factor.solve(g[layout.free])
        return xy

    def _scale_of_factored(self, w: NDArray[np.float64]) -> float | None:
        """`c` with `w = c · w_ref` for the factored Laplacian's weights `w_ref`, or None.

        Graphs whose every constraint has the same ratio of translation to heading
        information (every synthetic family, city10000) have a position Laplacian that is
        the heading Laplacian times `c`. Proportional is tested to a relative `PROPORTIONAL`:
        a perturbation that small is below the factorisation's own backward error, so the
        answer is the one a factorisation of its own gives, to round-off.
        """
        if self._factored_laplacian is None:
            return None
        w_ref, factor = self._factored_laplacian
        if factor.size != self._laplacian.num_free or len(w_ref) != len(w) or not len(w):
            return None
        scale = float(w[0] / w_ref[0])
        if not (np.isfinite(scale) and scale > 0.0):
            return None
        if np.any(np.abs(w - scale * w_ref) > PROPORTIONAL * w):
            return None
        return scale
