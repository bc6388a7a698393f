"""The covariance of a loop closure from what its registration sees: residuals and map smear.

A closure registers keyframe k's scan onto a local map around keyframe i: i's scan and its
neighbours' (`LoopClosureConfig.local_map_keyframes` on each side), placed in i's frame by
the front-end's odometry. Two errors move the answer:

- the residuals' own noise, `σ_r² H⁻¹` (what the fit's residuals and geometry say);
- the neighbours' placement errors: every point of neighbour j is off by the error `e_j` of
  the odometry chain from i to j, shared by all its points, so it does not average out over
  the points as the residuals' noise does. Linearised, a shift `Δq_m` of matched map point
  `m` moves the answer by `H⁻¹ Σ_m w_m J_m n_mᵀ Δq_m`; with `Δq_m = [I, q_m^⊥] e_j` (e_j a
  left perturbation in i's frame) that is `H⁻¹ Σ_j B_j e_j`. The chain's error is a sum of
  its steps' errors, each step s's (right perturbation, its covariance `C_s` as the
  odometry constraint has it) entering as `±Ad(T_is) ε_s`, so the smear's covariance is
  `H⁻¹ (Σ_s G_s C_s G_sᵀ) H⁻¹`, `G_s = ±(Σ_{j beyond s} B_j) Ad(T_is)`.

Both terms come from the run itself (its scans, its odometry covariances), none from a
constant fitted on one world: the odometry's covariances are measured the same way
(`frontends.uncertainty.RegistrationNoise`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from frontends.point_to_line import InlierTerms


def adjoint(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """SE(2) adjoint of `(x, y, θ)`: `T exp(ε) = exp(Ad(T) ε) T`."""
    x, y, theta = (float(v) for v in T)
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, y], [s, c, -x], [0.0, 0.0, 1.0]])


def map_smear_covariance(
    terms: InlierTerms,
    map_xy: NDArray[np.float64],
    sources: NDArray[np.intp],
    i: int,
    T_i_keyframes: dict[int, NDArray[np.float64]],
    step_covariances: Sequence[NDArray[np.float64]],
    step_correlation: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """3x3 covariance (right perturbation of `T_ik`) of the closure from its map's smear.

    Args:
        terms: the registration's inlier terms at its answer (`point_to_line.inlier_terms`).
        map_xy: `(M, 2)` the local map's points in i's frame; `sources` `(M,)` the keyframe
            each came from.
        T_i_keyframes: pose `(x, y, θ)` in i's frame of every keyframe of the map.
        step_covariances: `step_covariances[s - 1]` is the odometry step `s-1 -> s`'s 3x3.
        step_correlation: per axis (x, y, θ), the correlation of consecutive steps' errors
            (`RegistrationNoise.step_correlation`); None: independent steps.
    """
    information = terms.information
    if len(terms.matched) == 0:
        return np.zeros((3, 3))
    q = map_xy[terms.matched]
    n = terms.normals
    # n_mᵀ [I, q_m^⊥]: how a shift of the map point's keyframe moves its residual
    row = np.column_stack([n[:, 0], n[:, 1], -n[:, 0] * q[:, 1] + n[:, 1] * q[:, 0]])
    weighted = terms.J * terms.weights[:, None]
    source = sources[terms.matched]
    keyframes = sorted(T_i_keyframes)
    B = {j: weighted[source == j].T @ row[source == j] for j in keyframes if j != i}
    G: dict[int, NDArray[np.float64]] = {}  # step s (s-1 -> s): how its error moves the answer
    after = np.zeros((3, 3))  # Σ B_j over the keyframes beyond step s on i's far side
    for s in reversed([j for j in keyframes if j > i]):
        after = after + B[s]
        G[s] = after @ adjoint(T_i_keyframes[s])
    before = np.zeros((3, 3))  # Σ B_j over the keyframes before step s on i's near side
    for s in [j for j in keyframes if keyframes[0] < j <= i]:
        before = before + B[s - 1]
        G[s] = -before @ adjoint(T_i_keyframes[s])
    rho = np.zeros(3) if step_correlation is None else np.asarray(step_correlation, float)
    total = np.zeros((3, 3))
    for s, G_s in G.items():
        C_s = step_covariances[s - 1]
        total += G_s @ C_s @ G_s.T
        if s + 1 in G:
            # consecutive steps' errors correlate (registrations against a shared local
            # map): per axis ρ σ_s σ_s+1, the frames 0.5 m apart taken as one
            sigma = np.sqrt(np.diag(C_s) * np.diag(step_covariances[s]))
            cross = G_s @ np.diag(rho * sigma) @ G[s + 1].T
            total += cross + cross.T
    try:
        inverse = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        inverse = np.linalg.pinv(information)
    cov = inverse @ total @ inverse
    return 0.5 * (cov + cov.T)


def covering_covariance(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """A covariance at least `a` and at least `b` (`C ⪰ a`, `C ⪰ b`): in `a`'s whitened
    frame, `b`'s eigenvalues raised to 1 (the smallest such one with their joint eigenvectors).

    Two error models of one closure, each right where the other is blind, are covered by it:
    its uncertainty ellipsoid holds both of theirs, and it equals either where that one holds
    the other."""
    a = 0.5 * (a + a.T)
    b = 0.5 * (b + b.T)
    values, vectors = np.linalg.eigh(a)
    root = vectors @ np.diag(np.sqrt(np.maximum(values, 0.0))) @ vectors.T
    inverse_root = vectors @ np.diag(1.0 / np.sqrt(np.maximum(values, 1e-300))) @ vectors.T
    w_values, w_vectors = np.linalg.eigh(inverse_root @ b @ inverse_root)
    whitened = w_vectors @ np.diag(np.maximum(w_values, 1.0)) @ w_vectors.T
    cover = root @ whitened @ root
    return 0.5 * (cover + cover.T)
