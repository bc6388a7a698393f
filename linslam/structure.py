"""Graph structure for the seed's equations: predecessors and coincident sets (§2.2, §2.3).

Every keyframe's *predecessor* is its parent in a spanning tree grown in keyframe order
(for an odometry chain: the previous keyframe). A keyframe whose measured step from its
predecessor is not significant under the step's own covariance joins the predecessor's
*coincident set* (§2.3; DESIGN.md's significance reading, `coincident_steps`): the set has
one position, one virtual node and one reference frame, that of its first member. Every
constraint is then re-expressed between the reference frames of its ends' sets, giving a
*reduced graph* whose nodes are the sets (a keyframe alone is a set of one).
"""

from __future__ import annotations

import bisect
import heapq
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.errors import GraphError, format_node_list
from linslam.graph import PoseGraph
from linslam.se2 import compose_batch, inverse_batch, wrap_angle

#: A step is *not significant* when its Mahalanobis distance² `tᵀ Σ_tt⁻¹ t` is below the 99%
#: point of χ² with 2 degrees of freedom (`-2 ln 0.01`): if the keyframe did not move, its
#: measured step is N(0, Σ_tt) and d² is χ²(2), so such a keyframe is merged 99% of the time.
COINCIDENCE_CHI2 = -2.0 * math.log(0.01)
#: ... and no set reaches farther from its first member than this fraction of the motion's
#: median step (the median of the significant steps): keyframes made by moving are spaced
#: about the keyframer's distance, so one under half of that from where the set began was
#: made by turning or waiting, while farther is motion, however uncertain each step is
#: (correlated or very anisotropic information can make a whole trajectory of 8 cm steps
#: "not significant"; the cap keeps it from merging into sets that span real motion).
COINCIDENCE_CAP_FRACTION = 0.5
#: Keyframes closer than this (metres) always merge: exact coincidence has no direction.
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


def step_mahalanobis2(
    T_ik: NDArray[np.float64], covariance: NDArray[np.float64]
) -> NDArray[np.float64]:
    """`(M,)` Mahalanobis distance² of each constraint's translation from zero motion.

    g2o's translation error lives in the measurement's frame (`R_mᵀ (…)`), so the measured
    translation is first rotated by `-θ_m`; then `d² = uᵀ Σ_tt⁻¹ u` with the full 2x2
    translation block of the `(M, 3, 3)` covariance (correlation and anisotropy included).
    """
    c, s = np.cos(T_ik[:, 2]), np.sin(T_ik[:, 2])
    u0 = c * T_ik[:, 0] + s * T_ik[:, 1]
    u1 = -s * T_ik[:, 0] + c * T_ik[:, 1]
    a, b, d = covariance[:, 0, 0], covariance[:, 0, 1], covariance[:, 1, 1]
    return (d * u0 * u0 - 2.0 * b * u0 * u1 + a * u1 * u1) / (a * d - b * b)


def step_is_coincident(mahalanobis2: float, offset_m: float, cap_m: float) -> bool:
    """The significance rule for one keyframe, for callers that decide one at a time.

    Args:
        mahalanobis2: d² of its step from its predecessor (`step_mahalanobis2`).
        offset_m: its distance from the first member of the predecessor's set, were it to
            join (its step's length when the predecessor is alone).
        cap_m: `motion_cap` of the steps so far.
    """
    return offset_m < EPS_FLOOR_M or (mahalanobis2 < COINCIDENCE_CHI2 and offset_m <= cap_m)


def step_mahalanobis2_scalar(T_ik, covariance) -> float:
    """`step_mahalanobis2` of one constraint (`(3,)` pose, `(3, 3)` covariance), on floats."""
    x, y, theta = float(T_ik[0]), float(T_ik[1]), float(T_ik[2])
    c, s = math.cos(theta), math.sin(theta)
    u0, u1 = c * x + s * y, -s * x + c * y
    a, b, d = float(covariance[0, 0]), float(covariance[0, 1]), float(covariance[1, 1])
    return (d * u0 * u0 - 2.0 * b * u0 * u1 + a * u1 * u1) / (a * d - b * b)


