"""The cost every method is scored on: g2o's χ² (see DESIGN.md, "Cost definition").

For each constraint the error is the `(x, y, θ)` of `T_ik⁻¹ · T_i⁻¹ · T_k` with θ wrapped,
weighted by the constraint's full information matrix.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linslam.graph import PoseGraph
from linslam.se2 import between_batch


def edge_errors(graph: PoseGraph, poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(M, 3)` errors `T_ik_measured⁻¹ · T_ik_estimated` of every constraint."""
    poses = np.asarray(poses, dtype=np.float64)
    T_ik_estimated = between_batch(poses[graph.edge_i], poses[graph.edge_k])
    return between_batch(graph.T_ik, T_ik_estimated)


def edge_chi2(graph: PoseGraph, poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(M,)` χ² of every constraint: `eᵀ Ω e`."""
    e = edge_errors(graph, poses)
    return np.einsum("mi,mij,mj->m", e, graph.information, e)


def chi2(graph: PoseGraph, poses: NDArray[np.float64]) -> float:
    """The total g2o χ² of `(N, 3)` poses (keyframe order) on `graph`."""
    return float(edge_chi2(graph, poses).sum())
