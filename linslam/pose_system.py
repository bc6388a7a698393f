"""Normal equations of linearised g2o errors over all poses, in one fixed sparsity pattern.

Every method that linearises g2o's error `e = (x, y, θ)` of `T_ik⁻¹ · T_i⁻¹ · T_k` around
some point — the joint heading correction of the linear stage, Levenberg-Marquardt — solves
`H δ = -g` with `H = Σ Jᵀ Ω J` and `g = Σ Jᵀ Ω e`, where each constraint's Jacobian has a
3x3 block at each end. `PosePattern` holds the triplets of `H`'s lower triangle over the
free unknowns (3x3 blocks of the graph's adjacency), computed once, so that every
linearisation of a graph is assembled by a few vectorised products and factored on one
symbolic analysis.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linslam.graph import PoseGraph
from linslam.sparse import SparseCholesky

_BLOCK_ROW = np.repeat(np.arange(3), 3)
_BLOCK_COL = np.tile(np.arange(3), 3)


class PosePattern:
    """The lower-triangle triplets of `H` for a graph, keyframe `anchor` held fixed.

    Unknowns are `(x, y, θ)` per keyframe in keyframe order, the anchor's three removed
    (None: every keyframe free, for callers with priors that fix the gauge).
    """

    def __init__(self, graph: PoseGraph, anchor: int | None = 0):
        n = graph.num_nodes
        i, k = graph.edge_i, graph.edge_k
        self.num_nodes = n
        free_index = np.arange(3 * n)
        if anchor is not None:
            free_index -= 3 * (free_index >= 3 * anchor)
            free_index[3 * anchor : 3 * anchor + 3] = -1
        self.free_index = free_index
        self.free = free_index >= 0
        self.num_free = int(self.free.sum())
        pairs = ((i, i), (k, k), (i, k), (k, i))
        rows = np.concatenate([(3 * a[:, None] + _BLOCK_ROW[None]).ravel() for a, _ in pairs])
        cols = np.concatenate([(3 * b[:, None] + _BLOCK_COL[None]).ravel() for _, b in pairs])
        rows, cols = free_index[rows], free_index[cols]
        self.keep = (rows >= 0) & (cols >= 0) & (rows >= cols)
        self.rows = rows[self.keep]
        self.cols = cols[self.keep]
        self.on_diagonal = self.rows == self.cols
        diagonal = np.arange(self.num_free)
        # The pattern always holds the whole diagonal (damping and priors are added there).
        self.rows_all = np.concatenate([self.rows, diagonal])
        self.cols_all = np.concatenate([self.cols, diagonal])
        self._factor: SparseCholesky | None = None

    def assemble(
        self,
        J_i: NDArray[np.float64],
        J_k: NDArray[np.float64],
        information: NDArray[np.float64],
        e: NDArray[np.float64],
        edge_i: NDArray[np.intp],
        edge_k: NDArray[np.intp],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The values of `H`'s kept triplets and the gradient `g` over the free unknowns.

        `J_i, J_k`: `(M, 3, 3)` Jacobians of each error w.r.t. its ends; `e`: `(M, 3)`.
        """
        n = self.num_nodes
        OJ_i = information @ J_i  # Ω J, (M, 3, 3)
        OJ_k = information @ J_k
        Ji_T, Jk_T = J_i.transpose(0, 2, 1), J_k.transpose(0, 2, 1)
        blocks = np.concatenate(
            [(Ji_T @ OJ_i).ravel(), (Jk_T @ OJ_k).ravel(), (Ji_T @ OJ_k).ravel(),
             (Jk_T @ OJ_i).ravel()]
        )[self.keep]  # fmt: skip
        Oe = np.einsum("mij,mj->mi", information, e)
        v_i = np.einsum("mji,mj->mi", J_i, Oe)
        v_k = np.einsum("mji,mj->mi", J_k, Oe)
        g_full = np.bincount(
            np.concatenate([(3 * edge_i[:, None] + np.arange(3)).ravel(),
                            (3 * edge_k[:, None] + np.arange(3)).ravel()]),
            np.concatenate([v_i.ravel(), v_k.ravel()]),
            3 * n,
        )  # fmt: skip
        return blocks, g_full[self.free]

    def hessian_diagonal(self, blocks: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(num_free,)` the diagonal of `H` from its triplet values."""
        on = self.on_diagonal
        return np.bincount(self.rows[on], blocks[on], self.num_free)

    def factor(self, blocks: NDArray[np.float64], diagonal: NDArray[np.float64], what: str):
        """Factor `H + diag(diagonal)`, reusing the symbolic analysis of earlier calls."""
        values = np.concatenate([blocks, diagonal])
        if self._factor is None:
            self._factor = SparseCholesky(self.rows_all, self.cols_all, values, self.num_free, what)
        else:
            self._factor.what = what
            self._factor.refactor(values)
        return self._factor

    def full_step(self, step_free: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(N, 3)` a step over the free unknowns, zero at the anchor."""
        step = np.zeros(3 * self.num_nodes)
        step[self.free] = step_free
        return step.reshape(self.num_nodes, 3)
