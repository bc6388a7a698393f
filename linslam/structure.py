"""Graph structure for the seed's equations: predecessors and coincident sets (§2.2, §2.3).

Every keyframe's *predecessor* is its parent in a spanning tree grown in keyframe order
(for an odometry chain: the previous keyframe). A keyframe closer than `ε` to its
predecessor joins the predecessor's *coincident set* (§2.3): the set has one position,
one virtual node and one reference frame, that of its first member. Every constraint is
then re-expressed between the reference frames of its ends' sets, giving a *reduced
graph* whose nodes are the sets (a keyframe alone is a set of one).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.errors import GraphError, format_node_list
from linslam.graph import PoseGraph
from linslam.se2 import compose_batch, inverse_batch

#: ε is at least this many standard deviations of the predecessor constraint's translation
#: (DESIGN.md, "Coincident nodes"): below it the direction to the predecessor is noise.
EPS_SIGMAS = 3.0
#: ... and at least this (metres), so that exactly coincident keyframes always merge.
EPS_FLOOR_M = 1e-9


@dataclass(frozen=True)
class SpanningTree:
    """Parent of every keyframe in a spanning tree grown in keyframe order.

    Attributes:
        order: `(N,)` keyframes in the order the tree reached them (`order[0] == 0`).
        parent: `(N,)` parent keyframe index, -1 for the root.
        parent_edge: `(N,)` index of the constraint joining a keyframe to its parent, -1 at root.
        T_parent_node: `(N, 3)` pose of each keyframe in its parent's frame (identity at root).
    """

    order: NDArray[np.intp]
    parent: NDArray[np.intp]
    parent_edge: NDArray[np.intp]
    T_parent_node: NDArray[np.float64]


def _edge_poses_from(graph: PoseGraph, edges: NDArray[np.intp], start: NDArray[np.intp]) -> NDArray:
    """Relative poses of the given constraints read from the `start` end (inverted if needed)."""
    T = graph.T_ik[edges]
    flipped = graph.edge_k[edges] == start
    T = T.copy()
    T[flipped] = inverse_batch(T[flipped])
    return T


def grow_spanning_tree(graph: PoseGraph) -> SpanningTree:
    """The predecessor tree (DESIGN.md, "Reading (general graphs)").

    Keyframes are taken in keyframe order among those adjacent to the tree; each one's parent
    is its most recent (highest index) neighbour already in the tree, through the most
    certain of the parallel constraints. For a chain this is the chain.

    Raises:
        GraphError: the graph is not connected (names the keyframes that cannot be reached).
    """
    n = graph.num_nodes
    variance = graph.translation_variance()
    i, k = graph.edge_i, graph.edge_k
    parent = np.full(n, -1, dtype=np.intp)
    parent_edge = np.full(n, -1, dtype=np.intp)

    # Fast path: every keyframe has a constraint to the previous one (an odometry chain).
    lo, hi = np.minimum(i, k), np.maximum(i, k)
    consecutive = np.flatnonzero(hi - lo == 1)
    if n == 1 or len(np.unique(hi[consecutive])) == n - 1:
        # The most certain parallel constraint per consecutive pair: sort by variance, keep first.
        # Ties are broken by the measurement itself, so the choice never depends on edge order.
        c = consecutive
        by_variance = c[np.lexsort((*graph.T_ik[c].T[::-1], variance[c], hi[c]))]
        first = np.ones(len(by_variance), dtype=bool)
        first[1:] = hi[by_variance][1:] != hi[by_variance][:-1]
        chosen = by_variance[first]
        parent[hi[chosen]] = lo[chosen]
        parent_edge[hi[chosen]] = chosen
        order = np.arange(n, dtype=np.intp)
    else:
        order = _grow_in_keyframe_order(graph, variance, parent, parent_edge)

    T_parent_node = np.zeros((n, 3))
    has_parent = parent >= 0
    T_parent_node[has_parent] = _edge_poses_from(graph, parent_edge[has_parent], parent[has_parent])
    return SpanningTree(order, parent, parent_edge, T_parent_node)


def _grow_in_keyframe_order(
    graph: PoseGraph, variance: NDArray, parent: NDArray[np.intp], parent_edge: NDArray[np.intp]
) -> NDArray[np.intp]:
    n = graph.num_nodes
    ends = np.concatenate([graph.edge_i, graph.edge_k])
    others = np.concatenate([graph.edge_k, graph.edge_i])
    edge_of = np.concatenate([np.arange(graph.num_edges)] * 2)
    by_node = np.argsort(ends, kind="stable")
    starts = np.searchsorted(ends[by_node], np.arange(n + 1))
    in_tree = np.zeros(n, dtype=bool)
    order: list[int] = []
    frontier: list[int] = [0]
    queued = np.zeros(n, dtype=bool)
    queued[0] = True
    while frontier:
        node = heapq.heappop(frontier)
        slots = by_node[starts[node] : starts[node + 1]]
        neighbours, edges = others[slots], edge_of[slots]
        if order:
            inside = in_tree[neighbours]
            best = neighbours[inside].max()
            candidates = edges[inside & (neighbours == best)]
            parent[node] = best
            parent_edge[node] = candidates[
                np.lexsort((*graph.T_ik[candidates].T[::-1], variance[candidates]))[0]
            ]
        in_tree[node] = True
        order.append(node)
        for nb in neighbours[~queued[neighbours]]:
            queued[nb] = True
            heapq.heappush(frontier, int(nb))
    if len(order) < n:
        missing = graph.node_ids[~in_tree]
        raise GraphError(
            f"the graph is not connected: {len(missing)} keyframes cannot be reached from "
            f"keyframe {graph.node_ids[0]} ({format_node_list(missing)}); add constraints "
            "that join them or solve the parts separately",
            missing,
        )
    return np.asarray(order, dtype=np.intp)


def default_eps(graph: PoseGraph, tree: SpanningTree) -> NDArray[np.float64]:
    """`(N,)` coincidence threshold per keyframe: `EPS_SIGMAS` σ of its predecessor edge.

    σ is the square root of the largest eigenvalue of the edge's translation covariance.
    """
    eps = np.full(graph.num_nodes, EPS_FLOOR_M)
    has_parent = tree.parent_edge >= 0
    cov_t = graph.covariance()[tree.parent_edge[has_parent]][:, :2, :2]
    sigma = np.sqrt(np.linalg.eigvalsh(cov_t)[:, -1])
    eps[has_parent] = np.maximum(EPS_SIGMAS * sigma, EPS_FLOOR_M)
    return eps


@dataclass(frozen=True)
class ReducedGraph:
    """Keyframes merged into coincident sets, constraints re-expressed between sets (§2.3).

    Attributes:
        group: `(N,)` set index of every keyframe; sets are numbered in tree order, so set 0
            holds the first keyframe and set 1 is the second anchor of §2.4.
        first_member: `(G,)` keyframe whose frame is the set's reference frame.
        T_first_node: `(N, 3)` pose of each keyframe in its set's reference frame.
        var_to_first: `(N,)` variance accumulated along the in-set path to the first member.
        edge_a, edge_b: `(M,)` set indices of every constraint's ends.
        T_ab: `(M, 3)` every constraint re-expressed between the sets' reference frames.
        variance: `(M,)` the seed's single variance per constraint (§4.3), path included.
        parent_edge: `(G,)` constraint that defines each set's virtual node: the tree edge to
            the parent set, or for set 0 the tree edge to set 1 (-1 when there is one set).
    """

    group: NDArray[np.intp]
    first_member: NDArray[np.intp]
    T_first_node: NDArray[np.float64]
    var_to_first: NDArray[np.float64]
    edge_a: NDArray[np.intp]
    edge_b: NDArray[np.intp]
    T_ab: NDArray[np.float64]
    variance: NDArray[np.float64]
    parent_edge: NDArray[np.intp]

    @property
    def num_groups(self) -> int:
        return len(self.first_member)

    @property
    def inter(self) -> NDArray[np.bool_]:
        """Constraints between different sets (they give position equations)."""
        return self.edge_a != self.edge_b

    def coincident_sets(self) -> list[NDArray[np.intp]]:
        """Keyframe indices of every set with two or more members, in tree order."""
        counts = np.bincount(self.group, minlength=self.num_groups)
        members = np.flatnonzero(counts[self.group] > 1)
        if len(members) == 0:
            return []
        members = members[np.argsort(self.group[members], kind="stable")]
        starts = np.flatnonzero(np.diff(self.group[members], prepend=-1))
        return np.split(members, starts[1:])


def merge_coincident(
    graph: PoseGraph, tree: SpanningTree, eps_m: float | NDArray[np.float64] | None = None
) -> ReducedGraph:
    """Merge every keyframe closer than ε to its predecessor into the predecessor's set.

    Args:
        eps_m: threshold in metres, scalar or `(N,)`; None derives it from each predecessor
            constraint's uncertainty (`default_eps`).
    """
    n = graph.num_nodes
    eps = (
        default_eps(graph, tree)
        if eps_m is None
        else np.broadcast_to(np.asarray(eps_m, float), (n,))
    )
    variance = graph.translation_variance()
    step = np.hypot(tree.T_parent_node[:, 0], tree.T_parent_node[:, 1])
    joins = (tree.parent >= 0) & (step < eps)

    group = np.empty(n, dtype=np.intp)
    T_first_node = np.zeros((n, 3))
    var_to_first = np.zeros(n)
    if not joins.any():
        group[tree.order] = np.arange(n)
    else:
        # Sequential in tree order, but cheap: only members of sets do any composing.
        new_set = ~joins[tree.order]
        group[tree.order] = np.cumsum(new_set) - 1
        for node in tree.order[joins[tree.order]]:
            up = tree.parent[node]
            group[node] = group[up]
            T_first_node[node] = compose_batch(T_first_node[up], tree.T_parent_node[node])
            var_to_first[node] = var_to_first[up] + variance[tree.parent_edge[node]]
        # Parents come before children in tree order, so sets stay numbered in tree order
        # of their first members: set 0 holds keyframe 0, set 1 is the second anchor (§2.4).
    num_groups = int(group.max()) + 1
    first_member = np.empty(num_groups, dtype=np.intp)
    roots = tree.order[~joins[tree.order]]
    first_member[group[roots]] = roots

    # Constraint i->k becomes first(a)->first(b): T_fa_i @ T_ik @ T_fb_k⁻¹.
    a, b = group[graph.edge_i], group[graph.edge_k]
    T_ab = compose_batch(
        compose_batch(T_first_node[graph.edge_i], graph.T_ik),
        inverse_batch(T_first_node[graph.edge_k]),
    )
    edge_variance = variance + var_to_first[graph.edge_i] + var_to_first[graph.edge_k]

    parent_edge = np.full(num_groups, -1, dtype=np.intp)
    parent_edge[group[roots[1:]]] = tree.parent_edge[roots[1:]]
    if num_groups > 1:
        parent_edge[0] = tree.parent_edge[first_member[1]]
    return ReducedGraph(
        group=group,
        first_member=first_member,
        T_first_node=T_first_node,
        var_to_first=var_to_first,
        edge_a=a,
        edge_b=b,
        T_ab=T_ab,
        variance=edge_variance,
        parent_edge=parent_edge,
    )
