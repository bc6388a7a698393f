"""Streaming a whole pose graph through an online back-end, keyframe by keyframe.

`stream_order` decides when each constraint becomes available (its later keyframe's
arrival); `stream_graph` feeds linslam's `OnlineBackEnd` in that order and times every
update. `StreamResult` is what any streamed back-end returns (iSAM2's extends it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.cost import chi2
from linslam.errors import GraphError, format_node_list
from linslam.gps import GpsMeasurements
from linslam.graph import EdgeKind, PoseGraph
from linslam.online.backend import OnlineBackEnd
from linslam.online.linear import OnlineStats
from linslam.se2 import SE2, inverse_batch
from linslam.structure import grow_spanning_tree


@dataclass(frozen=True)
class StreamResult:
    """A graph streamed keyframe by keyframe through an online back-end.

    Attributes:
        poses: `(N, 3)` final estimate, keyframe order, first keyframe at identity.
        update_ms: `(N,)` per keyframe: its arrival, its constraints and the estimate, in ms.
        seconds: the whole stream.
        chi2: g2o χ² of the final estimate on the streamed graph.
        stats: the work linslam's back-end did (None for other back-ends).
    """

    poses: NDArray[np.float64]
    update_ms: NDArray[np.float64]
    seconds: float
    chi2: float
    stats: OnlineStats | None = None

    @property
    def median_ms(self) -> float:
        return float(np.median(self.update_ms))

    @property
    def p99_ms(self) -> float:
        return float(np.percentile(self.update_ms, 99))

    @property
    def max_ms(self) -> float:
        return float(np.max(self.update_ms))


def stream_order(graph: PoseGraph) -> tuple[NDArray[np.intp], list[NDArray[np.intp]]]:
    """Per keyframe its odometry constraint (to the previous keyframe) and the others that
    become available with it (both ends exist), in file order.

    The odometry constraint is the predecessor edge of the batch's spanning tree: the most
    certain of the parallel ones, ties broken by the measurement.

    Raises:
        GraphError: a keyframe has no constraint to the previous one (not a chain).
    """
    n = graph.num_nodes
    i, k = graph.edge_i, graph.edge_k
    hi = np.maximum(i, k)
    has_previous = np.zeros(n, dtype=bool)
    has_previous[hi[hi - np.minimum(i, k) == 1]] = True
    missing = np.flatnonzero(~has_previous[1:]) + 1
    if len(missing):
        raise GraphError(
            f"keyframes {format_node_list(graph.node_ids[missing])} have no constraint to the "
            "previous keyframe; the online back-end streams odometry chains only",
            graph.node_ids[missing],
        )
    odometry = grow_spanning_tree(graph).parent_edge  # a chain: the tree's fast path
    is_odometry = np.zeros(graph.num_edges, dtype=bool)
    is_odometry[odometry[1:]] = True
    others = np.flatnonzero(~is_odometry)
    others = others[np.argsort(hi[others], kind="stable")]
    bounds = np.searchsorted(hi[others], np.arange(n + 1))
    return odometry, [others[bounds[j] : bounds[j + 1]] for j in range(n)]


def stream_graph(
    graph: PoseGraph,
    refine: str = "linear",
    eps: float | None = None,
    checkpoint: Callable[[int, NDArray[np.float64]], None] | None = None,
    checkpoint_every: int = 0,
    gps: GpsMeasurements | None = None,
    **options,
) -> StreamResult:
    """Stream a graph keyframe by keyframe (each constraint as soon as both ends exist),
    holding the whole estimate after every keyframe; the last one is `exact`.

    The trajectory is read back lazily (`OnlineBackEnd.estimate_changes`): after every
    keyframe the poses that changed are copied into the caller's trajectory, so a keyframe
    that brought no solve costs O(1), not O(N).

    `gps`: fixes in ENU, each given with its keyframe (`add_gps_enu`); the estimates are in
    ENU once two keyframes have one.

    With `checkpoint_every = K > 0`, `checkpoint(k, poses)` is called after every K-th
    keyframe `k` with that keyframe's estimate (its time is left out of `seconds`).
    `options` go to `OnlineBackEnd`.
    """
    odometry, arrivals = stream_order(graph)
    backend = OnlineBackEnd(refine=refine, eps=eps, **options)
    n = graph.num_nodes
    info = graph.information
    cov = graph.covariance()
    T_all = graph.T_ik
    T_inv = inverse_batch(T_all)
    kinds = graph.kind
    update_ms = np.zeros(n)
    fixes_at = [[] for _ in range(n)]
    for f, k in enumerate([] if gps is None else gps.keyframe.tolist()):
        fixes_at[k].append(f)
    trajectory = np.zeros((n, 3))
    paused = 0.0
    start = time.perf_counter()
    for j in range(n):
        tic = time.perf_counter()
        if j == 0:
            backend.add_keyframe(SE2(), np.eye(3))
        else:
            e = odometry[j]
            T_prev_new = T_all[e] if graph.edge_k[e] == j else T_inv[e]
            backend._append_keyframe(
                int(graph.edge_i[e]), int(graph.edge_k[e]), T_all[e], info[e], cov[e], T_prev_new
            )
        for e in arrivals[j]:
            backend._add_constraint(
                int(graph.edge_i[e]), int(graph.edge_k[e]), T_all[e], info[e], cov[e],
                EdgeKind(int(kinds[e])),
            )  # fmt: skip
        for f in fixes_at[j]:
            east, north = gps.enu_m[f]
            backend.add_gps_enu(j, float(east), float(north), float(gps.sigma_m[f]))
        first, changed = backend.estimate_changes(exact=j == n - 1)
        trajectory[first : j + 1] = changed
        update_ms[j] = 1e3 * (time.perf_counter() - tic)
        if checkpoint is not None and checkpoint_every > 0 and (j + 1) % checkpoint_every == 0:
            tic = time.perf_counter()
            checkpoint(j, trajectory[: j + 1].copy())
            paused += time.perf_counter() - tic
    poses = backend.estimate(exact=True)
    seconds = time.perf_counter() - start - paused
    return StreamResult(poses, update_ms, seconds, chi2(graph, poses), backend.stats)
