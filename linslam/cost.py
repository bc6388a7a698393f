"""The cost every method is scored on: g2o's χ² (see DESIGN.md, "Cost definition").

For each constraint the error is the `(x, y, θ)` of `T_ik⁻¹ · T_i⁻¹ · T_k` with θ wrapped,
weighted by the constraint's full information matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.graph import PoseGraph
from linslam.se2 import wrap_angle


def edge_errors(graph: PoseGraph, poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(M, 3)` errors `T_ik_measured⁻¹ · T_ik_estimated` of every constraint.

    In closed form, `R_mᵀ (R_iᵀ (p_k - p_i) - t_m)` and `wrap(θ_k - θ_i - θ_m)`: the same
    numbers as composing the SE(2) batches to round-off (~1e-16 relative), with two
    rotations per constraint instead of six (χ² is evaluated after every stage).
    """
    poses = np.asarray(poses, dtype=np.float64)
    i, k = graph.edge_i, graph.edge_k
    dx, dy = poses[k, 0] - poses[i, 0], poses[k, 1] - poses[i, 1]
    ci, si = np.cos(poses[i, 2]), np.sin(poses[i, 2])
    T = graph.T_ik
    ux, uy = ci * dx + si * dy - T[:, 0], ci * dy - si * dx - T[:, 1]
    cm, sm = np.cos(T[:, 2]), np.sin(T[:, 2])
    e = np.empty((graph.num_edges, 3))
    e[:, 0] = cm * ux + sm * uy
    e[:, 1] = cm * uy - sm * ux
    e[:, 2] = wrap_angle(poses[k, 2] - poses[i, 2] - T[:, 2])
    return e


def edge_chi2(graph: PoseGraph, poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(M,)` χ² of every constraint: `eᵀ Ω e`."""
    e = edge_errors(graph, poses)
    return np.einsum("mi,mij,mj->m", e, graph.information, e)


def chi2(graph: PoseGraph, poses: NDArray[np.float64]) -> float:
    """The total g2o χ² of `(N, 3)` poses (keyframe order) on `graph`."""
    return float(edge_chi2(graph, poses).sum())


#: Level of the consistency test: the chance that the optimum of a graph whose noise model
#: is right fails it (for the total, and for the worst edge after a Bonferroni correction).
CONSISTENCY_LEVEL = 1e-3


@dataclass(frozen=True)
class Consistency:
    """Whether poses explain a graph as its noise model predicts (`chi2_consistency`)."""

    chi2: float
    dof: int
    chi2_bound: float
    max_edge_chi2: float
    edge_bound: float

    @property
    def consistent(self) -> bool:
        return self.chi2 <= self.chi2_bound and self.max_edge_chi2 <= self.edge_bound


def chi2_consistency(
    graph: PoseGraph, poses: NDArray[np.float64], per_edge: NDArray[np.float64] | None = None
) -> Consistency:
    """The χ² test of an answer against the graph's own noise model.

    At the optimum of a graph whose information matrices are right, χ² is about χ² with
    `3M - 3(N - 1)` degrees of freedom and every edge's χ² at most χ²(3): the bounds are
    their `1 - CONSISTENCY_LEVEL` points (the edge's with a Bonferroni correction over the
    `M` edges). A local minimum usually breaks one of them; a graph whose information is
    overconfident breaks them everywhere (then nothing can be concluded from passing).
    `per_edge`: `edge_chi2(graph, poses)` when the caller has it already.
    """
    from scipy.special import gammainccinv  # scipy.stats would take seconds to import

    def upper_point(probability: float, dof: int) -> float:  # χ²(dof).isf(probability)
        return float(2.0 * gammainccinv(0.5 * dof, probability))

    per_edge = edge_chi2(graph, poses) if per_edge is None else per_edge
    m = graph.num_edges
    dof = max(1, 3 * m - 3 * (graph.num_nodes - 1))
    return Consistency(
        chi2=float(per_edge.sum()),
        dof=dof,
        chi2_bound=upper_point(CONSISTENCY_LEVEL, dof),
        max_edge_chi2=float(per_edge.max(initial=0.0)),
        edge_bound=upper_point(CONSISTENCY_LEVEL / max(m, 1), 3),
    )