class RunningMotionCap:
    """`motion_cap` of the steps added so far, for callers that grow a graph step by step."""

    def __init__(self) -> None:
        self._significant: list[float] = []
        self._insignificant: list[float] = []

    def add(self, step_m: float, mahalanobis2: float) -> None:
        bisect.insort(
            self._significant if mahalanobis2 >= COINCIDENCE_CHI2 else self._insignificant, step_m
        )

    @property
    def cap_m(self) -> float:
        steps = self._significant or self._insignificant
        if not steps:
            return math.inf
        middle = len(steps) // 2
        median = steps[middle] if len(steps) % 2 else 0.5 * (steps[middle - 1] + steps[middle])
        return COINCIDENCE_CAP_FRACTION * median


def motion_cap(step_m: NDArray[np.float64], mahalanobis2: NDArray[np.float64]) -> float:
    """How far a coincident set may reach from its first member: `COINCIDENCE_CAP_FRACTION`
    of the median significant step (of every step when none is significant; ∞ when there
    is no step)."""
    if len(step_m) == 0:
        return math.inf
    significant = step_m[mahalanobis2 >= COINCIDENCE_CHI2]
    typical = np.median(significant if len(significant) else step_m)
    return float(COINCIDENCE_CAP_FRACTION * typical)


@dataclass(frozen=True)
class Coincidence:
    """Why every keyframe did or did not join its predecessor's set (§2.3).

    Attributes:
        rule: "significance" (the default) or "eps" (an explicit threshold in metres).
        step_m: `(N,)` length of each keyframe's measured step from its predecessor (0 at
            the root).
        mahalanobis2: `(N,)` that step's Mahalanobis distance² under its own covariance.
        offset_m: `(N,)` distance from the first member of the set it would join (its
            step's length when the predecessor is alone).
        joined: `(N,)` true where the keyframe joined its predecessor's set.
        chi2_threshold: d² below which a step is not significant (`COINCIDENCE_CHI2`).
        cap_m: no set reaches farther than this from its first member (`motion_cap`).
        eps_m: the explicit threshold with rule "eps" (None when per keyframe).
    """

    rule: str
    step_m: NDArray[np.float64]
    mahalanobis2: NDArray[np.float64]
    offset_m: NDArray[np.float64]
    joined: NDArray[np.bool_]
    chi2_threshold: float
    cap_m: float
    eps_m: float | None = None


