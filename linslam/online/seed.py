"""The seed's Processes 1 and 2 as data arrive: coincident sets and similarity rows (§2),
and the seed's estimate solved incrementally.

Every keyframe's predecessor is the previous keyframe (the chain). On arrival a keyframe
whose step is not significant (the batch's rule, `linslam.structure`) joins the
predecessor's coincident set and adds no position unknown (and no virtual node); otherwise
it opens a set whose virtual node is defined there and then by its odometry constraint
(§2.3). Every constraint is re-expressed
between its ends' sets and appends its two similar-triangle rows, one at each end's set
(DESIGN.md's Process 1 reading). Nothing proportional to the graph is rebuilt per call.

The estimate (`estimate`) solves `L p = 0` with the anchors `p_0 = 0`, `p_1 = 1` (§2.4) on
a `linslam.online.chain.GrowingSystem` over `(p_g, δ_g = v_g - p_g)` per set, in which a
row reads `p_o - p_s - ω δ_s`: a new set is a pendant (its two defining rows only it can
satisfy, `p_g = p_{g-1} + ω δ_{g-1}` and `δ_g = -ω δ_{g-1} / ω_g`, `|ω| = ω_g`), so a
keyframe that only extends the chain needs no solve, and a closure is a few PCG
iterations on the kept factor. Then the scale from the quartic (§3) and the headings
(§6) over every constraint, vectorised. With GPS the §4.2 triangles (Processes 3-4) are
rows among sets; they are drawn afresh from all the fixes when a fix arrives (Process 4's
seeded draws range over every fix, as in the batch), and the system is refactorised then.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.errors import GraphError
from linslam.online.arrivals import Arrivals
from linslam.online.chain import Chain, GrowingSystem, SolveStats, bincount, normal_triplets
from linslam.rows import Rows
from linslam.se2 import compose_pose, inverse_batch, inverse_pose
from linslam.structure import (
    ReducedGraph,
    RunningMotionCap,
    SpanningTree,
    step_is_coincident,
    step_mahalanobis2_scalar,
)


class SeedSystem:
    """Coincident sets, re-expressed constraints and the rows of `L p = 0`, grown on arrival.

    Args:
        arrivals: the keyframes and constraints (shared with the other stages).
        eps: coincidence threshold in metres; None: the batch's significance test
            (`linslam.structure.coincident_steps`), its cap from the steps so far.
    """

    def __init__(self, arrivals: Arrivals, eps: float | None) -> None:
        self.arrivals = arrivals
        self.eps = eps
        self._motion = RunningMotionCap()
        self.var = Rows()  # the seed's single variance per constraint (§4.3)
        # Keyframes.
        self.group = Rows(dtype=np.intp)  # coincident set (§2.3)
        self.T_first = Rows((3,))  # pose in the set's reference frame
        self.var_first = Rows()
        # Coincident sets.
        self.first_member = Rows(dtype=np.intp)
        self.set_parent_edge = Rows(dtype=np.intp)
        self.u = Rows(dtype=np.complex128)  # virtual-node direction in the set's frame
        self.var_v = Rows()
        # Constraints between the sets' reference frames, and the similarity rows.
        self.ea = Rows(dtype=np.intp)
        self.eb = Rows(dtype=np.intp)
        self.T_ab = Rows((3,))
        self.var_ab = Rows()
        self.row_cols = Rows((3,), dtype=np.intp)
        self.row_vals = Rows((3,), dtype=np.complex128)
        self.row_w = Rows()
        self.first_row = Rows(dtype=np.intp)  # per constraint: its first row, -1 inside a set
        # per set: the rows of its defining constraint at set g - 1 and at g (set 0: none)
        self.defining_rows = Rows((2,), dtype=np.intp)
        # The incremental solve: (p, δ) per set, p_0 and p_1 anchored (§2.4).
        self.stats = SolveStats()
        self._system = GrowingSystem(
            "online similarity (seed §2)", q=2, fixed=np.array([[True, False], [True, False]])
        )
        self._x: NDArray[np.complex128] | None = None  # (G, 2) of the last solve
        self._solved = (0, 0)  # sets and rows of the last solve
        self._triangles = None  # (key, Triangles over sets) of the last solve with GPS

    @property
    def num_sets(self) -> int:
        return self.first_member.n

    # --- arrivals --------------------------------------------------------------------------

    def add_first_keyframe(self) -> None:
        """Keyframe 0: the first set, at the origin."""
        self.defining_rows.append((-1, -1))
        self.group.append(0)
        self.T_first.append((0.0, 0.0, 0.0))
        self.var_first.append(0.0)
        self.first_member.append(0)
        self.set_parent_edge.append(-1)
        self.u.append(1.0)
        self.var_v.append(0.0)

    def add_variance(self, cov: NDArray) -> None:
        """The seed's variance of a constraint that just arrived: the mean of x and y."""
        self.var.append(0.5 * (cov[0, 0] + cov[1, 1]))

    def add_keyframe(self, n: int, e: int, T_prev_new, cov: NDArray) -> None:
        """Process 1 (§2.3): keyframe `n` joins its predecessor's set, or opens a new one."""
        prev = n - 1
        # The batch's significance rule (linslam.structure) on the stored constraint `e`,
        # whose covariance is `cov`, with the cap of the steps so far.
        T_first = compose_pose(self.T_first.data[prev], T_prev_new)
        step = math.hypot(float(T_prev_new[0]), float(T_prev_new[1]))
        if self.eps is None:
            d2 = step_mahalanobis2_scalar(self.arrivals.T.data[e], cov)
            self._motion.add(step, d2)
            offset = math.hypot(T_first[0], T_first[1])
            joins = step_is_coincident(d2, offset, self._motion.cap_m)
        else:
            joins = step < self.eps
        var_e = self.var.data[e]
        if joins:
            g = int(self.group.data[prev])
            self.group.append(g)
            self.T_first.append(T_first)
            self.var_first.append(self.var_first.data[prev] + var_e)
        else:
            g = self.first_member.n
            self.group.append(g)
            self.T_first.append((0.0, 0.0, 0.0))
            self.var_first.append(0.0)
            self.first_member.append(n)
            self.set_parent_edge.append(e)
            self.u.append(1.0)
            self.var_v.append(0.0)
            if g == 1:
                self.set_parent_edge.data[0] = e
        self._reduce_edge(e)
        if self.group.data[n] != self.group.data[prev]:
            # The virtual nodes this edge defines exist now; their rows were waiting for them.
            g = int(self.group.data[n])
            self._define_virtual(g, e)
            if g == 1:
                self._define_virtual(0, e)
            self._similarity_rows(e)
            r = int(self.first_row.data[e])
            at_prev = int(self.row_cols.data[r, 1]) // 2 == g - 1
            self.defining_rows.append((r, r + 1) if at_prev else (r + 1, r))

    def add_constraint(self, e: int) -> None:
        """Process 2: constraint `e` between known keyframes gives its rows."""
        self._reduce_edge(e)
        self._similarity_rows(e)

    def _define_virtual(self, g: int, e: int) -> None:
        """Direction of set `g`'s virtual node in its frame, from its defining edge `e` (§2.2)."""
        x, y, theta = self.T_ab.data[e].tolist()  # Python floats: scalar arithmetic is faster
        t_ab = complex(x, y)
        t = -t_ab * cmath.exp(-1j * theta) if self.eb.data[e] == g else t_ab
        if abs(t) == 0.0:
            raise GraphError(
                f"keyframe {self.first_member.data[g]} coincides exactly with its predecessor, "
                "so its virtual node is not localizable (seed §2.4); use a positive eps",
                np.array([self.first_member.data[g]]),
            )
        self.u.data[g] = t / abs(t)
        self.var_v.data[g] = self.var_ab.data[e]

    def _reduce_edge(self, e: int) -> None:
        """Re-express constraint `e` between its ends' sets' reference frames (§2.3)."""
        arrivals = self.arrivals
        i, k = arrivals.ei.data[e], arrivals.ek.data[e]
        a, b = self.group.data[i], self.group.data[k]
        self.ea.append(a)
        self.eb.append(b)
        T = arrivals.T.data[e]
        if self.first_member.data[a] != i:
            T = compose_pose(self.T_first.data[i], T)
        if self.first_member.data[b] != k:
            T = compose_pose(T, inverse_pose(self.T_first.data[k]))
        self.T_ab.append(T)
        self.var_ab.append(self.var.data[e] + self.var_first.data[i] + self.var_first.data[k])

    def _similarity_rows(self, e: int) -> None:
        """The constraint's two rows `p_o - p_s - ω (v_s - p_s) = 0`, one at each end (§2.2)."""
        a, b = int(self.ea.data[e]), int(self.eb.data[e])
        while self.first_row.n <= e:
            self.first_row.append(-1)
        if a == b:
            return  # inside a set: headings only (§6.2)
        self.first_row.data[e] = self.row_w.n
        x, y, theta = self.T_ab.data[e].tolist()  # Python floats: scalar arithmetic is faster
        t_ab = complex(x, y)
        t_ba = -t_ab * cmath.exp(-1j * theta)
        for s, o, t in ((a, b, t_ab), (b, a, t_ba)):
            omega = t / self.u.data[s]
            self.row_cols.append((2 * o, 2 * s, 2 * s + 1))
            self.row_vals.append((1.0, omega - 1.0, -omega))
            self.row_w.append(1.0 / (self.var_ab.data[e] + self.var_v.data[s]))

    # --- the seed's system and estimate ----------------------------------------------------

    def spanning_tree(self) -> SpanningTree:
        """The chain as the batch's `SpanningTree` (the predecessor is the previous keyframe)."""
        arrivals = self.arrivals
        n = arrivals.num_keyframes
        parent = np.arange(n) - 1
        edge = arrivals.chain_edge.view.copy()
        T_parent = np.zeros((n, 3))
        if n > 1:
            e = edge[1:]
            T = arrivals.T.data[e]
            flipped = arrivals.ek.data[e] != np.arange(1, n)
            T[flipped] = inverse_batch(T[flipped])
            T_parent[1:] = T
        return SpanningTree(np.arange(n), parent, edge, T_parent)

    def reduced_graph(self) -> ReducedGraph:
        """The coincident sets and re-expressed constraints built on arrival (§2.3)."""
        return ReducedGraph(
            group=self.group.view.copy(),
            first_member=self.first_member.view.copy(),
            T_first_node=self.T_first.view.copy(),
            var_to_first=self.var_first.view.copy(),
            edge_a=self.ea.view.copy(),
            edge_b=self.eb.view.copy(),
            T_ab=self.T_ab.view.copy(),
            variance=self.var_ab.view.copy(),
            parent_edge=self.set_parent_edge.view.copy(),
        )

    def similarity_system(self):
        """`L p = 0` as appended by Processes 1 and 2 (rows in arrival order)."""

        from linslam.similarity import SimilaritySystem

        R = self.row_w.n
        G = self.num_sets
        rows = np.repeat(np.arange(R), 3)
        L = sp.csr_matrix(
            (self.row_vals.view.ravel(), (rows, self.row_cols.view.ravel())), shape=(R, 2 * G)
        )
        return SimilaritySystem(L=L, weight=self.row_w.view.copy(), num_groups=G)

    def estimate(self, gps=None, options=None) -> NDArray[np.float64]:
        """The seed's `(N, 3)` poses (§2-§6), keyframe 0 at identity; with GPS fixes `gps`
        (`GpsMeasurements`, two keyframes or more) the §4.2 triangles enter `L` and the
        answer is aligned rigidly to the fixes (ENU), as the batch's refine="none"."""
        from linslam.headings import seed_headings
        from linslam.refine import express_in_frame_of, poses_from
        from linslam.scale import quartic_coefficients, scale_from_quartic

        graph = _ArrivedGraph(self.arrivals, self.var)
        tree, reduced = self.spanning_tree(), self.reduced_graph()
        phi = self.shape(self._triangles_for(gps, options))
        inter = reduced.inter
        x = 1.0
        if reduced.num_groups > 1:
            a = phi[reduced.edge_a[inter]] - phi[reduced.edge_b[inter]]
            rho = np.hypot(reduced.T_ab[inter, 0], reduced.T_ab[inter, 1])
            x = scale_from_quartic(quartic_coefficients(a, np.zeros_like(a), rho))
        set_positions = x * phi
        theta, theta_first = seed_headings(graph, tree, reduced, set_positions)
        grp = reduced.group
        t_first = reduced.T_first_node[:, 0] + 1j * reduced.T_first_node[:, 1]
        p = set_positions[grp] + np.exp(1j * theta_first[grp]) * t_first
        poses = express_in_frame_of(poses_from(theta, np.column_stack([p.real, p.imag])), 0)
        if gps is None:
            return poses
        from linslam.gps import align_to_fixes
        from linslam.se2 import SE2, align_batch

        angle, t = align_to_fixes(poses[:, :2], gps)
        return align_batch(poses, SE2.from_xy_theta(t[0], t[1], angle))

    def _triangles_for(self, gps, options):
        """The §4.2 triangles among sets for the fixes `gps` (kept while the fixes are)."""
        if gps is None:
            return None
        from linslam.gps import GpsOptions, gps_triangles
        from linslam.similarity import Triangles

        key = (gps.keyframe.tobytes(), gps.enu_m.tobytes(), gps.sigma_m.tobytes())
        if self._triangles is None or self._triangles[0] != key:
            triangles = gps_triangles(gps, options or GpsOptions())
            g = self.group.view
            i, j, k = g[triangles.i], g[triangles.j], g[triangles.k]
            ok = (i != j) & (i != k) & (j != k)  # degenerate once re-indexed to sets: dropped
            sets = Triangles(i[ok], j[ok], k[ok], triangles.omega[ok], triangles.weight[ok])
            self._triangles = (key, sets)
            self._system.reset()  # new rows all over the system: refactorise
        return self._triangles[1]

    def shape(self, triangles=None) -> NDArray[np.complex128]:
        """`(G,)` set positions `φ` for the anchors `p_0 = 0`, `p_1 = 1` (so `p = x φ`, §3),
        solved incrementally (module docstring); `triangles`: GPS rows among sets."""
        G, R = self.num_sets, self.row_w.n
        if G <= 2:
            return np.arange(G, dtype=complex)  # the anchors alone
        cols = self.row_cols.view
        other, own = cols[:, 0] // 2, cols[:, 1] // 2
        omega = -self.row_vals.view[:, 2]  # a row p_o + (ω-1) p_s - ω v_s = p_o - p_s - ω δ_s
        w = self.row_w.view
        x0 = self._extended(G, other, own, omega)
        if self._only_pendants_since_last_solve(G, R) and self._system.factor is not None:
            self._x = x0
            self._solved = (G, R)
            return x0[:, 0].copy()
        tri = triangles

        def apply(x: NDArray) -> NDArray:
            out = np.zeros((G, 2), dtype=complex)
            r = w * (x[other, 0] - x[own, 0] - omega * x[own, 1])
            out[:, 0] = bincount(other, r, G) - bincount(own, r, G)
            out[:, 1] = -bincount(own, np.conj(omega) * r, G)
            if tri is not None and len(tri):
                rt = tri.weight * (x[tri.k, 0] + (tri.omega - 1.0) * x[tri.i, 0]
                                   - tri.omega * x[tri.j, 0])  # fmt: skip
                out[:, 0] += (
                    bincount(tri.k, rt, G)
                    + bincount(tri.i, np.conj(tri.omega - 1.0) * rt, G)
                    - bincount(tri.j, np.conj(tri.omega) * rt, G)
                )
            return out

        def matrix():
            columns = np.column_stack([2 * other, 2 * own, 2 * own + 1])
            values = np.column_stack([np.ones(R), -np.ones(R), -omega])
            weights = w
            if tri is not None and len(tri):
                columns = np.concatenate(
                    [columns, np.column_stack([2 * tri.k, 2 * tri.i, 2 * tri.j])]
                )
                values = np.concatenate(
                    [values, np.column_stack([np.ones(len(tri)), tri.omega - 1.0, -tri.omega])]
                )
                weights = np.concatenate([w, tri.weight])
            keep = np.cumsum(free) - 1  # p_0 and p_1 are the anchors
            keep[~free] = -1
            return normal_triplets(columns, values, weights, keep)

        def chain(nf: int) -> Chain:
            return self._chain(nf, G, own, omega, w)

        free = self._system.free_mask(G).ravel()

        anchor = np.zeros((G, 2), dtype=complex)
        anchor[1, 0] = 1.0
        y0 = x0 - anchor
        y = self._system.solve(apply, matrix, chain, -apply(anchor), y0, self.stats)
        self._x = y + anchor
        self._solved = (G, R)
        return self._x[:, 0].copy()

    def _extended(self, G, other, own, omega) -> NDArray[np.complex128]:
        """The last solution with the sets since placed along the chain (their own rows
        satisfied exactly): the warm start, and the answer when nothing else arrived."""
        x = np.zeros((G, 2), dtype=complex)
        done = 0 if self._x is None else len(self._x)
        if done:
            x[:done] = self._x
        else:  # the anchors, and set 0's virtual node from its defining row
            x[1, 0] = 1.0
            done = 2
            r0 = self._defining_rows(1)
            x[0, 1] = (x[1, 0] - x[0, 0]) / omega[r0[0]]
            x[1, 1] = (x[0, 0] - x[1, 0]) / omega[r0[1]]
        for g in range(done, G):  # a few sets per call: plain Python is quicker here
            at_prev, at_new = self._defining_rows(g)
            x[g, 0] = x[g - 1, 0] + omega[at_prev] * x[g - 1, 1]
            x[g, 1] = (x[g - 1, 0] - x[g, 0]) / omega[at_new]
        return x

    def _defining_rows(self, g: int) -> tuple[int, int]:
        """Rows of set `g`'s defining constraint: the one at set `g - 1`, the one at `g`."""
        r0, r1 = self.defining_rows.data[g]
        return int(r0), int(r1)

    def _only_pendants_since_last_solve(self, G: int, R: int) -> bool:
        """Only new sets' defining rows were appended since the last solve."""
        G0, R0 = self._solved
        return self._x is not None and G0 >= 3 and R - R0 == 2 * (G - G0)

    def _chain(self, nf, G, own, omega, w) -> Chain:
        """The sets from `nf` on as a pendant chain (`Chain`): with `ω₁` the defining row at
        `g - 1` (weight `w₁`) and `ω₂` the one at `g` (`w₂`), `A = [[1, ω₁], [0, -ω₁/ω₂]]`
        and the rows are `D (x_g - A x_{g-1})`, `D = [[1, 0], [-1, -ω₂]]`, so
        `W = Dᴴ diag(w₁, w₂) D = [[w₁ + w₂, w₂ ω₂], [w₂ ω̄₂, w₂ |ω₂|²]]`."""
        rows = self.defining_rows.data[nf:G]
        o1, o2 = omega[rows[:, 0]], omega[rows[:, 1]]
        w1, w2 = w[rows[:, 0]], w[rows[:, 1]]
        det = w1 * w2 * np.abs(o2) ** 2
        W_inv = np.empty((len(rows), 2, 2), dtype=complex)
        W_inv[:, 0, 0] = w2 * np.abs(o2) ** 2 / det
        W_inv[:, 0, 1] = -w2 * o2 / det
        W_inv[:, 1, 0] = np.conj(W_inv[:, 0, 1])
        W_inv[:, 1, 1] = (w1 + w2) / det
        return Chain(W_inv, o1, -o1 / o2)


class _ArrivedGraph:
    """What `seed_headings` reads of a pose graph (ends, measurements, the seed's variance
    per constraint), as views of the buffers: the constraints were checked on arrival, so
    no `PoseGraph` is built (and validated) per estimate."""

    def __init__(self, arrivals: Arrivals, variance: Rows) -> None:
        self.num_nodes = arrivals.num_keyframes
        self.edge_i, self.edge_k, self.T_ik = arrivals.ei.view, arrivals.ek.view, arrivals.T.view
        self._variance = variance.view

    def translation_variance(self) -> NDArray[np.float64]:
        """The seed's variance of every constraint: the mean of its x and y variances."""
        return self._variance
