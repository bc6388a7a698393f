"""Refinement stages after the seed (DESIGN.md, "Beyond the seed").

The similarity relaxation loses absolute lengths along the chain, so the seed's raw answer
is far from the maximum-likelihood one on real data. Two linear stages recover most of it,
and neither needs an initial guess beyond the seed's own headings:

1. `linear_headings`: least squares on `θ_k - θ_i = θ_ik + 2π n_ik`, with the integers
   `n_ik` read off the seed's headings (unwrapping);
2. `linear_positions`: given the headings, `p_k - p_i = R(θ_i) t_ik` is linear in the
   positions; least squares with each constraint's translation information, rotated.

`gauss_newton` then polishes to the minimum of g2o's χ² (damped, so χ² never rises).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.cost import chi2, edge_errors
from linslam.gps import GpsMeasurements
from linslam.graph import PoseGraph
from linslam.se2 import compose_batch, inverse_batch, rotate_batch, wrap_angle
from linslam.sparse import SparseCholesky, solve_normal

logger = logging.getLogger(__name__)


def _marginals(graph: PoseGraph) -> tuple[NDArray, NDArray]:
    """Heading precision `1/Σ_θθ` `(M,)` and translation information `inv(Σ_tt)` `(M, 2, 2)`."""
    cov = graph.covariance()
    return 1.0 / cov[:, 2, 2], np.linalg.inv(cov[:, :2, :2])


def linear_headings(graph: PoseGraph, theta_guess: NDArray[np.float64], anchor: int = 0) -> NDArray:
    """`(N,)` headings by weighted linear least squares, unwrapped by `theta_guess`.

    The result is continuous (not wrapped); keyframe `anchor` keeps its guessed heading.
    """
    n = graph.num_nodes
    i, k = graph.edge_i, graph.edge_k
    measured = graph.T_ik[:, 2]
    turns = np.round((theta_guess[k] - theta_guess[i] - measured) / (2.0 * np.pi))
    rhs = measured + 2.0 * np.pi * turns
    w, _ = _marginals(graph)
    # Graph Laplacian normal equations, anchor column removed.
    L = sp.coo_matrix(
        (
            np.concatenate([w, w, -w, -w]),
            (np.concatenate([i, k, i, k]), np.concatenate([i, k, k, i])),
        ),
        shape=(n, n),
    ).tocsc()
    b = np.bincount(k, w * rhs, n) - np.bincount(i, w * rhs, n)
    free = np.arange(n) != anchor
    theta = np.full(n, theta_guess[anchor], dtype=np.float64)
    if n > 1:
        b_free = b[free] - L[free][:, [anchor]].toarray().ravel() * theta_guess[anchor]
        theta[free] = solve_normal(L[free][:, free], b_free, "heading")
    return theta


def chordal_headings(graph: PoseGraph, gps: GpsMeasurements) -> NDArray[np.float64]:
    """`(N,)` headings from one linear least squares over positions and heading vectors.

    With GPS the headings must see the fixes, and they do so only through positions far
    apart. Relaxing each heading to a free vector `r_i = (cos θ_i, sin θ_i)` makes both
    `p_k - p_i = [r_i] t_ik` and `r_k = R(θ_ik) r_i` linear, so positions, headings and the
    GPS priors `p_i = enu_i` are solved together (the chordal relaxation); `θ_i = arg r_i`.
    No unwrapping is needed, and GPS fixes the gauge.
    """
    n, m = graph.num_nodes, graph.num_edges
    i, k = graph.edge_i, graph.edge_k
    cov = graph.covariance()
    w_t = 2.0 / (cov[:, 0, 0] + cov[:, 1, 1])
    w_th = 1.0 / cov[:, 2, 2]
    tx, ty = graph.T_ik[:, 0], graph.T_ik[:, 1]
    ct, st = np.cos(graph.T_ik[:, 2]), np.sin(graph.T_ik[:, 2])
    ones = np.ones(m)
    # Unknowns per keyframe: x, y, c, s. Each block: (columns, coefficients) of m rows.
    blocks = [
        (
            [4 * k, 4 * i, 4 * i + 2, 4 * i + 3],
            [ones, -ones, -tx, ty],
            w_t,
        ),  # x_k - x_i - (c tx - s ty)
        (
            [4 * k + 1, 4 * i + 1, 4 * i + 2, 4 * i + 3],
            [ones, -ones, -ty, -tx],
            w_t,
        ),  # y: s tx + c ty
        ([4 * k + 2, 4 * i + 2, 4 * i + 3], [ones, -ct, st], w_th),  # c_k = ct c_i - st s_i
        ([4 * k + 3, 4 * i + 2, 4 * i + 3], [ones, -st, -ct], w_th),  # s_k = st c_i + ct s_i
    ]
    rows, cols, vals, weights = [], [], [], []
    for r0, (columns, coefficients, weight) in enumerate(blocks):
        for c, v in zip(columns, coefficients, strict=True):
            rows.append(r0 * m + np.arange(m))
            cols.append(c)
            vals.append(v)
        weights.append(weight)
    f, g = gps.keyframe, len(gps)
    for axis in (0, 1):
        rows.append(4 * m + axis * g + np.arange(g))
        cols.append(4 * f + axis)
        vals.append(np.ones(g))
        weights.append(gps.sigma_m**-2)
    rhs = np.concatenate([np.zeros(4 * m), gps.enu_m[:, 0], gps.enu_m[:, 1]])
    A = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(4 * m + 2 * g, 4 * n),
    )
    AtW = A.T.multiply(np.concatenate(weights)[None, :]).tocsr()
    z = solve_normal((AtW @ A).tocsc(), AtW @ rhs, "chordal heading")
    return np.arctan2(z[3::4], z[2::4])


def linear_positions(
    graph: PoseGraph,
    theta: NDArray[np.float64],
    anchor: int | None = 0,
    anchor_xy: NDArray | None = None,
    gps: GpsMeasurements | None = None,
) -> NDArray[np.float64]:
    """`(N, 2)` positions by weighted linear least squares given the headings `theta`.

    GPS fixes, if given, enter as position priors `p_i ≈ enu_i` with information `I/σ²`;
    they fix the translation, so then no keyframe needs to be held (`anchor=None`).
    """
    n = graph.num_nodes
    i, k = graph.edge_i, graph.edge_k
    _, info_t = _marginals(graph)
    # g2o's error is `R_ikᵀ (R_iᵀ (p_k - p_i) - t_ik)`: its information lives in the frame
    # rotated by θ_i + θ_ik, so that is the rotation that carries it to the global frame.
    c, s = np.cos(theta[i] + graph.T_ik[:, 2]), np.sin(theta[i] + graph.T_ik[:, 2])
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    W = R @ info_t @ R.transpose(0, 2, 1)  # information of p_k - p_i in the global frame
    d = rotate_batch(theta[i], graph.T_ik[:, :2])  # expected p_k - p_i
    # Block Laplacian: [W, -W; -W, W] on (i, k).
    r = np.array([0, 0, 1, 1])
    q = np.array([0, 1, 0, 1])
    rows, cols, vals = [], [], []
    for a_end, b_end, sign in ((i, i, 1.0), (k, k, 1.0), (i, k, -1.0), (k, i, -1.0)):
        rows.append((2 * a_end[:, None] + r[None]).ravel())
        cols.append((2 * b_end[:, None] + q[None]).ravel())
        vals.append(sign * W.reshape(-1, 4).ravel())
    H = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * n, 2 * n)
    ).tocsc()
    Wd = np.einsum("mij,mj->mi", W, d)
    g = np.zeros(2 * n)
    np.add.at(g, 2 * k, Wd[:, 0])
    np.add.at(g, 2 * k + 1, Wd[:, 1])
    np.add.at(g, 2 * i, -Wd[:, 0])
    np.add.at(g, 2 * i + 1, -Wd[:, 1])
    if gps is not None and len(gps):
        w = gps.sigma_m**-2
        dofs = np.concatenate([2 * gps.keyframe, 2 * gps.keyframe + 1])
        H = H + sp.coo_matrix((np.tile(w, 2), (dofs, dofs)), shape=H.shape).tocsc()
        g += np.bincount(dofs, np.concatenate([w * gps.enu_m[:, 0], w * gps.enu_m[:, 1]]), 2 * n)
    free = np.ones(2 * n, dtype=bool)
    xy = np.zeros(2 * n)
    if anchor is not None:
        xy0 = np.zeros(2) if anchor_xy is None else np.asarray(anchor_xy, dtype=np.float64)
        free[[2 * anchor, 2 * anchor + 1]] = False
        xy[~free] = xy0
        g = g - H[:, ~free] @ xy0
    if free.any():
        xy[free] = solve_normal(H[free][:, free], g[free], "position")
    return xy.reshape(n, 2)


@dataclass(frozen=True)
class GaussNewtonReport:
    iterations: int
    chi2_start: float
    chi2_end: float
    converged: bool


def _jacobians(graph: PoseGraph, poses: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Errors `(M, 3)` and their Jacobians `(M, 3, 3)` w.r.t. the global `(x, y, θ)` of i and k."""
    i, k = graph.edge_i, graph.edge_k
    e = edge_errors(graph, poses)
    th_i, th_m = poses[i, 2], graph.T_ik[:, 2]
    # t_e = R_mᵀ (R_iᵀ (t_k - t_i) - t_m), θ_e = θ_k - θ_i - θ_m.
    delta_t = rotate_batch(-th_i, poses[k, :2] - poses[i, :2])
    a = -(th_i + th_m)
    c, s = np.cos(a), np.sin(a)
    RmRi = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # R_mᵀ R_iᵀ
    cm, sm = np.cos(th_m), np.sin(th_m)
    # ∂t_e/∂θ_i = -R_mᵀ S t_Δ, with S the 90° rotation: S t = (-t_y, t_x).
    S_t = np.stack([-delta_t[:, 1], delta_t[:, 0]], -1)
    d_theta_i = -np.stack([cm * S_t[:, 0] + sm * S_t[:, 1], -sm * S_t[:, 0] + cm * S_t[:, 1]], -1)
    m = len(i)
    J_k = np.zeros((m, 3, 3))
    J_k[:, :2, :2] = RmRi
    J_k[:, 2, 2] = 1.0
    J_i = np.zeros((m, 3, 3))
    J_i[:, :2, :2] = -RmRi
    J_i[:, :2, 2] = d_theta_i
    J_i[:, 2, 2] = -1.0
    return e, J_i, J_k


