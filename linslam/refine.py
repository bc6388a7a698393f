"""Refinement stages after the seed (DESIGN.md, "Beyond the seed").

The similarity relaxation loses absolute lengths along the chain, so the seed's raw answer
is far from the maximum-likelihood one on real data. The linear stage recovers most of it
with three linear least-squares solves and no initial guess (step 2 repeated at most twice
where the answer fails the noise model's χ² test, `linslam.solver.linear_stage`):

1. `linear_headings`: `θ_k - θ_i = θ_ik + 2π n_ik`, the integers `n_ik` from a heading
   estimate (`linslam.unwrapping` chooses which);
2. `joint_heading_correction`: the headings once more, now with the translations: every
   constraint's `p_k - p_i = R(θ_i) t_ik` linearised about the headings of step 1, solved
   together with the heading rows over positions and heading corrections (the second
   phase of LAGO, Carlone et al. 2014). Heading-only estimates ignore what the translations
   say about rotations; with heading noise of 0.1-0.3 rad that is most of what is known;
3. `linear_positions`: given the headings, `p_k - p_i = R(θ_i) t_ik` is linear in the
   positions; least squares with each constraint's translation information, rotated.

`levenberg_marquardt` (`linslam.levenberg_marquardt`) then polishes to a minimum of g2o's χ².
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.cost import chi2
from linslam.gps import GpsMeasurements
from linslam.graph import PoseGraph
from linslam.levenberg_marquardt import LevenbergMarquardtReport, levenberg_marquardt
from linslam.pose_system import PosePattern, PositionPattern
from linslam.se2 import compose_batch, inverse_batch, rotate_batch, wrap_angle
from linslam.sparse import solve_normal
from linslam.unwrapping import HeadingLaplacian, turns_from

#: Kept names: the polish was a damped Gauss-Newton before it became a trust region.
GaussNewtonReport = LevenbergMarquardtReport
gauss_newton = levenberg_marquardt


def _marginals(graph: PoseGraph) -> tuple[NDArray, NDArray]:
    """Heading precision `1/Σ_θθ` `(M,)` and translation information `inv(Σ_tt)` `(M, 2, 2)`."""
    cov = graph.covariance()
    return 1.0 / cov[:, 2, 2], np.linalg.inv(cov[:, :2, :2])


def linear_headings(graph: PoseGraph, theta_guess: NDArray[np.float64], anchor: int = 0) -> NDArray:
    """`(N,)` headings by weighted linear least squares, unwrapped by `theta_guess`.

    The result is continuous (not wrapped); keyframe `anchor` keeps its guessed heading.
    """
    system = HeadingLaplacian(graph, anchor)
    return system.solve(turns_from(graph, theta_guess), theta_guess[anchor])


def joint_heading_correction(
    graph: PoseGraph,
    theta: NDArray[np.float64],
    anchor: int | None = 0,
    pattern: PosePattern | None = None,
    gps: GpsMeasurements | None = None,
) -> NDArray[np.float64]:
    """`(N,)` headings corrected by what the translations say, in one linear solve.

    Linearised about `theta`, each constraint's g2o error is linear in the positions `p`
    and in heading corrections `δ`: `R_mᵀ [R(θ_i)ᵀ (p_k - p_i) - (I + δ_i S) t_m]` and
    `δ_k - δ_i - wrap(θ_m - θ_k + θ_i)` (S the 90° rotation; the rotation is linearised at
    the measured translation, so nothing depends on positions not yet known). One weighted
    least squares with the full information over `(p, δ)`, keyframe `anchor` held, gives
    `δ`; `(I + δ S)` is a rotation by `atan δ` (and a scale), so `θ + atan δ` is returned.
    Heading rows are wrapped: `theta` only needs to be right to well within π on every
    constraint, which the unwrapped least squares of `linear_headings` is. With `gps` the
    fixes enter as position priors `p_j = enu_j` (`1/σ²`) and fix the gauge (`anchor=None`):
    the same correction for the chordal headings of the GPS stage.
    """
    if graph.num_nodes == 1:
        return np.array(theta, dtype=np.float64)
    i, k = graph.edge_i, graph.edge_k
    t_m, th_m = graph.T_ik[:, :2], graph.T_ik[:, 2]
    cm, sm = np.cos(th_m), np.sin(th_m)
    # R_mᵀ t_m and the derivative of the error by δ_i, -R_mᵀ S t_m (S t = (-t_y, t_x)).
    Rm_t = np.column_stack([cm * t_m[:, 0] + sm * t_m[:, 1], -sm * t_m[:, 0] + cm * t_m[:, 1]])
    a = np.column_stack([Rm_t[:, 1], -Rm_t[:, 0]])  # -R_mᵀ S t_m = -S R_mᵀ t_m
    # The error at p = 0, δ = 0 (the model is linear in p, so any p would do).
    e = np.column_stack([-Rm_t, wrap_angle(theta[k] - theta[i] - th_m)])
    pattern = pattern or PosePattern(graph, anchor)
    values, g = pattern.assemble(-(theta[i] + th_m), a, graph.information, e)
    prior = np.zeros(pattern.num_free)
    if gps is not None and len(gps):  # p_j - enu_j at p = 0: gradient -w enu_j, Hessian w
        dofs = pattern.free_index[np.concatenate([3 * gps.keyframe, 3 * gps.keyframe + 1])]
        w = np.tile(gps.sigma_m**-2, 2)
        keep = dofs >= 0
        enu = np.concatenate([gps.enu_m[:, 0], gps.enu_m[:, 1]])
        g = g - np.bincount(dofs[keep], (w * enu)[keep], pattern.num_free)
        prior = np.bincount(dofs[keep], w[keep], pattern.num_free)
    factor = pattern.factor(values, prior, "joint heading correction")
    x = pattern.full_step(-factor.solve(g))
    return np.asarray(theta, dtype=np.float64) + np.arctan(x[:, 2])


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
    pattern: PositionPattern | None = None,
) -> NDArray[np.float64]:
    """`(N, 2)` positions by weighted linear least squares given the headings `theta`.

    GPS fixes, if given, enter as position priors `p_i ≈ enu_i` with information `I/σ²`;
    they fix the translation, so then no keyframe needs to be held (`anchor=None`).
    `pattern` may be shared by solves of the same graph and anchor (one analysis).
    """
    i = graph.edge_i
    cov = graph.covariance()
    # The translation block of the covariance, inverted (2x2 by the adjugate).
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * d - b * b
    i00, i01, i11 = d / det, -b / det, a / det
    # g2o's error is `R_ikᵀ (R_iᵀ (p_k - p_i) - t_ik)`: its information lives in the frame
    # rotated by θ_i + θ_ik, so that is the rotation that carries it to the global frame.
    angle = theta[i] + graph.T_ik[:, 2]
    c, s = np.cos(angle), np.sin(angle)
    cc, ss, cs = c * c, s * s, c * s
    W = np.empty((graph.num_edges, 2, 2))
    W[:, 0, 0] = cc * i00 - 2.0 * cs * i01 + ss * i11  # R Λ Rᵀ
    W[:, 1, 1] = ss * i00 + 2.0 * cs * i01 + cc * i11
    W[:, 0, 1] = W[:, 1, 0] = cs * i00 + (cc - ss) * i01 - cs * i11
    # R Λ Rᵀ = Λ exactly when Λ is a multiple of I: then the weights do not depend on the
    # headings at all, and a shared `pattern` keeps its factor (no refactorisation).
    isotropic = (i01 == 0.0) & (i00 == i11)
    W[isotropic, 0, 0] = W[isotropic, 1, 1] = i00[isotropic]
    W[isotropic, 0, 1] = W[isotropic, 1, 0] = 0.0
    expected = rotate_batch(theta[i], graph.T_ik[:, :2])  # p_k - p_i
    pattern = pattern or PositionPattern(graph, anchor)
    if gps is not None and len(gps):
        w = np.tile(gps.sigma_m**-2, 2)
        dofs = np.concatenate([2 * gps.keyframe, 2 * gps.keyframe + 1])
        values = np.concatenate([gps.enu_m[:, 0], gps.enu_m[:, 1]])
        return pattern.solve(W, expected, dofs, w, values)
    xy = pattern.solve(W, expected)
    if anchor is not None and anchor_xy is not None:
        xy = xy + np.asarray(anchor_xy, dtype=np.float64)  # the least squares is translation-free
    return xy


#: A variable-projection pass that raises χ² is halved at most this often: a step along a
#: descent direction that still raises χ² at an eighth of its length is no longer worth
#: more than Levenberg-Marquardt's own damped steps, which take over.
BACKTRACKS = 3


def variable_projection(
    graph: PoseGraph,
    poses: NDArray[np.float64],
    max_passes: int = 20,
    relative_gain: float = 1e-3,
    pattern: PosePattern | None = None,
    positions: PositionPattern | None = None,
) -> tuple[NDArray[np.float64], int]:
    """Headings corrected again and again, positions re-solved exactly after each pass.

    Given the headings, the positions are a linear least squares, so the problem separates:
    Gauss-Newton on the headings alone, the positions projected out (variable projection,
    Golub and Pereyra), here with `joint_heading_correction` as its step. It crosses long,
    curved valleys of χ² (large heading noise) in a few passes where Levenberg-Marquardt on
    all unknowns creeps for hundreds of iterations. A pass is kept only if it lowers χ²
    (its heading step halved up to `BACKTRACKS` times until it does); passes stop when one
    gains less than `relative_gain` of χ² (Levenberg-Marquardt then finishes the job) or
    after `max_passes`. Keyframe 0 is held; returns the poses and the passes kept.
    """
    best = np.asarray(poses, dtype=np.float64)
    best_chi2 = chi2(graph, best)
    pattern = pattern or PosePattern(graph, 0)
    positions = positions or PositionPattern(graph, 0)
    kept = 0
    for _ in range(max_passes):
        step = joint_heading_correction(graph, best[:, 2], 0, pattern) - best[:, 2]
        for halving in range(BACKTRACKS + 1):
            theta = best[:, 2] + step * 0.5**halving
            xy = linear_positions(graph, theta, 0, best[0, :2], pattern=positions)
            candidate = poses_from(theta, xy)
            value = chi2(graph, candidate)
            if value < best_chi2:
                break
        else:
            break
        gain = best_chi2 - value
        best, best_chi2, kept = candidate, value, kept + 1
        if gain < relative_gain * value:
            break
    return best, kept


def poses_from(theta: NDArray[np.float64], xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(N, 3)` poses from headings and positions, headings wrapped."""
    return np.column_stack([xy, wrap_angle(theta)])


def express_in_frame_of(poses: NDArray[np.float64], anchor: int = 0) -> NDArray[np.float64]:
    """Re-express poses in the frame of keyframe `anchor` (identity there)."""
    return compose_batch(inverse_batch(poses[anchor]), poses)
