"""Levenberg-Marquardt on g2o's χ²: the polish that the "gauss-newton" stage runs.

A trust-region Gauss-Newton: each iteration solves `(H + λ D) δ = -g` (`D` the diagonal of
`H`, Marquardt's scaling), compares the decrease of χ² with the one its quadratic model
predicts (the gain ratio ρ) and adapts λ by Nielsen's rule (grow it after a rejected step,
shrink it by up to 3x after a good one). It stops with a reason:

- "converged": an accepted step gained less than `relative_tolerance` of χ² while nearly
  undamped, or χ² is at the round-off of the poses, or no step is accepted but the
  undamped Gauss-Newton step predicts no gain beyond that tolerance either;
- "max-iterations": the iteration budget ran out while χ² was still falling;
- "damping-exhausted": no step was accepted even with the largest damping, and the
  undamped model still predicts a decrease: *not* converged (the answer is the best seen).

χ² never rises. The normal matrix keeps one sparsity pattern (`PosePattern`), analysed once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.cost import chi2, edge_errors
from linslam.gps import GpsMeasurements
from linslam.graph import PoseGraph
from linslam.pose_system import PosePattern
from linslam.se2 import rotate_batch, wrap_angle

logger = logging.getLogger(__name__)

#: λ starts here (relative to the diagonal of H): the first step is nearly Gauss-Newton's.
INITIAL_DAMPING = 1e-8
#: Beyond this λ a step is a gradient step of relative length ~1e-16: nothing is left to try.
MAX_DAMPING = 1e16
#: The undamped check of a stop uses this λ (it only keeps a singular H factorable).
CHECK_DAMPING = 1e-12


@dataclass(frozen=True)
class LevenbergMarquardtReport:
    """What one polish did: iterations (accepted or not), χ² before and after, why it stopped."""

    iterations: int
    chi2_start: float
    chi2_end: float
    converged: bool
    stop_reason: str = "converged"
    rejected_steps: int = 0


def linearise(graph: PoseGraph, poses: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Errors `(M, 3)` at `poses` and their Jacobians in `PosePattern.assemble`'s form:
    `φ = -(θ_i + θ_m)` `(M,)` and `a = ∂t_e/∂θ_i` `(M, 2)`."""
    i, k = graph.edge_i, graph.edge_k
    e = edge_errors(graph, poses)
    th_i, th_m = poses[i, 2], graph.T_ik[:, 2]
    # t_e = R_mᵀ (R_iᵀ (t_k - t_i) - t_m), θ_e = θ_k - θ_i - θ_m.
    delta_t = rotate_batch(-th_i, poses[k, :2] - poses[i, :2])
    cm, sm = np.cos(th_m), np.sin(th_m)
    # ∂t_e/∂θ_i = -R_mᵀ S t_Δ, with S the 90° rotation: S t = (-t_y, t_x).
    S0, S1 = -delta_t[:, 1], delta_t[:, 0]
    a = -np.column_stack([cm * S0 + sm * S1, -sm * S0 + cm * S1])
    return e, -(th_i + th_m), a