def coincident_steps(
    graph: PoseGraph, tree: SpanningTree, eps_m: float | NDArray[np.float64] | None = None
) -> Coincidence:
    """Decide, for every keyframe, whether it joins its predecessor's coincident set.

    Default (DESIGN.md, "Coincident nodes"): it joins when its measured step is not
    significant (`d² < COINCIDENCE_CHI2`) and it stays within `motion_cap` of the set's
    first member (`step_is_coincident`). With `eps_m` (scalar or `(N,)` metres) it joins
    when its step is shorter than that instead (the seed's ε, §2.3).
    """
    n = graph.num_nodes
    has_parent = tree.parent >= 0
    step = np.hypot(tree.T_parent_node[:, 0], tree.T_parent_node[:, 1])
    d2 = np.zeros(n)
    e = tree.parent_edge[has_parent]
    d2[has_parent] = step_mahalanobis2(graph.T_ik[e], graph.covariance()[e])
    cap = motion_cap(step[has_parent], d2[has_parent])
    offset = step.copy()
    if eps_m is not None:
        eps = np.broadcast_to(np.asarray(eps_m, float), (n,))
        joins = has_parent & (step < eps)
        scalar = float(eps[0]) if np.ndim(eps_m) == 0 else None
        return Coincidence("eps", step, d2, offset, joins, COINCIDENCE_CHI2, cap, scalar)
    joins = has_parent & ((step < EPS_FLOOR_M) | ((d2 < COINCIDENCE_CHI2) & (step <= cap)))
    # The cap bounds the whole set's reach, so candidates are decided in tree order (parents
    # first), each one's offset composed from its parent's offset to the set's first member.
    x_first = np.zeros(n)
    y_first = np.zeros(n)
    th_first = np.zeros(n)
    candidates = tree.order[joins[tree.order]]
    for node in candidates.tolist():
        up = int(tree.parent[node])
        tx, ty, tth = tree.T_parent_node[node]
        if joins[up]:
            c, s = math.cos(th_first[up]), math.sin(th_first[up])
            x = x_first[up] + c * tx - s * ty
            y = y_first[up] + s * tx + c * ty
            th = th_first[up] + tth
        else:
            x, y, th = tx, ty, tth
        offset[node] = math.hypot(x, y)
        if not step_is_coincident(d2[node], offset[node], cap):
            joins[node] = False
            continue
        x_first[node], y_first[node], th_first[node] = x, y, th
    return Coincidence("significance", step, d2, offset, joins, COINCIDENCE_CHI2, cap)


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
    coincidence: Coincidence | None = None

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
    """Merge every keyframe coincident with its predecessor into the predecessor's set.

    Args:
        eps_m: threshold in metres, scalar or `(N,)`; None: the significance test
            (`coincident_steps`), whose verdicts the result keeps in `coincidence`.
    """
    n = graph.num_nodes
    coincidence = coincident_steps(graph, tree, eps_m)
    variance = graph.translation_variance()
    joins = coincidence.joined

    group = np.empty(n, dtype=np.intp)
    T_first_node = np.zeros((n, 3))
    var_to_first = np.zeros(n)
    if not joins.any():
        group[tree.order] = np.arange(n)
    else:
        # Sequential in tree order, but cheap: only members of sets do any composing, on
        # Python floats (a numpy call per member cost 0.1 ms: 2 s at 10^5 keyframes).
        new_set = ~joins[tree.order]
        group[tree.order] = np.cumsum(new_set) - 1
        members = tree.order[joins[tree.order]]
        groups, parents = group.tolist(), tree.parent.tolist()
        x, y, th, var = ([0.0] * n for _ in range(4))
        steps = tree.T_parent_node[members].tolist()
        step_variance = variance[tree.parent_edge[members]].tolist()
        for node, (tx, ty, tth), v in zip(members.tolist(), steps, step_variance, strict=True):
            up = parents[node]
            groups[node] = groups[up]
            c, s = math.cos(th[up]), math.sin(th[up])
            x[node] = x[up] + c * tx - s * ty
            y[node] = y[up] + s * tx + c * ty
            th[node] = wrap_angle(th[up] + tth)
            var[node] = var[up] + v
        group[:] = groups
        T_first_node = np.column_stack([x, y, th])
        var_to_first = np.asarray(var)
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
        coincidence=coincidence,
    )


def tree_poses(tree: SpanningTree) -> NDArray[np.float64]:
    """`(N, 3)` poses chained along the tree from identity at its root (chained odometry).

    For a chain this is the cumulative composition of the odometry, done by cumulative sums;
    otherwise parents are composed before children, in tree order.
    """
    n = len(tree.parent)
    poses = np.zeros((n, 3))
    if n == 1:
        return poses
    step = tree.T_parent_node
    chain = np.array_equal(tree.order, np.arange(n))
    if chain and np.array_equal(tree.parent[1:], np.arange(n - 1)):
        heading = np.concatenate([[0.0], np.cumsum(step[1:, 2])])
        c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
        offsets = np.column_stack(
            [c * step[1:, 0] - s * step[1:, 1], s * step[1:, 0] + c * step[1:, 1]]
        )
        poses[1:, :2] = np.cumsum(offsets, axis=0)
        poses[:, 2] = heading
    else:
        x, y, th = poses[:, 0], poses[:, 1], poses[:, 2]
        for node in tree.order[1:].tolist():
            up = int(tree.parent[node])
            tx, ty, tth = step[node]
            c, s = math.cos(th[up]), math.sin(th[up])
            x[node] = x[up] + c * tx - s * ty
            y[node] = y[up] + s * tx + c * ty
            th[node] = th[up] + tth
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses
