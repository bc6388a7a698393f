"""The §5 test of a whole graph at once: every constraint against its alternative paths.

The odometry chain is trusted; every other constraint is tested, in passes that leave the
rejected ones out of the paths, then the constraints still without a path get the
extended search (longer paths through admitted constraints only).
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

from linslam.graph import EdgeKind, PoseGraph
from linslam.outliers.decision import decide
from linslam.outliers.options import OutlierOptions, OutlierReport, Verdict
from linslam.outliers.paths import SupportGraph, adjoint, carry
from linslam.outliers.priors import (
    calibrate_noise_scale,
    prior_outlier_probability,
    variance_thresholds,
)
from linslam.se2 import between_batch, inverse_batch, rotate_batch, wrap_angle

logger = logging.getLogger(__name__)


def chain_edges(graph: PoseGraph) -> NDArray[np.int64]:
    """`(N,)` per node `n > 0` the odometry constraint joining `n - 1` and `n` (the first one
    if there are several), -1 where the chain breaks (and at node 0)."""
    chain = np.full(graph.num_nodes, -1, np.int64)
    odo = np.flatnonzero(
        (graph.kind == EdgeKind.ODOMETRY) & (np.abs(graph.edge_k - graph.edge_i) == 1)
    )
    later = np.maximum(graph.edge_i[odo], graph.edge_k[odo])
    nodes, first = np.unique(later, return_index=True)
    chain[nodes] = odo[first]
    return chain


def _support_graph_of(
    graph: PoseGraph, options: OutlierOptions
) -> tuple[SupportGraph, NDArray[np.float64], NDArray[np.bool_]]:
    sg = SupportGraph(options)
    n, m = graph.num_nodes, graph.num_edges
    chain = chain_edges(graph)
    cov = graph.covariance()
    # steps T_{n-1,n} and their covariances, inverted where the edge points backwards
    step_T = np.zeros((n, 3))
    step_C = np.zeros((n, 3, 3))
    has = chain >= 0
    ce = chain[has]
    backwards = graph.edge_i[ce] > graph.edge_k[ce]
    T_step, C_step = graph.T_ik[ce].copy(), cov[ce].copy()
    if np.any(backwards):
        C_step[backwards] = carry(adjoint(T_step[backwards]), C_step[backwards])
        T_step[backwards] = inverse_batch(T_step[backwards])
    step_T[has], step_C[has] = T_step, C_step
    seg = np.cumsum(~has) - 1
    # global prefix products (breaks as identity steps), re-anchored at each segment start
    theta = np.cumsum(step_T[:, 2])
    heading_before = np.concatenate([[0.0], theta[:-1]])
    xy = np.cumsum(rotate_batch(heading_before, step_T[:, :2]), axis=0)
    G = np.column_stack([xy, wrap_angle(theta)])
    starts = np.flatnonzero(~has)
    P = between_batch(G[starts[seg]], G)
    Q = carry(adjoint(P), step_C)
    Q[~has] = 0.0
    sg.seg.set_all(seg)
    sg.P.set_all(P)
    sg.S.set_all(np.cumsum(Q, axis=0))
    sg.adj = [[] for _ in range(n)]

    variance = graph.translation_variance()
    thresholds = options.variance_thresholds_m2 or variance_thresholds(variance)
    prior = prior_outlier_probability(variance, thresholds, options.prior_probabilities)
    is_chain = np.zeros(m, bool)
    is_chain[ce] = True
    sg.ei.set_all(graph.edge_i)
    sg.ek.set_all(graph.edge_k)
    sg.T.set_all(graph.T_ik)
    sg.cov.set_all(cov)
    sg.cost.set_all(-np.log1p(-prior))
    sg.usable.set_all(~is_chain)
    sg.rejected.set_all(np.zeros(m, bool))  # batch: pass 2 takes rejections out of `usable`
    sg.is_constraint.set_all(~is_chain)
    for e in np.flatnonzero(~is_chain):
        i, k = int(graph.edge_i[e]), int(graph.edge_k[e])
        sg.adj[i].append((k, int(e), 0))
        sg.adj[k].append((i, int(e), 1))
    sg.build_csr()
    return sg, prior, is_chain


def detect_outliers(graph: PoseGraph, options: OutlierOptions | None = None) -> OutlierReport:
    """Test every constraint of `graph` against its alternative paths (§5), in batch.

    Args:
        graph: the pose graph; the odometry chain is trusted, every other constraint tested.
        options: the test's settings (defaults: `OutlierOptions()`).

    Returns:
        The verdict, reason and number of alternatives of every constraint.
    """
    options = options or OutlierOptions()
    sg, prior, is_chain = _support_graph_of(graph, options)
    m = graph.num_edges
    verdicts = np.full(m, Verdict.ADMITTED, np.int8)
    reasons = ["odometry chain (trusted)"] * m
    counts = np.zeros(m, np.int64)
    tested = np.flatnonzero(~is_chain)
    noise_scale = 1.0
    for p in range(options.passes):
        before = verdicts.copy()
        if p > 0:
            usable = sg.usable.view
            usable[tested] = verdicts[tested] != Verdict.REJECTED
        alt = sg.alternatives(tested)
        if p == 0 and options.calibrate_noise:
            noise_scale = calibrate_noise_scale(alt.chi2)
        for e, d in zip(tested, decide(sg, alt, noise_scale), strict=True):
            verdicts[e], reasons[e], counts[e] = d.verdict, d.reason, d.num_alternatives
        changed = int(np.sum(before != verdicts))
        logger.debug("outlier pass %d: %d verdicts changed", p + 1, changed)
        if p > 0 and changed == 0:
            break
    unverified = tested[verdicts[tested] == Verdict.UNVERIFIABLE]
    if options.extended_max_hops > 0 and len(unverified):
        allowed = np.zeros(m, bool)
        allowed[tested] = verdicts[tested] == Verdict.ADMITTED
        alt = sg.extended_alternatives(unverified, allowed, noise_scale)
        for e, d in zip(unverified, decide(sg, alt, noise_scale), strict=True):
            if d.verdict == Verdict.UNVERIFIABLE:
                reasons[e] = (
                    f"{d.reason}, nor within {options.extended_max_hops:g} through admitted "
                    "constraints"
                )
            else:
                verdicts[e], counts[e] = d.verdict, d.num_alternatives
                reasons[e] = (
                    f"extended search (up to {options.extended_max_hops:g} hops): {d.reason}"
                )
    return OutlierReport(
        verdicts=verdicts,
        reasons=tuple(reasons),
        num_alternatives=counts,
        tested_mask=~is_chain,
        prior_probability=prior,
        noise_scale=noise_scale,
        unverifiable=options.unverifiable,
    )


def admitted_graph(graph: PoseGraph, report: OutlierReport) -> PoseGraph:
    """The graph with only the admitted constraints: what the solver builds on."""
    return graph.with_edges(report.admitted_mask)