def pose_jacobians(graph: PoseGraph, poses: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Errors `(M, 3)` and their Jacobians `(M, 3, 3)` w.r.t. the global `(x, y, θ)` of i and k."""
    e, phi, a = linearise(graph, poses)
    c, s = np.cos(phi), np.sin(phi)
    m = len(e)
    J_k = np.zeros((m, 3, 3))
    J_k[:, :2, :2] = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    J_k[:, 2, 2] = 1.0
    J_i = -J_k
    J_i[:, :2, 2] = a
    return e, J_i, J_k


def gps_chi2(gps: GpsMeasurements | None, poses: NDArray[np.float64]) -> float:
    """χ² of the GPS priors `Σ |p_i - enu_i|² / σ²` (0 without GPS)."""
    if gps is None or not len(gps):
        return 0.0
    r = poses[gps.keyframe, :2] - gps.enu_m
    return float(np.sum(r**2 * gps.sigma_m[:, None] ** -2))


def round_off_chi2(graph: PoseGraph, poses: NDArray[np.float64]) -> float:
    """The χ² that errors at the round-off of the poses would score: below it nothing is left.

    An error computed from coordinates of size `P` carries about `8 ε (1 + P)` of round-off
    (a few operations, each `ε` relative); weighted by each constraint's largest information.
    """
    size = 1.0 + float(np.abs(poses[:, :2]).max(initial=0.0))
    largest = np.abs(graph.information).max(axis=(1, 2)).sum()
    return float(3.0 * largest * (8.0 * np.finfo(float).eps * size) ** 2)


def levenberg_marquardt(
    graph: PoseGraph,
    poses: NDArray[np.float64],
    anchor: int | None = 0,
    max_iterations: int = 200,
    relative_tolerance: float = 1e-10,
    gps: GpsMeasurements | None = None,
    pattern: PosePattern | None = None,
) -> tuple[NDArray[np.float64], LevenbergMarquardtReport]:
    """Polish `(N, 3)` poses to a minimum of g2o's χ², holding keyframe `anchor` fixed.

    With GPS the cost adds the position priors and `anchor` may be None (GPS fixes the frame).
    `pattern` may be shared with other solves on the same graph and anchor (one analysis).
    """
    poses = np.array(poses, dtype=np.float64)
    info = graph.information
    pattern = pattern or PosePattern(graph, anchor)

    def cost(p: NDArray) -> float:
        return chi2(graph, p) + gps_chi2(gps, p)

    current = start = cost(poses)
    floor = round_off_chi2(graph, poses)
    has_gps = gps is not None and len(gps) > 0
    if has_gps:
        gps_w = np.repeat(gps.sigma_m**-2, 2)
        gps_dofs = pattern.free_index[
            np.column_stack([3 * gps.keyframe, 3 * gps.keyframe + 1]).ravel()
        ]
        gps_keep = gps_dofs >= 0
    damping, growth = INITIAL_DAMPING, 2.0
    iteration = rejected = 0
    stop = "max-iterations"

    def linearised(p):
        e, phi, a = linearise(graph, p)
        blocks, g = pattern.assemble(phi, a, info, e)
        diagonal = pattern.hessian_diagonal(blocks)
        prior = np.zeros(pattern.num_free)
        if has_gps:  # priors p_i - enu_i: identity Jacobian on the position
            residual = (p[gps.keyframe, :2] - gps.enu_m).ravel()
            g = g + np.bincount(gps_dofs[gps_keep], (gps_w * residual)[gps_keep], pattern.num_free)
            prior = np.bincount(gps_dofs[gps_keep], gps_w[gps_keep], pattern.num_free)
        return blocks, g, np.maximum(diagonal + prior, 1e-12), prior

    def step_for(lam, blocks, g, scale, prior):
        factor = pattern.factor(blocks, prior + lam * scale, "Levenberg-Marquardt")
        delta = -factor.solve(g)
        # The model's decrease: with (H + λD) δ = -g, -(2gᵀδ + δᵀHδ) = -gᵀδ + λ δᵀDδ.
        predicted = float(-g @ delta + lam * (delta * scale) @ delta)
        return delta, predicted

    def undamped_gain(blocks, g, scale, prior) -> float:
        return step_for(CHECK_DAMPING, blocks, g, scale, prior)[1]

    if current <= floor:
        return poses, LevenbergMarquardtReport(0, start, current, True, "converged", 0)
    blocks, g, scale, prior = linearised(poses)
    while iteration < max_iterations:
        iteration += 1
        delta, predicted = step_for(damping, blocks, g, scale, prior)
        trial = poses + pattern.full_step(delta)
        trial[:, 2] = wrap_angle(trial[:, 2])
        value = cost(trial)
        gain = current - value
        if not np.isfinite(value) or gain <= 0.0:
            rejected += 1
            damping *= growth
            growth *= 2.0
            if damping > MAX_DAMPING:
                converged = undamped_gain(blocks, g, scale, prior) <= (
                    relative_tolerance * current + floor
                )
                stop = "converged" if converged else "damping-exhausted"
                break
            continue
        rho = gain / predicted if predicted > 0.0 else 1.0
        poses, current = trial, value
        logger.debug("LM iteration %d: χ² %.9g, λ %.2g, ρ %.3f", iteration, current, damping, rho)
        small = gain <= relative_tolerance * current or current <= floor
        # Nielsen's rule: shrink λ by up to 3x after a step the model predicted well (ρ ≈ 1),
        # keep it after a poor one (ρ ≈ 0); the floor only keeps λ a number.
        damping = max(damping * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 1e-15)
        growth = 2.0
        blocks, g, scale, prior = linearised(poses)
        # A small gain means convergence only when the step was not held back: with λ ≤ 1
        # the damping is at most H's own diagonal, a step of the Gauss-Newton step's order;
        # otherwise the undamped model must confirm that nothing more is to be gained.
        if small and (
            current <= floor
            or damping <= 1.0
            or undamped_gain(blocks, g, scale, prior) <= relative_tolerance * current + floor
        ):
            stop = "converged"
            break
    return poses, LevenbergMarquardtReport(
        iteration, start, current, stop == "converged", stop, rejected
    )
