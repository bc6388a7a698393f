"""The seed's Processes 1 and 2 as data arrive: coincident sets and similarity rows (§2).

Every keyframe's predecessor is the previous keyframe (the chain). On arrival a keyframe
whose step is not significant (the batch's rule, `linslam.structure`) joins the
predecessor's coincident set and adds no position unknown (and no virtual node); otherwise
it opens a set whose virtual node is defined there and then by its odometry constraint
(§2.3). Every constraint is re-expressed
between its ends' sets and appends its two similar-triangle rows, one at each end's set
(DESIGN.md's Process 1 reading). Nothing proportional to the graph is rebuilt per call;
`estimate` solves the seed's system from these buffers when asked.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
from numpy.typing import NDArray

from linslam.errors import GraphError
from linslam.online.arrivals import Arrivals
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

    @property
    def num_sets(self) -> int:
        return self.first_member.n

    # --- arrivals --------------------------------------------------------------------------

    def add_first_keyframe(self) -> None:
        """Keyframe 0: the first set, at the origin."""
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
        if a == b:
            return  # inside a set: headings only (§6.2)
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
        import scipy.sparse as sp

        from linslam.similarity import SimilaritySystem

        R = self.row_w.n
        G = self.num_sets
        rows = np.repeat(np.arange(R), 3)
        L = sp.csr_matrix(
            (self.row_vals.view.ravel(), (rows, self.row_cols.view.ravel())), shape=(R, 2 * G)
        )
        return SimilaritySystem(L=L, weight=self.row_w.view.copy(), num_groups=G)

    def estimate(self) -> NDArray[np.float64]:
        """The seed's poses (§2-§6) from these buffers (solved afresh when called)."""
        from linslam.headings import seed_headings
        from linslam.refine import express_in_frame_of, poses_from
        from linslam.scale import quartic_coefficients, scale_from_quartic
        from linslam.similarity import solve_shape

        graph = self.arrivals.graph()
        tree, reduced = self.spanning_tree(), self.reduced_graph()
        phi = solve_shape(self.similarity_system())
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
        return express_in_frame_of(poses_from(theta, np.column_stack([p.real, p.imag])), 0)
