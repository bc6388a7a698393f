"""Feeding a chain pose graph to an online back-end through its public API, as a front-end
would: keyframe by keyframe, each constraint once both its keyframes exist."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from linslam import SE2, PoseGraph
from linslam.graph import EdgeKind
from linslam.online import stream_order


def feed_keyframes(
    backend, graph: PoseGraph, skip: frozenset[int] = frozenset(), ids: dict | None = None
) -> Iterator[int]:
    """Feed a chain graph through the public API (covariances), keyframe by keyframe: yields
    each keyframe's index once it and the constraints it completes are in. Graph edges in
    `skip` are left out; `ids`, if given, maps each graph edge sent to the id it was given."""
    odometry, arrivals = stream_order(graph)
    cov = graph.covariance()
    for j in range(graph.num_nodes):
        if j == 0:
            backend.add_keyframe(SE2(), np.eye(3))
        else:
            backend.add_keyframe(SE2.from_array(graph.T_ik[odometry[j]]), cov[odometry[j]])
        for e in arrivals[j]:
            if int(e) in skip:
                continue
            given = backend.add_constraint(
                int(graph.edge_i[e]), int(graph.edge_k[e]), SE2.from_array(graph.T_ik[e]),
                cov[e], EdgeKind(int(graph.kind[e])),
            )  # fmt: skip
            if ids is not None:
                ids[int(e)] = given
        yield j
