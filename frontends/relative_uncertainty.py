"""How well the back-end knows the newest keyframe relative to every earlier one.

The loop-closure search needs, for each earlier keyframe i, the uncertainty of the back-end's
relative estimate between i and the newest keyframe k: it sets the region where a revisit is
plausible, the correlative search's window and the closure's prior test. Before any loop is
closed that is the odometry chain's covariance between the two; once closures are in the
solver, the estimate is tied through them, and a place revisited a minute ago is known to
centimetres even when the chain back to it is hundreds of metres long.

    uncertainty = RelativeUncertainty()
    uncertainty.add_step(covariance)                  # each keyframe's odometry step
    uncertainty.add_closure(i, k, covariance)         # each closure sent to the back-end
    s2, v = uncertainty.to_newest(positions, in_solver)   # (k+1,) m², rad² for every i

First order, a step j (keyframe j-1 to j) with covariance Σ_j moves every later keyframe by its
translation error and turns it about keyframe j by its heading error, so along any path of
steps and closures from i to k the variance of k's position is at most

    Σ λ_max(Σ_xy) + σ²_θ |p_k - p_pivot|²     (the largest eigenvalue of each term, summed)

and the heading variance Σ σ²_θ. The lever arms run to k, so each step's and closure's weight
depends only on itself and k: the smallest sum over all paths is a shortest path, found by
Dijkstra on the graph of the closures' end keyframes (the chain between them a prefix sum).
Combining independent paths would only shrink it: this is an upper bound of the marginal
covariance, the uncertainty of a place the back-end has tied to k along its best path.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

#: a weight added to every edge so that an edge of zero weight stays an edge (sparse
#: matrices drop explicit zeros); far below any variance of a pose
_TINY = 1e-18


def _largest_xy_eigenvalue(covariance: NDArray[np.float64]) -> float:
    a, b, d = float(covariance[0, 0]), float(covariance[0, 1]), float(covariance[1, 1])
    return max(0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b), 0.0)


class RelativeUncertainty:
    """The steps and closures of the graph, and the uncertainty of the newest keyframe
    relative to every earlier one along its best path (module docstring)."""

    def __init__(self) -> None:
        # step j: keyframe j-1 -> j (index 0: the first keyframe, no step)
        self._step_xy: list[float] = [0.0]
        self._step_theta: list[float] = [0.0]
        self._closures: list[tuple[int, int, float, float]] = []  # i, k, λ_max(xy), σ²_θ

    @property
    def keyframes(self) -> int:
        return len(self._step_xy)

    @property
    def closures(self) -> int:
        return len(self._closures)

    def add_step(self, covariance: NDArray[np.float64]) -> None:
        """The 3x3 covariance of the odometry step that reached the next keyframe."""
        self._step_xy.append(_largest_xy_eigenvalue(covariance))
        self._step_theta.append(max(float(covariance[2, 2]), 0.0))

    def add_closure(self, i: int, k: int, covariance: NDArray[np.float64]) -> None:
        """A closure between keyframes i and k (numbered as sent: `in_solver` indexes them)."""
        self._closures.append(
            (int(i), int(k), _largest_xy_eigenvalue(covariance), max(float(covariance[2, 2]), 0))
        )

    def chain(
        self, positions: NDArray[np.float64], k: int | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """`(k+1,)` position and heading variance of keyframe k (default: the newest)
        relative to every i ≤ k along the odometry chain alone (no closure)."""
        return self.to_newest(positions, np.zeros(len(self._closures), dtype=bool), k)

    def to_newest(
        self,
        positions: NDArray[np.float64],
        in_solver: NDArray[np.bool_] | None = None,
        k: int | None = None,
        heading_scale: float = 1.0,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """`(k+1,)` position variance (m², the largest direction's) and heading variance
        (rad²) of keyframe k (default: the newest) relative to every i ≤ k, along the best
        path through the chain and the closures marked `in_solver` (default: all).

        `positions`: `(≥ k+1, 2)` the back-end's current estimate, for the lever arms.
        `heading_scale`: multiplies every heading variance (the steps' and the closures'),
        in the lever arms too: what a log shows its headings to be against what they say.
        """
        k = self.keyframes - 1 if k is None else int(k)
        p = np.asarray(positions, dtype=np.float64)[: k + 1, :2]
        lever = np.sum((p - p[k]) ** 2, axis=1)
        step_xy = np.asarray(self._step_xy[: k + 1])
        step_theta = heading_scale * np.asarray(self._step_theta[: k + 1])
        # prefix sums: the chain between i < m costs S[m] - S[i]
        S_xy = np.cumsum(step_xy + step_theta * lever)
        S_theta = np.cumsum(step_theta)
        closures = [
            c
            for c, used in zip(
                self._closures,
                np.ones(len(self._closures), dtype=bool) if in_solver is None else in_solver,
                strict=True,
            )
            if used and c[0] <= k and c[1] <= k
        ]
        if not closures:
            return S_xy[k] - S_xy, S_theta[k] - S_theta
        ends = np.array([(c[0], c[1]) for c in closures], dtype=np.intp)
        c_xy = np.array([c[2] for c in closures])
        c_theta = heading_scale * np.array([c[3] for c in closures])
        # a closure's heading error turns what follows it about its place (both ends)
        c_lever = np.maximum(lever[ends[:, 0]], lever[ends[:, 1]])
        nodes = np.unique(np.concatenate([ends.ravel(), [k]]))
        return (
            self._shortest(S_xy, nodes, ends, c_xy + c_theta * c_lever, k),
            self._shortest(S_theta, nodes, ends, c_theta, k),
        )

    @staticmethod
    def _shortest(
        S: NDArray[np.float64],
        nodes: NDArray[np.intp],
        ends: NDArray[np.intp],
        closure_weight: NDArray[np.float64],
        k: int,
    ) -> NDArray[np.float64]:
        """The least sum of weights from k to every keyframe: Dijkstra over the closures'
        end keyframes (the chain between neighbouring ones an edge), then along the chain."""
        m = len(nodes)
        chain_from = np.arange(m - 1)
        chain_weight = S[nodes[1:]] - S[nodes[:-1]]
        a = np.searchsorted(nodes, ends[:, 0])
        b = np.searchsorted(nodes, ends[:, 1])
        rows = np.concatenate([chain_from, a])
        cols = np.concatenate([chain_from + 1, b])
        weights = np.concatenate([chain_weight, closure_weight]) + _TINY
        # parallel edges (two closures between the same ends, or one beside the chain): a
        # sparse matrix would add their weights; the smallest is the path
        graph = _min_duplicates(rows, cols, weights, m)
        distance = dijkstra(graph, directed=False, indices=int(np.searchsorted(nodes, k)))
        # every keyframe: through its nearest node on either side along the chain
        i = np.arange(k + 1)
        right = np.searchsorted(nodes, i, side="left")  # nodes[right] >= i (k is a node)
        left = np.searchsorted(nodes, i, side="right") - 1  # nodes[left] <= i, or -1
        via_right = distance[right] + S[nodes[right]] - S[i]
        via_left = np.where(
            left >= 0, distance[np.maximum(left, 0)] + S[i] - S[nodes[np.maximum(left, 0)]], np.inf
        )
        return np.minimum(via_left, via_right)


def _min_duplicates(
    rows: NDArray[np.intp], cols: NDArray[np.intp], weights: NDArray[np.float64], m: int
) -> csr_matrix:
    """A sparse graph keeping the smallest weight of edges that join the same two nodes."""
    lo, hi = np.minimum(rows, cols), np.maximum(rows, cols)
    key = lo * m + hi
    order = np.lexsort((weights, key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order][1:] != key[order][:-1]
    keep = order[first]
    return csr_matrix((weights[keep], (lo[keep], hi[keep])), shape=(m, m))
