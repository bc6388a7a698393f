"""Alternative paths between a constraint's two ends, for the outlier test (§5).

`SupportGraph` is the constraint graph as `linslam.outliers` tests it: the odometry chain
held as prefix products (so a run of consecutive odometry constraints, one *hop*, composes
in O(1), with its covariance from prefix sums carried to the chain's frame) and the other
constraints as adjacency lists. It finds the candidate paths of at most `max_hops` hops
between a constraint's ends, cheapest prior first, and composes them (transforms and
covariances): `Alternatives`. Which constraints are outliers is decided in
`linslam.outliers`; the readings behind hops, runs and priors are documented there.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from linslam.outliers.options import OutlierOptions
from linslam.rows import Rows
from linslam.se2 import between_batch, compose_batch, inverse_batch


def adjoint(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(n, 3, 3)` adjoints of `(n, 3)` poses, for `[x, y, θ]` perturbations:
    `T Exp(ξ) T⁻¹ = Exp(Ad(T) ξ)`."""
    c, s = np.cos(T[:, 2]), np.sin(T[:, 2])
    Ad = np.zeros((len(T), 3, 3))
    Ad[:, 0, 0], Ad[:, 0, 1], Ad[:, 0, 2] = c, -s, T[:, 1]
    Ad[:, 1, 0], Ad[:, 1, 1], Ad[:, 1, 2] = s, c, -T[:, 0]
    Ad[:, 2, 2] = 1.0
    return Ad


def carry(Ad: NDArray[np.float64], C: NDArray[np.float64]) -> NDArray[np.float64]:
    """`Ad C Adᵀ` row-wise."""
    return Ad @ C @ Ad.transpose(0, 2, 1)


NONE, RUN, CON = 0, 1, 2  # hop kinds
FAR = 1 << 20  # hop count of nodes a run cannot join


@dataclass
class Alternatives:
    edges: NDArray[np.int64]  # (E,) the constraints tested
    owner: NDArray[np.int64]  # (n,) position in `edges` of each path, grouped
    counts: NDArray[np.int64]  # (E,) paths per constraint
    T: NDArray[np.float64]  # (n, 3) composed transforms
    cov: NDArray[np.float64]  # (n, 3, 3) their covariances
    chi2: NDArray[np.float64]  # (n,) raw χ² of the constraint against each path
    # (n,) the path runs through a constraint rejected for now: no vote in the fences
    tainted: NDArray[np.bool_] | None = None