def gps_chi2(gps: GpsMeasurements | None, poses: NDArray[np.float64]) -> float:
    """χ² of the GPS priors `Σ |p_i - enu_i|² / σ²` (0 without GPS)."""
    if gps is None or not len(gps):
        return 0.0
    r = poses[gps.keyframe, :2] - gps.enu_m
    return float(np.sum(r**2 * gps.sigma_m[:, None] ** -2))


def gauss_newton(
    graph: PoseGraph,
    poses: NDArray[np.float64],
    anchor: int | None = 0,
    max_iterations: int = 50,
    relative_tolerance: float = 1e-10,
    gps: GpsMeasurements | None = None,
) -> tuple[NDArray[np.float64], GaussNewtonReport]:
    """Polish `(N, 3)` poses to a minimum of g2o's χ², holding keyframe `anchor` fixed.

    With GPS the cost adds the position priors and `anchor` may be None (GPS fixes the frame).

    Levenberg-style damping: a step is taken only if it lowers χ², otherwise the damping
    grows and the step is retried, so χ² never rises. The normal matrix keeps one sparsity
    pattern (3x3 blocks of the graph's adjacency), analysed once.
    """
    n = graph.num_nodes
    poses = np.array(poses, dtype=np.float64)
    info = graph.information
    i, k = graph.edge_i, graph.edge_k

    def cost(p: NDArray) -> float:
        return chi2(graph, p) + gps_chi2(gps, p)

    current = cost(poses)
    start = current

    # Fixed triplet pattern of the lower triangle over the free unknowns.
    free_index = np.arange(3 * n)
    if anchor is not None:
        free_index -= 3 * (free_index >= 3 * anchor)
        free_index[3 * anchor : 3 * anchor + 3] = -1
    blk_r, blk_c = np.repeat(np.arange(3), 3), np.tile(np.arange(3), 3)
    pairs = ((i, i), (k, k), (i, k), (k, i))
    rows = np.concatenate([(3 * a[:, None] + blk_r[None]).ravel() for a, _ in pairs])
    cols = np.concatenate([(3 * b[:, None] + blk_c[None]).ravel() for _, b in pairs])
    rows, cols = free_index[rows], free_index[cols]
    keep = (rows >= 0) & (cols >= 0) & (rows >= cols)
    num_free = int(np.sum(free_index >= 0))
    diag = np.arange(num_free)
    has_gps = gps is not None and len(gps) > 0
    if has_gps:
        gps_w = np.repeat(gps.sigma_m**-2, 2)
        gps_dofs = free_index[np.column_stack([3 * gps.keyframe, 3 * gps.keyframe + 1]).ravel()]
        gps_keep = gps_dofs >= 0
    rows_all = np.concatenate([rows[keep], diag])
    cols_all = np.concatenate([cols[keep], diag])

    damping = 1e-8
    factor: SparseCholesky | None = None
    converged = False
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        e, J_i, J_k = _jacobians(graph, poses)
        J = {0: J_i, 1: J_k}
        g_full = np.zeros(3 * n)
        for node, Jn in ((i, J_i), (k, J_k)):
            v = np.einsum("mji,mjk,mk->mi", Jn, info, e)
            for c in range(3):
                g_full += np.bincount(3 * node + c, v[:, c], 3 * n)
        g = g_full[free_index >= 0]
        blocks = np.concatenate(
            [
                np.einsum("mji,mjl,mlk->mik", J[a], info, J[b]).ravel()
                for a, b in ((0, 0), (1, 1), (0, 1), (1, 0))
            ]
        )[keep]
        on_diag = rows[keep] == cols[keep]
        hessian_diag = np.bincount(rows[keep][on_diag], blocks[on_diag], num_free)
        gps_diag = 0.0
        if has_gps:  # priors p_i - enu_i: identity Jacobian on the position
            residual = (poses[gps.keyframe, :2] - gps.enu_m).ravel()
            g = g + np.bincount(gps_dofs[gps_keep], (gps_w * residual)[gps_keep], num_free)
            gps_diag = np.bincount(gps_dofs[gps_keep], gps_w[gps_keep], num_free)
            hessian_diag = hessian_diag + gps_diag
        while True:
            diagonal = gps_diag + damping * np.maximum(hessian_diag, 1e-12)
            values = np.concatenate([blocks, diagonal])
            if factor is None:
                factor = SparseCholesky(rows_all, cols_all, values, num_free, "Gauss-Newton")
            else:
                factor.refactor(values)
            step = np.zeros(3 * n)
            step[free_index >= 0] = -factor.solve(g)
            trial = poses + step.reshape(n, 3)
            trial[:, 2] = wrap_angle(trial[:, 2])
            value = cost(trial)
            if value <= current:
                break
            damping *= 10.0
            if damping > 1e8:
                value, trial = current, poses
                break
        decrease = current - value
        poses, current = trial, value
        damping = max(damping / 10.0, 1e-12)
        logger.debug("Gauss-Newton iteration %d: χ² %.6g", iteration, current)
        if decrease <= relative_tolerance * max(current, 1e-300):
            converged = True
            break
    return poses, GaussNewtonReport(iteration, start, current, converged)


def poses_from(theta: NDArray[np.float64], xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(N, 3)` poses from headings and positions, headings wrapped."""
    return np.column_stack([xy, wrap_angle(theta)])


def express_in_frame_of(poses: NDArray[np.float64], anchor: int = 0) -> NDArray[np.float64]:
    """Re-express poses in the frame of keyframe `anchor` (identity there)."""
    return compose_batch(inverse_batch(poses[anchor]), poses)
