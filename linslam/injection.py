"""False loop closures injected on purpose, to exercise outlier rejection (§5).

The usual robust-SLAM benchmark (Sünderhauf and Protzel's switchable constraints, Vertigo):
random keyframe pairs joined by constraints with random transforms and the information
of a real loop closure, so the solver cannot tell them apart by their weights.

Choices made here:
- Pairs: two distinct keyframes, not consecutive (`|a - b| >= 2` in keyframe order). Near
  pairs are allowed, as in Vertigo: a false closure two keyframes apart is a legitimate
  (easy) test. Pairs are stored with the older keyframe first, like a front-end's closures.
- Transforms: translation uniform in a square of half-width `translation_half_width_m`
  (default 3 m: the false match of a place-recognition front-end claims a nearby pose, which
  is harder to catch than a transform across the map); `None` takes the map's half-extent.
  Heading uniform in [-π, π).
- Information: copied from loop closures (kind LOOP) drawn at random; from odometry
  constraints when the graph has no loop closure.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph
from linslam.se2 import compose_batch, inverse_batch

DEFAULT_TRANSLATION_HALF_WIDTH_M = 3.0


def _map_half_extent_m(graph: PoseGraph) -> float:
    """Half the larger side of the bounding box of the keyframes.

    Uses the graph's stored poses; without them, the poses obtained by chaining the
    odometry constraints between consecutive keyframes (each break restarts at the origin).
    """
    if graph.initial_poses is not None:
        xy = graph.initial_poses[:, :2]
    else:
        n = graph.num_nodes
        step = np.zeros((n, 3))
        odometry = np.flatnonzero(
            (graph.kind == EdgeKind.ODOMETRY) & (np.abs(graph.edge_k - graph.edge_i) == 1)
        )
        forward = graph.edge_k[odometry] > graph.edge_i[odometry]
        later = np.where(forward, graph.edge_k[odometry], graph.edge_i[odometry])
        T = graph.T_ik[odometry].copy()
        if np.any(~forward):
            T[~forward] = inverse_batch(T[~forward])
        step[later] = T
        poses = np.zeros((n, 3))
        for a in range(1, n):
            poses[a] = compose_batch(poses[a - 1], step[a])
        xy = poses[:, :2]
    span = xy.max(axis=0) - xy.min(axis=0)
    return max(0.5 * float(span.max()), 1.0)


def inject_false_loops(
    graph: PoseGraph,
    count: int,
    seed: int,
    *,
    translation_half_width_m: float | None = DEFAULT_TRANSLATION_HALF_WIDTH_M,
) -> tuple[PoseGraph, NDArray[np.bool_]]:
    """Append `count` random false loop closures to `graph`.

    Args:
        graph: the graph to spoil (left unchanged).
        count: number of false closures, >= 0.
        seed: seed of the random generator; same seed, same closures.
        translation_half_width_m: half-width in metres of the square the false translations
            are drawn from; None uses the map's half-extent.

    Returns:
        The new graph (original constraints first, in their order, then the false ones, kind
        LOOP, source line -1) and an `(M + count,)` mask, true on the injected constraints.
    """
    if count < 0:
        raise InputError(f"cannot inject a negative number of false loop closures ({count})")
    n = graph.num_nodes
    if count > 0 and n < 3:
        raise InputError(
            f"false loop closures need at least 3 keyframes to join non-consecutive ones; "
            f"the graph has {n}"
        )
    rng = np.random.default_rng(seed)
    a = rng.integers(0, n, size=count)
    b = rng.integers(0, n, size=count)
    # Redraw pairs that are equal or consecutive until every pair is acceptable.
    bad = np.abs(a - b) < 2
    while np.any(bad):
        a[bad] = rng.integers(0, n, size=int(bad.sum()))
        b[bad] = rng.integers(0, n, size=int(bad.sum()))
        bad = np.abs(a - b) < 2
    edge_i, edge_k = np.minimum(a, b), np.maximum(a, b)

    half = (
        _map_half_extent_m(graph) if translation_half_width_m is None else translation_half_width_m
    )
    if not half > 0:
        raise InputError(f"translation_half_width_m must be positive, got {half}")
    T_false = np.column_stack(
        [
            rng.uniform(-half, half, size=count),
            rng.uniform(-half, half, size=count),
            rng.uniform(-np.pi, np.pi, size=count),
        ]
    )
    donors = np.flatnonzero(graph.kind == EdgeKind.LOOP)
    if len(donors) == 0:
        donors = np.flatnonzero(graph.kind == EdgeKind.ODOMETRY)
    if len(donors) == 0:
        donors = np.arange(graph.num_edges)
    if count > 0 and len(donors) == 0:
        raise InputError("the graph has no constraint to copy an information matrix from")
    information = (
        graph.information[rng.choice(donors, size=count)] if count else np.zeros((0, 3, 3))
    )

    injected = np.concatenate([np.zeros(graph.num_edges, bool), np.ones(count, bool)])
    lines = graph.edge_lines
    spoiled = replace(
        graph,
        edge_i=np.concatenate([graph.edge_i, edge_i]).astype(np.intp),
        edge_k=np.concatenate([graph.edge_k, edge_k]).astype(np.intp),
        T_ik=np.concatenate([graph.T_ik, T_false]),
        information=np.concatenate([graph.information, information]),
        kind=np.concatenate([graph.kind, np.full(count, EdgeKind.LOOP, np.int8)]),
        edge_lines=None if lines is None else np.concatenate([lines, np.full(count, -1)]),
    )
    return spoiled, injected
