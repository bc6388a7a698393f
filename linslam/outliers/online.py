"""The §5 test as keyframes and constraints arrive: `OnlineOutlierFilter`, `replay_online`.

Each constraint is examined on arrival with what has arrived so far; verdicts are revised
by the online rule of `linslam.outliers` (PENDING and χ²-fallback verdicts provisional,
IQR verdicts final) and every change is queued for the solver (`take_changes`).
`linslam.online.GatedBackEnd` wires this filter in front of the online solver.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph, check_spd_3x3
from linslam.outliers.batch import chain_edges
from linslam.outliers.decision import decide
from linslam.outliers.options import OutlierOptions, Verdict, VerdictChange
from linslam.outliers.paths import Alternatives, SupportGraph, adjoint, carry
from linslam.outliers.priors import (
    calibrate_noise_scale,
    prior_outlier_probability,
    variance_thresholds,
)
from linslam.rows import Rows
from linslam.se2 import check_pose, inverse_batch


class OnlineOutlierFilter:
    """The §5 test as keyframes and constraints arrive (DESIGN.md "Online").

    Feed keyframes in order with `add_odometry` (or `add_keyframe` to start a new chain
    segment) and every other constraint with `add_constraint`. Each constraint is examined
    on arrival with what has arrived so far: without an alternative path it is PENDING.
    Verdicts are revised by the rule in the module docstring: PENDING and χ²-fallback
    verdicts are provisional and are re-examined when a constraint arrives within two hops
    of both their ends; IQR verdicts are final. A final rejection serves in no path; a
    provisional one only in the χ² majority, not in the IQR fences.

    Edges are numbered in arrival order, odometry included (the numbering a `PoseGraph`
    replayed in that order would have). `take_changes` returns the revisions since its last
    call; a new constraint counts as PENDING before its first verdict, so the solver's rule
    is: a constraint is in the system exactly when its latest verdict is ADMITTED.
    """

    def __init__(self, options: OutlierOptions | None = None) -> None:
        self.options = options or OutlierOptions()
        self._sg = SupportGraph(self.options)
        self._sg.online = True
        self._index: dict[int, int] = {}
        self._node_ids: list[int] = []
        self._edge_ids: list[tuple[int, int]] = []
        self._verdict: list[Verdict] = []
        self._reason: list[str] = []
        self._num_alternatives: list[int] = []
        self._final: list[bool] = []
        self._extended: list[bool] = []  # verdict reached by the extended search
        self._is_constraint: list[bool] = []  # false on the odometry chain
        self._provisional: set[int] = set()  # edges whose verdict may still change
        self._withdrawn: set[int] = set()  # taken back by the caller: out of every path
        self._changes: list[VerdictChange] = []
        self._variances = Rows()
        self._thresholds = self.options.variance_thresholds_m2
        self._thresholds_at = 0
        self._chi2 = Rows()
        self._noise_scale = 1.0
        self._calibrated_at = 0
        self.arrival_order: NDArray[np.int64] | None = None  # set by `replay_online`

    # -- input --

    def add_keyframe(self, node_id: int) -> None:
        """A keyframe with no odometry from the previous one: a new chain segment."""
        node_id = int(node_id)
        if node_id in self._index:
            raise InputError(f"keyframe {node_id} was already added")
        self._index[node_id] = self._sg.append_node(None, None)
        self._node_ids.append(node_id)

    def add_odometry(self, i_id: int, k_id: int, T_ik: ArrayLike, information: ArrayLike) -> int:
        """Odometry from the last keyframe `i_id` to the new keyframe `k_id` (or from the new
        one to the last). Trusted: always ADMITTED. Returns the edge number."""
        i_id, k_id = int(i_id), int(k_id)
        where = f"odometry {i_id} -> {k_id}"
        T = check_pose(T_ik, where)
        cov = np.linalg.inv(check_spd_3x3(information, "information matrix", where))
        if not self._node_ids:
            self.add_keyframe(i_id)
        last = self._node_ids[-1]
        if i_id == last and k_id not in self._index:
            T_step, C_step, new = T, cov, k_id
        elif k_id == last and i_id not in self._index:
            C_step = carry(adjoint(T[None]), cov[None])[0]
            T_step, new = inverse_batch(T), i_id
        else:
            raise InputError(
                f"{where}: odometry must join the last keyframe ({last}) to a new one; "
                "give constraints between known keyframes to add_constraint"
            )
        self._index[new] = self._sg.append_node(T_step, C_step)
        self._node_ids.append(new)
        e = self._sg.append_edge(self._index[i_id], self._index[k_id], T, cov, 0.0, False)
        self._record_new(i_id, k_id, Verdict.ADMITTED, "odometry chain (trusted)", True)
        return e

    def add_constraint(
        self,
        i_id: int,
        k_id: int,
        T_ik: ArrayLike,
        information: ArrayLike,
        kind: EdgeKind = EdgeKind.LOOP,
    ) -> int:
        """A constraint between two known keyframes: tested now, and revised later as the
        rule says. Returns the edge number (its verdict: `verdict(edge)`)."""
        i_id, k_id = int(i_id), int(k_id)
        where = f"constraint {i_id} -> {k_id}"
        for node in (i_id, k_id):
            if node not in self._index:
                raise InputError(f"{where}: keyframe {node} has not been added yet")
        if i_id == k_id:
            raise InputError(f"{where} joins a keyframe to itself")
        T = check_pose(T_ik, where)
        cov = np.linalg.inv(check_spd_3x3(information, "information matrix", where))
        variance = 0.5 * (cov[0, 0] + cov[1, 1])
        self._variances.append(variance)
        prior = prior_outlier_probability([variance], self._current_thresholds())[0]
        i, k = self._index[i_id], self._index[k_id]
        e = self._sg.append_edge(i, k, T, cov, -math.log1p(-prior), True)
        self._record_new(i_id, k_id, Verdict.PENDING, "not examined yet", False)

        # the new constraint, and the provisional ones it may support (both ends within two
        # hops of it), examined together
        affected = sorted(self._within_two_hops(i, k) - {e})
        alt = self._sg.alternatives([e, *affected])
        self._chi2.append_many(alt.chi2[alt.owner == 0])
        self._apply(alt)
        return e

    def withdraw(self, edge: int) -> None:
        """The caller takes constraint `edge` back: from now on it serves in no path and is
        never re-examined (its verdict stays the last one reached)."""
        edge = int(edge)
        if not (0 <= edge < self.num_edges and self._is_constraint[edge]):
            raise InputError(f"edge {edge} is not a constraint of this filter (odometry stays)")
        self._withdrawn.add(edge)
        self._provisional.discard(edge)
        self._sg.usable.view[edge] = False

    # -- output --

    def verdict(self, edge: int) -> Verdict:
        return self._verdict[edge]

    def reason(self, edge: int) -> str:
        return self._reason[edge]

    @property
    def num_edges(self) -> int:
        return len(self._verdict)

    @property
    def verdicts(self) -> NDArray[np.int8]:
        """`(M,)` current verdicts in arrival order."""
        return np.asarray(self._verdict, dtype=np.int8)

    @property
    def admitted_mask(self) -> NDArray[np.bool_]:
        return self.verdicts == Verdict.ADMITTED

    def take_changes(self) -> list[VerdictChange]:
        """The verdict changes since the last call, oldest first."""
        changes, self._changes = self._changes, []
        return changes

    # -- internals --

    def _current_thresholds(self) -> tuple[float, float]:
        if self.options.variance_thresholds_m2 is not None:
            return self.options.variance_thresholds_m2
        n = self._variances.n
        # terciles of the variances seen so far, refreshed as their number grows by 10%
        if self._thresholds is None or n >= 1.1 * self._thresholds_at + 1:
            self._thresholds = variance_thresholds(self._variances.view)
            self._thresholds_at = n
        return self._thresholds

    def _scale(self) -> float:
        if not self.options.calibrate_noise:
            return 1.0
        n = self._chi2.n
        if n >= 1.1 * self._calibrated_at + 1:
            self._noise_scale = calibrate_noise_scale(self._chi2.view)
            self._calibrated_at = n
        return self._noise_scale

    def _record_new(self, i_id: int, k_id: int, verdict: Verdict, reason: str, final: bool):
        self._is_constraint.append(not final)
        self._extended.append(False)
        self._edge_ids.append((i_id, k_id))
        self._verdict.append(verdict)
        self._reason.append(reason)
        self._num_alternatives.append(0)
        self._final.append(final)

    def _apply(self, alt: Alternatives, extended: bool = False) -> None:
        sg = self._sg
        for e, d in zip(alt.edges.tolist(), decide(sg, alt, self._scale()), strict=True):
            if d.verdict == Verdict.UNVERIFIABLE and (extended or self._extended[e]):
                continue  # nothing new: keep the verdict (or pending state) it has
            verdict = Verdict.PENDING if d.verdict == Verdict.UNVERIFIABLE else d.verdict
            reason = d.reason if d.verdict != Verdict.UNVERIFIABLE else "pending: " + d.reason
            if extended:
                reason = (
                    f"extended search (up to {self.options.extended_max_hops:g} hops): {reason}"
                )
            old = self._verdict[e]
            self._verdict[e], self._reason[e] = verdict, reason
            self._num_alternatives[e] = d.num_alternatives
            self._final[e] = d.by_iqr
            self._extended[e] = extended
            if d.by_iqr:
                self._provisional.discard(e)
            else:
                self._provisional.add(e)
            # a final rejection takes it out of every path; a provisional one still serves
            # in the χ² majority (a true closure rejected early can still outvote aliased
            # false ones), but a path through it has no vote in the IQR fences, whose
            # quartiles two or three such wild paths among eight would pull apart
            sg.usable.view[e] = not (d.by_iqr and verdict == Verdict.REJECTED)
            sg.rejected.view[e] = verdict == Verdict.REJECTED
            if verdict != old:
                i_id, k_id = self._edge_ids[e]
                self._changes.append(VerdictChange(e, i_id, k_id, old, verdict, reason))

    def resolve_pending(self) -> None:
        """Give every PENDING constraint the batch mode's extended search: longer paths
        through ADMITTED constraints only (e.g. at the end of a run, for closures no later
        constraint will support). Its changes are queued like any other; a constraint it
        cannot resolve stays PENDING. The verdicts it reaches stay provisional."""
        pending = [
            e
            for e, v in enumerate(self._verdict)
            if v == Verdict.PENDING and e not in self._withdrawn
        ]
        if not pending or self.options.extended_max_hops <= 0:
            return
        allowed = (self.verdicts == Verdict.ADMITTED) & np.asarray(self._is_constraint)
        allowed[list(self._withdrawn)] = False
        alt = self._sg.extended_alternatives(pending, allowed, self._scale())
        self._apply(alt, extended=True)

    def _within_two_hops(self, i: int, k: int) -> set[int]:
        """Provisional edges whose two ends both lie within two hops of node i or node k."""
        if not self._provisional:
            return set()
        sg, R = self._sg, self._sg.R
        adj, seg, n = sg.adj, sg.seg.view, sg.seg.n

        def window(x: int, lo_x: int, hi_x: int) -> tuple[int, int]:
            lo, hi = max(0, lo_x - R), min(n - 1, hi_x + R)
            while seg[lo] != seg[x]:
                lo += 1
            while seg[hi] != seg[x]:
                hi -= 1
            return lo, hi

        level1 = [window(i, i, i), window(k, k, k)]
        points1 = {o for s in (i, k) for (o, _, _) in adj[s]}
        intervals = [window(lo, lo, hi) for lo, hi in level1]
        points: set[int] = set(points1)
        for lo, hi in level1:
            for x in range(lo, hi + 1):
                points.update(o for (o, _, _) in adj[x])
        for q in points1:
            intervals.append(window(q, q, q))
            points.update(o for (o, _, _) in adj[q])
        intervals.extend((q, q) for q in points)
        bounds = np.asarray(intervals, dtype=np.int64)
        # reachable nodes as a mask: +1 at each interval start, -1 after its end
        mark = np.zeros(n + 1, np.int64)
        np.add.at(mark, bounds[:, 0], 1)
        np.add.at(mark, bounds[:, 1] + 1, -1)
        inside = np.cumsum(mark[:n]) > 0
        edges = np.fromiter(self._provisional, dtype=np.int64, count=len(self._provisional))
        near = inside[sg.ei.view[edges]] & inside[sg.ek.view[edges]]
        return set(edges[near].tolist())


def replay_online(graph: PoseGraph, options: OutlierOptions | None = None) -> OnlineOutlierFilter:
    """Feed `graph` to an `OnlineOutlierFilter` in keyframe order: keyframe `n` with its
    odometry, then every other constraint whose later end is `n`. Edge numbers in the filter
    follow that arrival order; `arrival_order` of the result maps them to graph edges."""
    flt = OnlineOutlierFilter(options)
    chain = chain_edges(graph)
    is_chain = np.zeros(graph.num_edges, bool)
    is_chain[chain[chain >= 0]] = True
    later = np.maximum(graph.edge_i, graph.edge_k)
    others = np.flatnonzero(~is_chain)
    others = others[np.argsort(later[others], kind="stable")]
    arrival: list[int] = []
    ids = graph.node_ids
    cursor = 0
    for n in range(graph.num_nodes):
        e = int(chain[n])
        if e < 0:
            flt.add_keyframe(int(ids[n]))
        else:
            flt.add_odometry(
                int(ids[graph.edge_i[e]]),
                int(ids[graph.edge_k[e]]),
                graph.T_ik[e],
                graph.information[e],
            )
            arrival.append(e)
        while cursor < len(others) and later[others[cursor]] == n:
            e = int(others[cursor])
            flt.add_constraint(
                int(ids[graph.edge_i[e]]),
                int(ids[graph.edge_k[e]]),
                graph.T_ik[e],
                graph.information[e],
                EdgeKind(int(graph.kind[e])),
            )
            arrival.append(e)
            cursor += 1
    flt.arrival_order = np.asarray(arrival, dtype=np.int64)
    return flt