class SupportGraph:
    """The constraint graph as the test sees it: the odometry chain as prefix products,
    and the other constraints as adjacency lists. Nodes are indices in keyframe order."""

    def __init__(self, options: OutlierOptions) -> None:
        self.options = options
        self.R = options.max_run_keyframes
        self.run_cost = -math.log1p(-min(options.prior_probabilities))
        # chain, per node: segment id, pose in the segment's first frame, prefix covariance
        self.seg = Rows(dtype=np.int64)
        self.P = Rows((3,))
        self.S = Rows((3, 3))
        # constraints, per edge
        self.ei = Rows(dtype=np.int64)
        self.ek = Rows(dtype=np.int64)
        self.T = Rows((3,))
        self.cov = Rows((3, 3))
        self.cost = Rows()  # -log(1 - p): path costs add
        self.usable = Rows(dtype=np.bool_)
        self.rejected = Rows(dtype=np.bool_)  # online: its current verdict is a rejection
        self.is_constraint = Rows(dtype=np.bool_)
        self.adj: list[list[tuple[int, int, int]]] = []
        self._csr: tuple[NDArray, ...] | None = None
        # online: constraints added since the grid index was last built
        self._recent: list[tuple[int, int, int, int]] = []
        self.online = False

    # -- building --

    def append_node(self, T_prev_new: NDArray[np.float64] | None, cov: NDArray | None) -> int:
        """A keyframe; `T_prev_new` is the odometry from the previous one, None: a new segment."""
        n = self.seg.n
        if T_prev_new is None or n == 0:
            self.seg.append(0 if n == 0 else self.seg.view[-1] + 1)
            self.P.append(np.zeros(3))
            self.S.append(self.S.view[-1] if n else np.zeros((3, 3)))
        else:
            self.seg.append(self.seg.view[-1])
            P_new = compose_batch(self.P.view[-1], T_prev_new)
            Ad = adjoint(P_new[None])
            self.S.append(self.S.view[-1] + carry(Ad, cov[None])[0])
            self.P.append(P_new)
        self.adj.append([])
        return n

    def append_edge(self, i: int, k: int, T: NDArray, cov: NDArray, cost: float, constraint: bool):
        e = self.ei.n
        self.ei.append(i)
        self.ek.append(k)
        self.T.append(T)
        self.cov.append(cov)
        self.cost.append(cost)
        self.usable.append(constraint)
        self.rejected.append(False)
        self.is_constraint.append(constraint)
        if constraint:
            self.adj[i].append((k, e, 0))
            self.adj[k].append((i, e, 1))
            self._recent.append((i, k, e, 0))
            self._recent.append((k, i, e, 1))
        return e

    def build_csr(self) -> None:
        """Index the oriented constraints by the cells `(start // R, end // R)` of a grid over
        node pairs, so a query for "leaving near i, arriving near k" reads only the cells it
        needs. Online, constraints added later wait in a short list until the next build."""
        ei, ek = self.ei.view, self.ek.view
        con = np.flatnonzero(self.is_constraint.view)
        start = np.concatenate([ei[con], ek[con]])
        other = np.concatenate([ek[con], ei[con]])
        eid = np.concatenate([con, con])
        direction = np.concatenate([np.zeros(len(con), np.int64), np.ones(len(con), np.int64)])
        n_cells = self.seg.n // self.R + 1
        cell = (start // self.R) * n_cells + other // self.R
        order = np.argsort(cell, kind="stable")
        # only the occupied cells are stored (n_cells² can be huge when runs are short)
        occupied, first = np.unique(cell[order], return_index=True)
        last = np.append(first[1:], len(order))
        self._csr = (
            n_cells,
            (occupied, first, last),
            start[order],
            other[order],
            eid[order],
            direction[order],
        )
        self._recent = []

    # -- queries --

    def _gather_windows(
        self, lo: NDArray[np.int64], hi: NDArray[np.int64], K: NDArray[np.int64], reach: int
    ) -> tuple[NDArray[np.int64], ...]:
        """Oriented constraints leaving nodes `lo[w]..hi[w]` and arriving within `reach` of
        `K[w]` (a superset: the grid's cells), for every window `w`:
        `(owner, start, other, eid, dir)`."""
        if self.online and (self._csr is None or len(self._recent) > max(512, self.ei.n // 8)):
            self.build_csr()
        n_cells, (occupied, cell_first, cell_last), start, other, eid, direction = self._csr
        R = self.R
        span = reach // R + 1
        s_cells = (lo // R)[:, None] + np.arange(2 * span + 1)[None, :]
        o_cells = (K // R - span)[:, None] + np.arange(2 * span + 1)[None, :]
        ok_s = (s_cells <= (hi // R)[:, None]) & (s_cells < n_cells)
        ok_o = (o_cells >= 0) & (o_cells < n_cells)
        cells = s_cells[:, :, None] * n_cells + o_cells[:, None, :]
        valid = ok_s[:, :, None] & ok_o[:, None, :]
        owner = np.broadcast_to(np.arange(len(lo))[:, None, None], cells.shape)[valid]
        cells = cells[valid]
        at = np.minimum(np.searchsorted(occupied, cells), max(len(occupied) - 1, 0))
        hit = (occupied[at] == cells) if len(occupied) else np.zeros(len(cells), bool)
        first = np.where(hit, cell_first[at] if len(occupied) else 0, 0)
        last = np.where(hit, cell_last[at] if len(occupied) else 0, 0)
        lengths = last - first
        owner = np.repeat(owner, lengths)
        offsets = np.cumsum(lengths) - lengths
        pos = np.arange(int(lengths.sum())) - np.repeat(offsets - first, lengths)
        found = [owner, start[pos], other[pos], eid[pos], direction[pos]]
        if self._recent:
            recent = np.asarray(self._recent, dtype=np.int64)
            hit_w, hit_r = np.nonzero(
                (recent[None, :, 0] >= lo[:, None])
                & (recent[None, :, 0] <= hi[:, None])
                & (np.abs(recent[None, :, 1] - K[:, None]) <= reach + R)
            )
            extra = [hit_w] + [recent[hit_r, c] for c in range(4)]
            found = [np.concatenate([a, b]) for a, b in zip(found, extra, strict=True)]
        return tuple(found)

    def candidate_paths(self, edges: NDArray[np.int64]) -> tuple[NDArray, NDArray]:
        """Alternative paths from `i` to `k` of each constraint in `edges`, best first.

        Returns `(n, 3, 3)` paths and `(n,)` the position in `edges` each belongs to (grouped,
        at most `max_alternatives` per constraint). A path is three hop slots `(kind, a, b)`:
        a run of odometry from node `a` to node `b`, a constraint `a` traversed forwards
        (`b = 0`) or backwards (`b = 1`), or nothing.
        """
        opt = self.options
        H, R = opt.max_hops, self.R
        seg, usable, cost = self.seg.view, self.usable.view, self.cost.view
        edges = np.asarray(edges, dtype=np.int64)
        Ie, Ke = self.ei.view[edges], self.ek.view[edges]

        def hops(x: NDArray, y: NDArray) -> NDArray:
            h = -(-np.abs(x - y) // R)
            return np.where(seg[x] == seg[y], h, FAR)

        # the odometry chain itself
        h0 = hops(Ie, Ke)
        w0 = np.flatnonzero((h0 >= 1) & (h0 <= H))
        chain = np.zeros((len(w0), 9), np.int64)
        chain[:, 0], chain[:, 1], chain[:, 2] = RUN, Ie[w0], Ke[w0]
        chain_cost, chain_hops, chain_len = self.run_cost * h0[w0], h0[w0], np.abs(Ke - Ie)[w0]

        # one constraint a -> b, runs i -> a and b -> k (parallel constraints when a=i, b=k)
        reach = (H - 1) * R
        lo = np.maximum(Ie - reach, 0)
        hi = np.minimum(Ie + reach, len(seg) - 1)
        # windows stop at the segment's ends (segments are contiguous in node order)
        lo = np.where(seg[lo] == seg[Ie], lo, np.searchsorted(seg, seg[Ie], side="left"))
        hi = np.where(seg[hi] == seg[Ie], hi, np.searchsorted(seg, seg[Ie], side="right") - 1)
        w, a, b, eid, d = self._gather_windows(lo, hi, Ke, reach)
        i, k = Ie[w], Ke[w]
        keep = (eid != edges[w]) & usable[eid] & (a != k) & (b != i)
        w, a, b, eid, d, i, k = w[keep], a[keep], b[keep], eid[keep], d[keep], i[keep], k[keep]
        h1, h2 = np.where(a == i, 0, hops(i, a)), np.where(b == k, 0, hops(b, k))
        keep = h1 + h2 + 1 <= H
        w, a, b, eid, d, i, k, h1, h2 = (x[keep] for x in (w, a, b, eid, d, i, k, h1, h2))
        one = np.zeros((len(w), 9), np.int64)
        one[:, 0] = np.where(h1 > 0, RUN, NONE)
        one[:, 1], one[:, 2] = i, a
        one[:, 3], one[:, 4], one[:, 5] = CON, eid, d
        one[:, 6] = np.where(h2 > 0, RUN, NONE)
        one[:, 7], one[:, 8] = b, k
        one_cost = cost[eid] + self.run_cost * ((h1 > 0).astype(float) + (h2 > 0))
        one_hops, one_len = 1 + h1 + h2, np.abs(a - i) + np.abs(k - b)

        # two and three constraints: small loops over the neighbours of i and k
        rows: list[tuple[int, ...]] = []
        owners: list[int] = []
        costs: list[float] = []
        hop_counts: list[int] = []
        run_lengths: list[int] = []
        if H >= 2:
            adj = self.adj
            R_ = self.R

            def hop(x: int, y: int) -> int:
                if x == y:
                    return 0
                return -(-abs(x - y) // R_) if seg[x] == seg[y] else FAR

            for pos, (e, i_, k_) in enumerate(
                zip(edges.tolist(), Ie.tolist(), Ke.tolist(), strict=True)
            ):
                at_i = [
                    (o, e1, d1) for (o, e1, d1) in adj[i_] if e1 != e and usable[e1] and o != k_
                ]
                at_k = [
                    (o, e3, d3) for (o, e3, d3) in adj[k_] if e3 != e and usable[e3] and o != i_
                ]
                if not at_i and not at_k:
                    continue
                # i -> b -> c (-> k by a run, or c = k)
                for b_, e1, d1 in at_i:
                    for c, e2, d2 in adj[b_]:
                        if e2 in (e, e1) or c == i_ or not usable[e2]:
                            continue
                        hr = hop(c, k_)
                        if hr <= H - 2:
                            rows.append((CON, e1, d1, CON, e2, d2, RUN if hr else NONE, c, k_))
                            owners.append(pos)
                            costs.append(cost[e1] + cost[e2] + (self.run_cost if hr else 0.0))
                            hop_counts.append(2 + hr)
                            run_lengths.append(abs(k_ - c))
                # i -> a by a run, a -> c -> k
                for c, e3, d3 in at_k:
                    for a_, e2, d2 in adj[c]:
                        if e2 in (e, e3) or a_ in (i_, k_) or not usable[e2]:
                            continue
                        hr = hop(i_, a_)
                        if hr <= H - 2:
                            rows.append((RUN, i_, a_, CON, e2, 1 - d2, CON, e3, 1 - d3))
                            owners.append(pos)
                            costs.append(cost[e2] + cost[e3] + self.run_cost)
                            hop_counts.append(2 + hr)
                            run_lengths.append(abs(a_ - i_))
                if H < 3:
                    continue
                # i -> b, a run b -> c, c -> k
                for b_, e1, d1 in at_i:
                    for c, e3, d3 in at_k:
                        if e3 != e1 and b_ != c and hop(b_, c) == 1:
                            rows.append((CON, e1, d1, RUN, b_, c, CON, e3, 1 - d3))
                            owners.append(pos)
                            costs.append(cost[e1] + cost[e3] + self.run_cost)
                            hop_counts.append(3)
                            run_lengths.append(abs(c - b_))
                # i -> b -> c -> k, three constraints
                into_k: dict[int, list[tuple[int, int]]] = {}
                for c, e3, d3 in at_k:
                    into_k.setdefault(c, []).append((e3, 1 - d3))
                for b_, e1, d1 in at_i:
                    for c, e2, d2 in adj[b_]:
                        if c in (i_, k_) or e2 in (e, e1) or not usable[e2]:
                            continue
                        for e3, d3 in into_k.get(c, ()):
                            if e3 != e1 and e3 != e2:
                                rows.append((CON, e1, d1, CON, e2, d2, CON, e3, d3))
                                owners.append(pos)
                                costs.append(cost[e1] + cost[e2] + cost[e3])
                                hop_counts.append(3)
                                run_lengths.append(0)

        paths = np.concatenate([chain, one, np.asarray(rows, np.int64).reshape(-1, 9)])
        owner = np.concatenate([w0, w, np.asarray(owners, np.int64)])
        all_cost = np.concatenate([chain_cost, one_cost, np.asarray(costs, float)])
        all_hops = np.concatenate([chain_hops, one_hops, np.asarray(hop_counts, np.int64)])
        all_len = np.concatenate([chain_len, one_len, np.asarray(run_lengths, np.int64)])
        # low prior outlier probability first (§5), then fewer hops, then shorter runs
        order = np.lexsort((all_len, all_hops, np.round(all_cost, 9), owner))
        owner = owner[order]
        group_start = np.searchsorted(owner, owner, side="left")
        rank = np.arange(len(owner)) - group_start
        order = order[rank < opt.max_alternatives]
        return paths[order].reshape(-1, 3, 3), owner[rank < opt.max_alternatives]

    def compose_paths(self, paths: NDArray[np.int64]) -> tuple[NDArray, NDArray]:
        """`(n, 3)` composed transforms and `(n, 3, 3)` covariances of `(n, 3, 3)` paths.

        Covariances are of right perturbations (`T Exp(ξ)`, g2o's error convention), to first
        order: `Σ = Ad(T₂T₃)⁻¹ Σ₁ Ad(T₂T₃)⁻ᵀ + Ad(T₃)⁻¹ Σ₂ Ad(T₃)⁻ᵀ + Σ₃`.
        """
        flat = paths.reshape(-1, 3)
        T, C = self._hop_transforms(flat[:, 0], flat[:, 1], flat[:, 2])
        T, C = T.reshape(-1, 3, 3), C.reshape(-1, 3, 3, 3)
        T23 = compose_batch(T[:, 1], T[:, 2])
        T_all = compose_batch(T[:, 0], T23)
        C_all = (
            carry(adjoint(inverse_batch(T23)), C[:, 0])
            + carry(adjoint(inverse_batch(T[:, 2])), C[:, 1])
            + C[:, 2]
        )
        return T_all, C_all

    def _hop_transforms(self, kind: NDArray, a: NDArray, b: NDArray) -> tuple[NDArray, NDArray]:
        n = len(kind)
        T = np.zeros((n, 3))
        C = np.zeros((n, 3, 3))
        run = np.flatnonzero(kind == RUN)
        if len(run):
            ra, rb = a[run], b[run]
            lo, hi = np.minimum(ra, rb), np.maximum(ra, rb)
            P, S = self.P.view, self.S.view
            T_lo_hi = between_batch(P[lo], P[hi])
            C_lo_hi = carry(adjoint(inverse_batch(P[hi])), S[hi] - S[lo])
            back = ra > rb
            T_run, C_run = T_lo_hi.copy(), C_lo_hi.copy()
            if np.any(back):
                T_run[back] = inverse_batch(T_lo_hi[back])
                C_run[back] = carry(adjoint(T_lo_hi[back]), C_lo_hi[back])
            T[run], C[run] = T_run, C_run
        con = np.flatnonzero(kind == CON)
        if len(con):
            eid, rev = a[con], b[con] == 1
            T_con, C_con = self.T.view[eid].copy(), self.cov.view[eid].copy()
            if np.any(rev):
                C_con[rev] = carry(adjoint(T_con[rev]), C_con[rev])
                T_con[rev] = inverse_batch(T_con[rev])
            T[con], C[con] = T_con, C_con
        return T, C

    def alternatives(self, edges: ArrayLike) -> Alternatives:
        """The alternative paths of each constraint in `edges`, composed, with the raw χ² of
        each constraint against each of its alternatives (file covariances, unscaled)."""
        edges = np.asarray(edges, dtype=np.int64).reshape(-1)
        paths, owner = self.candidate_paths(edges)
        A, CA = self.compose_paths(paths)
        z, Cz = self.T.view[edges], self.cov.view[edges]
        err = between_batch(A, z[owner])
        d2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(CA + Cz[owner]), err)
        con = paths[:, :, 0] == CON
        tainted = np.any(con & self.rejected.view[np.where(con, paths[:, :, 1], 0)], axis=1)
        counts = np.bincount(owner, minlength=len(edges))
        return Alternatives(edges, owner, counts, A, CA, d2, tainted)

    def extended_alternatives(
        self, edges: ArrayLike, allowed: NDArray[np.bool_], noise_scale: float
    ) -> Alternatives:
        """Longer alternative paths for constraints the 3-hop search left without any.

        Shortest paths (scipy's Dijkstra) through the odometry chain and the `allowed`
        constraints only, a run of `max_run_keyframes` weighing one hop and a constraint
        one hop, up to `extended_max_hops`; up to `extended_paths` of them that share no
        constraint, found one after the other with the constraints used so far removed. The
        search stops as soon as the χ² majority is decided, or after a path of odometry only.
        """
        opt = self.options
        edges = np.asarray(edges, dtype=np.int64).reshape(-1)
        n, R = self.seg.n, self.R
        seg, ei, ek, cost = self.seg.view, self.ei.view, self.ek.view, self.cost.view
        steps = np.flatnonzero(seg[1:] == seg[:-1])
        con = np.flatnonzero(allowed)
        lo = np.concatenate([steps, np.minimum(ei[con], ek[con])])
        hi = np.concatenate([steps + 1, np.maximum(ei[con], ek[con])])
        weight = np.concatenate([np.full(len(steps), 1.0 / R), 1.0 + 0.01 * cost[con]])
        which = np.concatenate([np.full(len(steps), -1), con])
        # one graph edge per node pair: the lightest (the chain, else the likeliest constraint)
        key = lo * n + hi
        order = np.lexsort((weight, key))
        first = order[np.r_[True, key[order][1:] != key[order][:-1]]] if len(order) else order
        lo, hi, weight, which = lo[first], hi[first], weight[first], which[first]
        pair_of = {int(k_): p for p, k_ in enumerate((lo * n + hi).tolist())}
        G = csr_matrix(
            (
                np.concatenate([weight, weight]),
                (np.concatenate([lo, hi]), np.concatenate([hi, lo])),
            ),
            shape=(n, n),
        )
        indptr, indices = G.indptr, G.indices
        rows = np.repeat(np.arange(n), np.diff(indptr))

        def positions(p: int) -> list[int]:
            out = []
            for r, c in ((lo[p], hi[p]), (hi[p], lo[p])):
                row = indices[indptr[r] : indptr[r + 1]]
                out.append(int(indptr[r] + np.searchsorted(row, c)))
            return out

        owners: list[int] = []
        Ts: list[NDArray] = []
        Cs: list[NDArray] = []
        chi2s: list[float] = []
        for pos, e in enumerate(edges.tolist()):
            i, k = int(ei[e]), int(ek[e])
            z, Cz = self.T.view[e], self.cov.view[e]
            removed: list[tuple[int, float]] = []
            agree = disagree = 0
            for _ in range(opt.extended_paths):
                # meet in the middle: search D/2 from both ends; the shortest path has an
                # edge (u, v) with d_i(u) <= D/2 and d_k(v) <= D/2
                dist, pred = dijkstra(
                    G,
                    directed=True,
                    indices=[i, k],
                    return_predecessors=True,
                    limit=0.5 * opt.extended_max_hops,
                )
                through = dist[0][rows] + G.data + dist[1][indices]
                best = int(np.argmin(through)) if len(through) else -1
                if best < 0 or not through[best] <= opt.extended_max_hops:
                    break
                u, v = int(rows[best]), int(indices[best])
                nodes = [u]
                while nodes[-1] != i:
                    nodes.append(int(pred[0][nodes[-1]]))
                nodes.reverse()
                nodes.append(v)
                while nodes[-1] != k:
                    nodes.append(int(pred[1][nodes[-1]]))
                hops: list[tuple[int, int, int]] = []
                used: list[int] = []
                run_start = None
                for u, v in itertools.pairwise(nodes):
                    p = pair_of[min(u, v) * n + max(u, v)]
                    if which[p] < 0:
                        run_start = u if run_start is None else run_start
                        continue
                    if run_start is not None:
                        hops.append((RUN, run_start, u))
                        run_start = None
                    c = int(which[p])
                    hops.append((CON, c, 0 if ei[c] == u else 1))
                    used.append(p)
                if run_start is not None:
                    hops.append((RUN, run_start, k))
                T, C = self._compose_sequence(hops)
                err = between_batch(T[None], z[None])[0]
                d2 = float(err @ np.linalg.solve(C + Cz, err))
                owners.append(pos)
                Ts.append(T)
                Cs.append(C)
                chi2s.append(d2)
                if d2 / noise_scale <= opt.chi2_gate:
                    agree += 1
                else:
                    disagree += 1
                decided = 2 * agree >= opt.extended_paths or 2 * disagree > opt.extended_paths
                if decided or not used:
                    break
                for p in used:
                    for q in positions(p):
                        removed.append((q, float(G.data[q])))
                        G.data[q] = 1e9  # beyond any limit: the constraint is out
            for q, w in removed:
                G.data[q] = w
        owner = np.asarray(owners, dtype=np.int64)
        return Alternatives(
            edges,
            owner,
            np.bincount(owner, minlength=len(edges)),
            np.asarray(Ts, dtype=np.float64).reshape(-1, 3),
            np.asarray(Cs, dtype=np.float64).reshape(-1, 3, 3),
            np.asarray(chi2s, dtype=np.float64),
        )

    def _compose_sequence(self, hops: list[tuple[int, int, int]]) -> tuple[NDArray, NDArray]:
        """Compose any number of hops, with the right-perturbation covariance."""
        arr = np.asarray(hops, dtype=np.int64).reshape(-1, 3)
        T_h, C_h = self._hop_transforms(arr[:, 0], arr[:, 1], arr[:, 2])
        T, C = np.zeros(3), np.zeros((3, 3))
        for t, c in zip(T_h, C_h, strict=True):
            Ad = adjoint(inverse_batch(t)[None])[0]
            C = Ad @ C @ Ad.T + c
            T = compose_batch(T, t)
        return T, C
