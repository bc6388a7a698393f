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

from linslam.sparse import solve_triplets


def window_solve(
    free: NDArray, ei: NDArray, ek: NDArray, W: NDArray, target: NDArray, x: NDArray, what: str
) -> NDArray:
    """The minimiser over `x[free]` of `Σ_e (x_k - x_i - t_e)ᵀ W_e (x_k - x_i - t_e)`, every
    other keyframe held.

    Args:
        free: `(r,)` ascending keyframes solved for (keyframe 0, the anchor, not among them;
            each must reach a held keyframe through the constraints).
        ei, ek: `(m,)` ends of the constraints that touch a free keyframe.
        W: `(m, d, d)` symmetric positive (semi-)definite weights.
        target: `(m, d, c)` expected differences `t_e` (`c` right-hand sides sharing `W`).
        x: `(n, d, c)` current values; only held rows are read.
        what: names the system in error messages.

    Returns:
        `(r, d, c)` values of the free keyframes.
    """
    n, d, c = x.shape
    size = len(free)
    local = np.full(n, -1, dtype=np.intp)
    local[free] = np.arange(size)
    a, b = local[ei], local[ek]
    free_a, free_b = a >= 0, b >= 0
    # Residuals with the free unknowns at zero: the held ends at their values.
    held = np.zeros((len(ei), d, c))
    held[~free_b] += x[ek[~free_b]]
    held[~free_a] -= x[ei[~free_a]]
    g = W @ (held - target)  # the gradient of each term at zero, w.r.t. x_k (minus w.r.t. x_i)
    rhs = np.zeros((size, d, c))
    np.subtract.at(rhs, b[free_b], g[free_b])
    np.add.at(rhs, a[free_a], g[free_a])
    # Blocks +W on both diagonals, -W off the diagonal where both ends are free; scalar
    # unknown `d * node + component`, lower triangle only.
    both = free_a & free_b
    node_r = np.concatenate([b[free_b], a[free_a], b[both], a[both]])
    node_c = np.concatenate([b[free_b], a[free_a], a[both], b[both]])
    blocks = np.concatenate([W[free_b], W[free_a], -W[both], -W[both]])
    comp_r, comp_c = np.meshgrid(np.arange(d), np.arange(d), indexing="ij")
    rows = (d * node_r[:, None] + comp_r.ravel()).ravel()
    cols = (d * node_c[:, None] + comp_c.ravel()).ravel()
    values = blocks.reshape(-1)
    lower = rows >= cols
    return solve_triplets(rows[lower], cols[lower], values[lower], d * size,
                           rhs.reshape(d * size, c), what).reshape(size, d, c)  # fmt: skip
