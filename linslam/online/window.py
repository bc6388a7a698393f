"""Least squares over a window of the newest keyframes, every older keyframe held fixed.

A loop closure mostly corrects the keyframes dead-reckoned since the last solve: the
estimate of the older ones was the least-squares solution of the graph they were solved in
and moves little when one more closure arrives. `window_solve` minimises a stage's objective
`Σ_e (x_k - x_i - t_e)ᵀ W_e (x_k - x_i - t_e)` over the keyframes `lo..n-1` only, with
`x_j` for `j < lo` held at the current estimate (a Dirichlet boundary): a sparse system of
the window's size, whatever the graph's. Keyframe `lo - 1` is held and every keyframe of the
window reaches it along the odometry chain, so the system is positive definite.

Used by `linslam.online.linear` for its local solves; whether such an estimate is good
enough is decided there, by its χ² on the whole graph.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linslam.sparse import factor_triplets


class WindowSystem:
    """The window's normal matrix `Σ_e B_eᵀ W_e B_e` over its keyframes, factored once, for
    any targets and held values with those weights (`window_solve`).

    Args:
        size: keyframes in the window (each must reach a held keyframe through the
            constraints, e.g. along the odometry chain).
        a, b: `(m,)` the window's index of each constraint's ends `i` and `k`, -1 where held.
        W: `(m, d, d)` symmetric positive (semi-)definite weights.
        what: names the system in error messages.
    """

    def __init__(self, size: int, a: NDArray, b: NDArray, W: NDArray, what: str) -> None:
        d = W.shape[1]
        self.size, self.d, self.a, self.b, self.W = size, d, a, b, W
        free_a, free_b = a >= 0, b >= 0
        # Blocks +W on both diagonals, -W off the diagonal where both ends are free; scalar
        # unknown `d * node + component`, lower triangle only.
        both = free_a & free_b
        node_r = np.concatenate([b[free_b], a[free_a], b[both], a[both]])
        node_c = np.concatenate([b[free_b], a[free_a], a[both], b[both]])
        blocks = np.concatenate([W[free_b], W[free_a], -W[both], -W[both]])
        comp_r, comp_c = np.meshgrid(np.arange(d), np.arange(d), indexing="ij")
        rows = (d * node_r[:, None] + comp_r.ravel()).ravel()
        cols = (d * node_c[:, None] + comp_c.ravel()).ravel()
        lower = rows >= cols
        self._solve = factor_triplets(
            rows[lower], cols[lower], blocks.reshape(-1)[lower], d * size, what
        )

    def solve(self, target: NDArray, x_i: NDArray, x_k: NDArray) -> NDArray:
        """The minimiser over the window's keyframes of `Σ_e (x_k - x_i - t_e)ᵀ W_e (x_k -
        x_i - t_e)`, every other keyframe held: `target` `(m, d, c)` the expected
        differences `t_e` (`c` right-hand sides), `x_i`, `x_k` `(m, d, c)` the ends' current
        values (read only where held). Returns `(size, d, c)`, window order."""
        _, d, c = target.shape
        a, b = self.a, self.b
        free_a, free_b = a >= 0, b >= 0
        # Residuals with the window's unknowns at zero: the held ends at their values.
        held = np.where(free_b[:, None, None], 0.0, x_k) - np.where(free_a[:, None, None], 0.0, x_i)
        g = self.W @ (held - target)  # each term's gradient at zero w.r.t. x_k (-x_i)
        # Summed per window keyframe and component by one bincount (ufunc.at is ~10x slower).
        dc = d * c
        slots = np.arange(dc)
        index = np.concatenate([b[free_b, None] * dc + slots, a[free_a, None] * dc + slots])
        values = np.concatenate([-g[free_b].reshape(-1, dc), g[free_a].reshape(-1, dc)])
        rhs = np.bincount(index.ravel(), values.ravel(), self.size * dc)
        return self._solve(rhs.reshape(d * self.size, c)).reshape(self.size, d, c)


def window_solve(
    size: int, a: NDArray, b: NDArray, W: NDArray, target: NDArray, x_i: NDArray, x_k: NDArray,
    what: str,
) -> NDArray:  # fmt: skip
    """The minimiser over the window's keyframes of `Σ_e (x_k - x_i - t_e)ᵀ W_e (x_k - x_i -
    t_e)`, every other keyframe held (`WindowSystem`, factored for this one solve).

    Everything is given per constraint touching the window, so nothing of the graph's size
    is read or written: `a`, `b` `(m,)` the window's index of each constraint's ends (-1
    where held), `W` `(m, d, d)` weights, `target`, `x_i`, `x_k` `(m, d, c)` (see
    `WindowSystem`). Returns `(size, d, c)` values of the window's keyframes, window order.
    """
    return WindowSystem(size, a, b, W, what).solve(target, x_i, x_k)
