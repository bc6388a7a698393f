"""Odometry from scan-to-map registration: an auxiliary pose per keyframe (DESIGN.md,
"Beyond the seed").

A scan-to-local-map odometry (KISS-ICP) places keyframe `k` at `y_k = x_k ⊕ a_k`: its true
pose `x_k` and a registration error `a_k` against the local map, nearly independent from
keyframe to keyframe, while the map itself drifts slowly. Its step `y_{k-1}⁻¹ y_k` then errs
by `a_k - a_{k-1} + w_k` (`w_k`: the map's drift over the step): consecutive steps' errors
anti-correlate (lag-1 correlation `-Σ_a / (Σ_w + 2 Σ_a)`, -0.5 without drift), and a sum
of `K` steps errs by `Σ w + a_K - a_0`, variance `K Σ_w + 2 Σ_a` instead of the
`K (Σ_w + 2 Σ_a)` a chain of independent steps claims. No covariance of independent steps is
right both per step and over long spans; the model is exact as a pose graph with one more
pose per keyframe (the odometry's registered pose `y_k`):

    odometry  y_{k-1} → y_k : the measured step, covariance Σ_w (the drift),
    tie       x_k → y_k     : identity, covariance Σ_a (the registration error),

closures and GPS fixes on the keyframes `x`. It is a plain pose graph, sparse and `O(N)`, so
every stage (seed, linear, Gauss-Newton, online) and every baseline solves it unchanged, and
eliminating the auxiliary poses gives back the keyframes' maximum-likelihood estimate under
the banded (MA(1)) covariance of the steps. With `Σ_a = 0` it is the usual chain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph, inverse_3x3


@dataclass(frozen=True)
class AuxiliaryGraph:
    """A pose graph with an auxiliary pose per keyframe (`with_auxiliary_poses`).

    Attributes:
        graph: `2N` nodes: the keyframes at indices `0..N-1` (GPS fixes keep their indices),
            their auxiliary (registered) poses at `N..2N-1`.
        num_keyframes: `N`.
    """

    graph: PoseGraph
    num_keyframes: int

    def keyframe_poses(self, poses: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(N, 3)` the keyframes' poses of a `(2N, 3)` solution of `graph`."""
        return np.asarray(poses, dtype=np.float64)[: self.num_keyframes]

    def initial_poses(self, keyframe_poses: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(2N, 3)` a start for `graph`: every auxiliary pose at its keyframe's."""
        p = np.asarray(keyframe_poses, dtype=np.float64).reshape(-1, 3)
        return np.concatenate([p, p])


def with_auxiliary_poses(
    graph: PoseGraph,
    drift_covariance: NDArray[np.float64],
    registration_covariance: NDArray[np.float64],
) -> AuxiliaryGraph:
    """The graph with the odometry moved onto auxiliary poses (module docstring).

    Args:
        graph: `N` keyframes; its `EdgeKind.ODOMETRY` constraints (between consecutive
            keyframes, either direction) are the odometry.
        drift_covariance: `(M_odo, 3, 3)` `Σ_w` of each odometry constraint, in their order.
        registration_covariance: `(N, 3, 3)` `Σ_a` per keyframe, in its frame.

    Raises:
        InputError: shapes that do not match the graph, or a covariance that is not SPD.
    """
    n = graph.num_nodes
    odometry = np.flatnonzero(graph.kind == EdgeKind.ODOMETRY)
    drift = np.asarray(drift_covariance, dtype=np.float64).reshape(-1, 3, 3)
    registration = np.asarray(registration_covariance, dtype=np.float64).reshape(-1, 3, 3)
    if len(drift) != len(odometry) or len(registration) != n:
        raise InputError(
            f"the auxiliary model needs a drift covariance per odometry constraint ({len(odometry)}"
            f" here, {len(drift)} given) and a registration covariance per keyframe ({n} here, "
            f"{len(registration)} given)"
        )
    i, k = graph.edge_i.copy(), graph.edge_k.copy()
    information = graph.information.copy()
    i[odometry] += n
    k[odometry] += n
    information[odometry] = inverse_3x3(drift)
    keyframes = np.arange(n)
    ids = np.concatenate([graph.node_ids, graph.node_ids.max() + 1 + keyframes])
    augmented = PoseGraph.from_edges(
        ids,
        ids[np.concatenate([i, keyframes])],
        ids[np.concatenate([k, keyframes + n])],
        np.concatenate([graph.T_ik, np.zeros((n, 3))]),
        information=np.concatenate([information, inverse_3x3(registration)]),
        kind=np.concatenate([graph.kind, np.full(n, EdgeKind.LOOP, dtype=np.int8)]),
        initial_poses=None
        if graph.initial_poses is None
        else np.concatenate([graph.initial_poses, graph.initial_poses]),
    )
    return AuxiliaryGraph(augmented, n)


def split_step_covariance(
    step_covariance: NDArray[np.float64], long_run_ratio: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """`Σ_w` per step `(M, 3, 3)` and `Σ_a` per keyframe `(M + 1, 3, 3)` from each step's
    marginal covariance `V` `(M, 3, 3)` (what one step errs by, `Σ_w + Σ_a + Σ_a`) and the
    long-run ratio `r` `(M, 3)` or `(3,)` per axis (`Var(Σ_K e) / (K Var e)` for large `K`:
    `Σ_w / V`).

    `Σ_w = S V S` with `S = diag(√r)`, and each keyframe's `Σ_a` half of what its steps' `V`
    leave (`(V - Σ_w) / 2`, averaged over its one or two steps, eigenvalues floored at a
    millionth of `V`'s so that the tie stays SPD): a step then claims its own variance `V`,
    and `K` steps `K Σ_w + 2 Σ_a`, the long run's.
    """
    V = np.asarray(step_covariance, dtype=np.float64).reshape(-1, 3, 3)
    m = len(V)
    r = np.broadcast_to(np.asarray(long_run_ratio, dtype=np.float64), (m, 3))
    if m == 0 or np.any(~np.isfinite(r)) or np.any(r <= 0) or np.any(r > 1):
        raise InputError("the long-run ratio is a fraction in (0, 1] per axis, one step at least")
    s = np.sqrt(r)
    drift = V * s[:, :, None] * s[:, None, :]
    rest = 0.5 * (V - drift)
    registration = np.zeros((m + 1, 3, 3))
    count = np.zeros(m + 1)
    registration[:-1] += rest
    registration[1:] += rest
    count[:-1] += 1
    count[1:] += 1
    registration /= count[:, None, None]
    w, U = np.linalg.eigh(0.5 * (registration + np.swapaxes(registration, 1, 2)))
    floor = 1e-6 * np.concatenate([np.trace(V, axis1=1, axis2=2), [np.trace(V[-1])]]) / 3.0
    w = np.maximum(w, floor[:, None])
    registration = np.einsum("nij,nj,nkj->nik", U, w, U)
    return drift, registration
