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
    free keyframes' fill-reducing order when already known (`pose_system.keyframe_order`).
    """

    def __init__(self, graph: PoseGraph, anchor: int = 0, order: NDArray | None = None):
        n = graph.num_nodes
        self.graph = graph
        self.anchor = anchor
        self.weight = w = heading_weights(graph)
        i, k = graph.edge_i, graph.edge_k
        free_index = np.arange(n) - (np.arange(n) > anchor)
        free_index[anchor] = -1
        self.free_index = free_index
        self.free = free_index >= 0
        self._factor: SparseCholesky | None = None
        if n > 1:
            # Lower triangle of the graph Laplacian over the free keyframes (duplicates sum).
            a, b = free_index[i], free_index[k]
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            off = (lo >= 0) & (lo != hi)
            diag = np.bincount(
                np.concatenate([a[a >= 0], b[b >= 0]]),
                np.concatenate([w[a >= 0], w[b >= 0]]),
                n - 1,
            )
            rows = np.concatenate([hi[off], np.arange(n - 1)])
            cols = np.concatenate([lo[off], np.arange(n - 1)])
            values = np.concatenate([-w[off], diag])
            # Many solves on one factor: simplicial unless the fill is heavy (CHOLMOD's choice).
            self._factor = SparseCholesky(
                rows, cols, values, n - 1, "heading", simplicial="auto",
                ordering="amd" if order is None else order,
            )  # fmt: skip

    def solve(self, turns: NDArray[np.float64], theta_anchor: float = 0.0) -> NDArray[np.float64]:
        graph, n = self.graph, self.graph.num_nodes
        i, k, w = graph.edge_i, graph.edge_k, self.weight
        target = graph.T_ik[:, 2] + TWO_PI * turns
        theta = np.full(n, float(theta_anchor))
        if self._factor is None:
            return theta
        # Normal equations with θ_anchor moved to the right-hand side.
        target = target - np.where(k == self.anchor, theta_anchor, 0.0)
        target = target + np.where(i == self.anchor, theta_anchor, 0.0)
        b = np.bincount(k, w * target, n) - np.bincount(i, w * target, n)
        theta[self.free] = self._factor.solve(b[self.free])
        return theta

    def objective(self, theta: NDArray[np.float64], turns: NDArray[np.float64]) -> float:
        """χ² of the heading rows at `theta` with the integers `turns`."""
        g = self.graph
        r = theta[g.edge_k] - theta[g.edge_i] - g.T_ik[:, 2] - TWO_PI * turns
        return float(np.sum(self.weight * r * r))


def rotation_synchronisation(
    graph: PoseGraph, anchor: int = 0, order: NDArray | None = None
) -> NDArray[np.float64]:
    """`(N,)` headings from the chordal relaxation of the relative rotations alone.

    Each heading is relaxed to a complex number `z_i` (`e^{iθ_i}` without the unit norm);
    `z_k = e^{iθ_ik} z_i` is then linear, solved in least squares with the heading
    precision as weights and `z_anchor = 1`; `θ_i = arg z_i`. No integer, no chain: every
    cycle of the graph votes at once. `order` as for `HeadingLaplacian`; the factor is
    simplicial for the same reason as the heading Laplacian's (small supernodes).
    """
    n = graph.num_nodes
    if n == 1:
        return np.zeros(1)
    i, k = graph.edge_i, graph.edge_k
    w = heading_weights(graph)
    omega = np.exp(1j * graph.T_ik[:, 2])
    free_index = np.arange(n) - (np.arange(n) > anchor)
    free_index[anchor] = -1
    a, b = free_index[i], free_index[k]
    # Rows z_k - ω z_i = 0: the normal matrix has w on both diagonals, -w ω at (k, i).
    diag = np.bincount(
        np.concatenate([a[a >= 0], b[b >= 0]]), np.concatenate([w[a >= 0], w[b >= 0]]), n - 1
    )
    both = (a >= 0) & (b >= 0)
    hi, lo = np.maximum(a, b)[both], np.minimum(a, b)[both]
    # The (k, i) entry is -w ω; stored in the lower triangle (row > column) it is -w ω when
    # k > i, its conjugate otherwise.
    value = -w[both] * np.where(b[both] > a[both], omega[both], np.conj(omega[both]))
    rows = np.concatenate([hi, np.arange(n - 1)])
    cols = np.concatenate([lo, np.arange(n - 1)])
    values = np.concatenate([value, diag.astype(complex)])
    # Right-hand side from z_anchor = 1: w ω at k for rows with i = anchor, w ω̄ at i for k = anchor.
    rhs = np.zeros(n - 1, dtype=complex)
    at_i = (i == anchor) & (b >= 0)
    rhs += np.bincount(b[at_i], (w * omega)[at_i].real, n - 1) + 1j * np.bincount(
        b[at_i], (w * omega)[at_i].imag, n - 1
    )
    at_k = (k == anchor) & (a >= 0)
    conj_omega = np.conj(omega)
    rhs += np.bincount(a[at_k], (w * conj_omega)[at_k].real, n - 1) + 1j * np.bincount(
        a[at_k], (w * conj_omega)[at_k].imag, n - 1
    )
    factor = SparseCholesky(
        rows, cols, values, n - 1, "rotation synchronisation", simplicial=True,
        ordering="amd" if order is None else order,
    )  # fmt: skip
    z = np.ones(n, dtype=complex)
    z[free_index >= 0] = factor.solve(rhs)
    return np.angle(z)
