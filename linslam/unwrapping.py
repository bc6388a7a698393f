"""The unwrapping integers of the linear heading stage, chosen without trusting one chain.

The heading least squares `θ_k - θ_i = θ_ik + 2π n_ik` (DESIGN.md, "Beyond the seed") needs
one integer per constraint. Any heading estimate `θ̃` gives them,
`n_ik = round((θ̃_k - θ̃_i - θ_ik) / 2π)`; one wrong integer shifts a whole loop by 2π and
the linear answer with it. Where the integers come from therefore decides how robust the
linear stage is. Candidates:

- the seed's headings (§6, registered on the seed's positions): blind to heading noise,
  but as wrong as the seed's map where that map is (correlated or anisotropic information,
  merged keyframes, long chains);
- `rotation_synchronisation`: the chordal relaxation of the rotations alone, every cycle
  at once, no chain, no positions (the standard initialisation of rotation averaging).

`HeadingLaplacian` factors the heading system once, so every candidate costs one solve,
and scores it by `objective`: the χ² of the heading rows at their least-squares solution,
the heading-only likelihood of the integers (the true integers give the least on every
graph measured, docs/decisions.md).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linslam.graph import PoseGraph
from linslam.pose_system import BlockLayout
from linslam.sparse import SparseCholesky

TWO_PI = 2.0 * np.pi


def heading_weights(graph: PoseGraph) -> NDArray[np.float64]:
    """`(M,)` heading precision `1/Σ_θθ` of every constraint (the marginal, not `Ω_θθ`)."""
    return 1.0 / graph.covariance()[:, 2, 2]


def turns_from(graph: PoseGraph, theta_guess: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(M,)` the integers `n_ik` that make `θ̃_k - θ̃_i - θ_ik - 2π n_ik` smallest."""
    i, k = graph.edge_i, graph.edge_k
    return np.round((theta_guess[k] - theta_guess[i] - graph.T_ik[:, 2]) / TWO_PI)


class HeadingLaplacian:
    """The heading least squares of one graph, factored once (keyframe `anchor` held).

    `solve(turns)` gives the `(N,)` headings minimising `Σ w (θ_k - θ_i - θ_ik - 2π n)²`
    with `θ_anchor = theta_anchor`; the answer is continuous (not wrapped). `order`: the
    free keyframes' fill-reducing order when already known (`pose_system.keyframe_order`);
    `layout`: the graph's `BlockLayout(graph, anchor, 1)` when already built (the rotation
    synchronisation and isotropic position systems share that pattern). `factor` is the
    factored Laplacian over `layout` with the weights `weight` (None for one keyframe).
    """

    def __init__(
        self,
        graph: PoseGraph,
        anchor: int = 0,
        order: NDArray | None = None,
        layout: BlockLayout | None = None,
    ):
        n = graph.num_nodes
        self.graph = graph
        self.anchor = anchor
        self.weight = w = heading_weights(graph)
        self.factor: SparseCholesky | None = None
        if n == 1:
            self.free = np.zeros(1, dtype=bool)
            return
        layout = layout or BlockLayout(graph, anchor, 1)
        self.free = layout.free
        # The graph Laplacian over the free keyframes, unique triplets in compressed-column
        # order (parallel constraints summed per pair, pairs with the anchor left out).
        i, k = graph.edge_i, graph.edge_k
        degree = np.bincount(i, w, n) + np.bincount(k, w, n)
        values = layout.ordered([degree], [layout.sum_by_pair(-w)])
        # Many solves on one factor: simplicial unless the fill is heavy (CHOLMOD's choice).
        self.factor = SparseCholesky(
            layout.rows, layout.cols, values, layout.num_free, "heading", simplicial="auto",
            ordering="amd" if order is None else order, ccs_ordered=True,
        )  # fmt: skip

    def solve(self, turns: NDArray[np.float64], theta_anchor: float = 0.0) -> NDArray[np.float64]:
        graph, n = self.graph, self.graph.num_nodes
        i, k, w = graph.edge_i, graph.edge_k, self.weight
        target = graph.T_ik[:, 2] + TWO_PI * turns
        theta = np.full(n, float(theta_anchor))
        if self.factor is None:
            return theta
        # Normal equations with θ_anchor moved to the right-hand side.
        target = target - np.where(k == self.anchor, theta_anchor, 0.0)
        target = target + np.where(i == self.anchor, theta_anchor, 0.0)
        b = np.bincount(k, w * target, n) - np.bincount(i, w * target, n)
        theta[self.free] = self.factor.solve(b[self.free])
        return theta

    def objective(self, theta: NDArray[np.float64], turns: NDArray[np.float64]) -> float:
        """χ² of the heading rows at `theta` with the integers `turns`."""
        g = self.graph
        r = theta[g.edge_k] - theta[g.edge_i] - g.T_ik[:, 2] - TWO_PI * turns
        return float(np.sum(self.weight * r * r))


def rotation_synchronisation(
    graph: PoseGraph,
    anchor: int = 0,
    order: NDArray | None = None,
    layout: BlockLayout | None = None,
) -> NDArray[np.float64]:
    """`(N,)` headings from the chordal relaxation of the relative rotations alone.

    Each heading is relaxed to a complex number `z_i` (`e^{iθ_i}` without the unit norm);
    `z_k = e^{iθ_ik} z_i` is then linear, solved in least squares with the heading
    precision as weights and `z_anchor = 1`; `θ_i = arg z_i`. No integer, no chain: every
    cycle of the graph votes at once. `order` and `layout` as for `HeadingLaplacian`; as
    there, CHOLMOD chooses a simplicial factor (small supernodes: every sparse graph below
    ~10^5 keyframes) or a supernodal one (heavy fill: grid 10^6, 2x faster, decisions.md).
    """
    n = graph.num_nodes
    if n == 1:
        return np.zeros(1)
    layout = layout or BlockLayout(graph, anchor, 1)
    i, k = graph.edge_i, graph.edge_k
    w = heading_weights(graph)
    omega = np.exp(1j * graph.T_ik[:, 2])
    # Rows z_k - ω z_i = 0: the normal matrix has w on both diagonals and -w ω at (k, i);
    # stored in the lower triangle (the pair's larger keyframe first) it is -w ω when k is
    # the larger, its conjugate otherwise.
    degree = np.bincount(i, w, n) + np.bincount(k, w, n)
    off = -w * np.where(layout.k_is_hi, omega, np.conj(omega))
    pair = layout.sum_by_pair(off.real) + 1j * layout.sum_by_pair(off.imag)
    values = layout.ordered([degree.astype(complex)], [pair])
    # Right-hand side from z_anchor = 1: w ω at k for rows with i = anchor, w ω̄ at i for
    # k = anchor.
    at_i, at_k = i == anchor, k == anchor
    into = np.concatenate([k[at_i], i[at_k]])
    push = np.concatenate([(w * omega)[at_i], (w * np.conj(omega))[at_k]])
    rhs = np.bincount(into, push.real, n) + 1j * np.bincount(into, push.imag, n)
    factor = SparseCholesky(
        layout.rows, layout.cols, values, layout.num_free, "rotation synchronisation",
        simplicial="auto", ordering="amd" if order is None else order, ccs_ordered=True,
    )  # fmt: skip
    z = np.ones(n, dtype=complex)
    z[layout.free] = factor.solve(rhs[layout.free])
    return np.angle(z)
