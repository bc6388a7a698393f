"""The online back-end's estimate with GPS (§4.2), incremental: warm-started PCG.

With GPS the batch's linear stages are (`linslam.solver.refine_linear`, DESIGN.md):

1. the chordal stage: positions `p` and heading vectors `r = e^{iθ}` (relaxed to any complex
   number) by one linear least squares over `p_k - p_i = t_ik r_i` (weight `w_t`),
   `r_k = e^{iθ_ik} r_i` (`w_θ`) and the fixes `p_j = enu_j` (`1/σ_j²`); `θ = arg r`;
2. the positions given `θ`, with the anisotropic information `R Λ Rᵀ` and the fixes as
   priors;
3. between the two, the joint heading correction (LAGO's second phase, as without GPS):
   the chordal headings corrected by the translations in one linear solve over positions
   and heading corrections with the fixes as priors (`linslam.refine.joint_heading_correction`);
4. the gate: a fix whose χ² against the answer exceeds `gate_chi2` is left out and the
   stages repeat (at most `gate_rounds` rounds).

Online, each stage is one sparse SPD system that only grows, solved by conjugate gradients
on `linslam.online.chain.GrowingSystem`: warm-started at the last solution (a new keyframe
starts from its predecessor composed with its odometry, which already satisfies its own
constraint), preconditioned by the factor of the system at its last refactorisation with
the keyframes added since eliminated exactly as a pendant chain. PCG runs to round-off, so
the estimate is the batch GPS solve's (tests: 1e-9). Two shortcuts keep most keyframes
cheap: when only keyframes attached by odometry arrived since the last solve, and no fix,
the last solution extended by composition is the answer (no solve at all); and the gate
starts from its last verdicts, so a settled gate costs one round. The joint correction is
a batch solve of the graph so far, recomputed as the online linear stage's is
(`linslam.online.linear.JOINT_GROWTH`: once the constraints or fixes since the last one reach
2 % of those it saw, and for every `exact` estimate); in between each keyframe carries its
last correction (a new one its predecessor's).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from linslam.gps import GpsMeasurements, GpsOptions, gate_fixes
from linslam.graph import PoseGraph
from linslam.online.chain import Chain, GrowingSystem, SolveStats, bincount, normal_triplets
from linslam.online.linear import JOINT_GROWTH, inverse_weight_blocks
from linslam.refine import joint_heading_correction

logger = logging.getLogger(__name__)

GpsStats = SolveStats  # the work of the incremental GPS stages


class OnlineGps:
    """The two GPS stages and the gate over the online back-end's buffers.

    Args:
        options: the gate's settings (`linslam.gps.GpsOptions`).
        joint_headings: correct the chordal headings by the translations (the batch's
            `refine_linear` with `joint=True`); False: the chordal headings as they are.
        joint_growth: as `linslam.online.linear.IncrementalLinear`'s.
    """

    def __init__(
        self,
        options: GpsOptions | None = None,
        joint_headings: bool = True,
        joint_growth: float = JOINT_GROWTH,
    ) -> None:
        self.options = options or GpsOptions()
        self.joint_headings = joint_headings
        self.joint_growth = joint_growth
        self._correction = np.zeros(0)  # per keyframe: corrected minus chordal heading
        self._joint_seen = (0, 0)  # constraints and fixes the last correction saw
        self._joint_exact = False  # the last solve recomputed the correction
        self.stats = GpsStats()
        self._chordal = GrowingSystem("online chordal (GPS)", q=2)
        self._positions = GrowingSystem("online position (GPS)", q=1, real_linear=True)
        self._pr: NDArray | None = None  # (n, 2) complex: p, r of the last chordal solve
        self._p: NDArray | None = None  # (n,) complex: positions of the last solve
        # What the last solve saw: keyframes, constraints, the fixes and the gate's verdicts.
        self._solved: tuple[int, int] = (0, 0)
        self._solved_gps: GpsMeasurements | None = None
        self._rejected = np.zeros(0, dtype=bool)  # per keyframe: its fix was gated out

    def estimate(
        self,
        ei: NDArray,
        ek: NDArray,
        T: NDArray,
        w_t: NDArray,
        w_th: NDArray,
        mu: NDArray,
        kappa: NDArray,
        chain_edge: NDArray,
        gps: GpsMeasurements,
        graph: Callable[[], PoseGraph] | None = None,
        exact: bool = False,
    ) -> tuple[NDArray, NDArray]:
        """`(N, 3)` poses in ENU and `(M,)` the fixes the gate left out.

        Args:
            ei, ek, T: the constraints (arrival order).
            w_t, w_th: their chordal weights, `2 / (Σxx + Σyy)` and `1 / Σθθ` (the batch's).
            mu, kappa: their translation information as `(μ, κ)` (`linslam.online`).
            chain_edge: `(N,)` each keyframe's odometry constraint (-1 at keyframe 0).
            gps: the fixes so far, fused per keyframe.
            graph: the graph so far (for the joint heading correction; None: none).
            exact: recompute the joint correction now (the final estimate).
        """
        n = len(chain_edge)
        t = T[:, 0] + 1j * T[:, 1]
        rho = np.exp(1j * T[:, 2])
        pr0 = self._extend_chordal(n, ei, ek, t, rho, chain_edge)
        self._extend_correction(n)
        joint = self.joint_headings and graph is not None and n > 1
        if self._only_pendants_since_last_solve(n, len(ei), chain_edge, gps) and (
            not (joint and exact) or self._joint_exact
        ):  # pendants keep a correction exact: each one's row is satisfied by δ_k = δ_i
            return self._propagated(n, ek, t, chain_edge, pr0), self._verdicts(gps)
        m0, f0 = self._joint_seen
        recompute = joint and (
            exact
            or len(ei) - m0 >= self.joint_growth * m0
            or len(gps) - f0 >= self.joint_growth * f0
        )
        graph_now = graph() if recompute else None

        def both_stages(used: GpsMeasurements) -> NDArray:
            nonlocal pr0
            w_g = np.zeros(n)
            np.add.at(w_g, used.keyframe, used.sigma_m**-2)
            g = np.zeros(n, dtype=complex)
            enu = used.enu_m[:, 0] + 1j * used.enu_m[:, 1]
            np.add.at(g, used.keyframe, used.sigma_m**-2 * enu)
            pr = self._solve_chordal(n, ei, ek, t, rho, w_t, w_th, w_g, g, pr0, chain_edge)
            theta = np.angle(pr[:, 1])
            if graph_now is not None:
                corrected = joint_heading_correction(graph_now, theta, None, gps=used)
                self._correction = corrected - theta
            if joint:
                theta = theta + self._correction
            p = self._solve_positions(n, ei, ek, t, mu, kappa, theta, w_g, g, pr[:, 0], chain_edge)
            pr0 = self._pr = pr  # the next round and the next call start here
            self._p = p
            return np.column_stack([p.real, p.imag, theta])

        options = self.options
        poses, rejected = gate_fixes(
            gps, options.gate_chi2, options.gate_rounds, both_stages, self._verdicts(gps)
        )
        self._solved, self._solved_gps = (n, len(ei)), gps
        self._joint_exact = recompute
        if recompute:
            self._joint_seen = (len(ei), len(gps))
        self._rejected = np.zeros(n, dtype=bool)
        self._rejected[gps.keyframe] = rejected
        return poses, rejected

    def _extend_correction(self, n: int) -> None:
        """New keyframes carry their predecessor's heading correction (a pendant: `δ_k = δ_i`,
        its own constraint stays satisfied exactly)."""
        done = len(self._correction)
        if n > done:
            last = self._correction[-1] if done else 0.0
            self._correction = np.concatenate([self._correction, np.full(n - done, last)])

    def _verdicts(self, gps: GpsMeasurements) -> NDArray[np.bool_]:
        """The gate's last verdict of every fix (a new one: in), where the gate starts."""
        known = gps.keyframe < len(self._rejected)
        verdicts = np.zeros(len(gps), dtype=bool)
        verdicts[known] = self._rejected[gps.keyframe[known]]
        return verdicts

    def _only_pendants_since_last_solve(self, n, m, chain_edge, gps) -> bool:
        """Only keyframes attached by their odometry alone arrived since the last solve, and
        no fix: the last solution, extended by composition, is then the least-squares one
        (each new keyframe's only row is satisfied exactly), and the gate's verdicts stand
        (no old residual moved)."""
        n0, m0 = self._solved
        old = self._solved_gps
        if old is None or n0 == 0 or m - m0 != n - n0 or len(old) != len(gps):
            return False
        if n > n0 and chain_edge[n0:n].min() < m0:
            return False
        return (
            np.array_equal(old.keyframe, gps.keyframe)
            and np.array_equal(old.enu_m, gps.enu_m)
            and np.array_equal(old.sigma_m, gps.sigma_m)
        )

    def _propagated(self, n, ek, t, chain_edge, pr) -> NDArray:
        """`(N, 3)` poses: the last solve's, new keyframes by composition in both stages."""
        n0 = len(self._p)
        p = np.empty(n, dtype=complex)
        p[:n0] = self._p
        theta = np.angle(pr[:, 1])
        if self.joint_headings:
            theta = theta + self._correction[:n]
        for j in range(n0, n):  # the positions stage: p_j - p_i = e^{iθ_i} t along the chain
            e = chain_edge[j]
            if ek[e] == j:
                p[j] = p[j - 1] + np.exp(1j * theta[j - 1]) * t[e]
            else:
                p[j] = p[j - 1] - np.exp(1j * theta[j]) * t[e]
        self._pr, self._p = pr, p
        self._solved = (n, self._solved[1] + n - n0)
        return np.column_stack([p.real, p.imag, theta])

    # --- stage 1: chordal -------------------------------------------------------------------

    def _extend_chordal(self, n, ei, ek, t, rho, chain_edge) -> NDArray:
        """The last solution, new keyframes composed from their predecessors (warm start)."""
        pr = np.zeros((n, 2), dtype=complex)
        pr[0] = (0.0, 1.0)
        done = 0 if self._pr is None else len(self._pr)
        if done:
            pr[:done] = self._pr
        for j in range(max(done, 1), n):
            e = chain_edge[j]
            if ek[e] == j:  # p_j = p_i + t r_i, r_j = ρ r_i
                pr[j] = (pr[j - 1, 0] + t[e] * pr[j - 1, 1], rho[e] * pr[j - 1, 1])
            else:  # stored as j -> j-1: r_i = ρ r_j, p_i = p_j + t r_j
                r_j = pr[j - 1, 1] / rho[e]
                pr[j] = (pr[j - 1, 0] - t[e] * r_j, r_j)
        return pr

    def _solve_chordal(self, n, ei, ek, t, rho, w_t, w_th, w_g, g, pr0, chain_edge) -> NDArray:
        def apply(x: NDArray) -> NDArray:
            P, R = x[:, 0], x[:, 1]
            a = w_t * (P[ek] - P[ei] - t * R[ei])
            b = w_th * (R[ek] - rho * R[ei])
            out = np.zeros((n, 2), dtype=complex)
            out[:, 0] = bincount(ek, a, n) - bincount(ei, a, n) + w_g * P
            out[:, 1] = bincount(ek, b, n) - bincount(ei, np.conj(t) * a + np.conj(rho) * b, n)
            return out

        def chain(nf: int) -> Chain:
            j = np.arange(nf, n)
            e = chain_edge[nf:n]
            forward = ek[e] == j  # stored j-1 -> j; else j -> j-1 (see `_Chain`)
            te, re_ = t[e], rho[e]
            W_inv = np.zeros((len(e), 2, 2), dtype=complex)
            # forward: W = diag(w_t, w_θ); backward: W = Dᴴ diag(w_t, w_θ) D with
            # D = -[[1, t], [0, ρ]], whose inverse is [[|t|² w_t + w_θ, -w_t t], [.., w_t]]
            # over w_t w_θ
            wt, wth = w_t[e], w_th[e]
            W_inv[:, 0, 0] = np.where(forward, 1.0 / wt, (np.abs(te) ** 2 * wt + wth) / (wt * wth))
            W_inv[:, 1, 1] = np.where(forward, 1.0 / wth, 1.0 / wth)
            W_inv[:, 0, 1] = np.where(forward, 0.0, -te / wth)
            W_inv[:, 1, 0] = np.conj(W_inv[:, 0, 1])
            c = np.where(forward, te, -te / re_)
            d = np.where(forward, re_, 1.0 / re_)
            return Chain(W_inv, c, d)

        def matrix():
            # Rows a (position) and b (heading vector) of every constraint, and the fixes.
            m = len(ei)
            zero = np.zeros(m, dtype=np.intp)
            columns = np.concatenate([
                np.column_stack([2 * ek, 2 * ei, 2 * ei + 1]),
                np.column_stack([2 * ek + 1, 2 * ei + 1, zero - 1]),
            ])  # fmt: skip
            values = np.concatenate([
                np.column_stack([np.ones(m), -np.ones(m), -t]),
                np.column_stack([np.ones(m), -rho, np.zeros(m)]),
            ])  # fmt: skip
            rows, cols, vals = normal_triplets(
                columns, values.astype(complex), np.concatenate([w_t, w_th])
            )
            fixed = np.arange(n)
            return (np.concatenate([rows, 2 * fixed]), np.concatenate([cols, 2 * fixed]),
                    np.concatenate([vals, w_g.astype(complex)]))  # fmt: skip

        b = np.zeros((n, 2), dtype=complex)
        b[:, 0] = g
        return self._chordal.solve(apply, matrix, chain, b, pr0, self.stats)

    # --- stage 2: positions given the headings ----------------------------------------------

    def _solve_positions(self, n, ei, ek, t, mu, kappa, theta, w_g, g, p0, chain_edge) -> NDArray:
        rotation = np.exp(1j * theta)
        d = rotation[ei] * t
        z = (rotation * rotation)[ei] * kappa  # W_e = μ I + [[Re z, Im z], [Im z, -Re z]]

        def weighted(v: NDArray) -> NDArray:
            return mu * v + z * np.conj(v)

        def apply(x: NDArray) -> NDArray:
            p = x[:, 0]
            f = weighted(p[ek] - p[ei])
            return (bincount(ek, f, n) - bincount(ei, f, n) + w_g * p)[:, None]

        def chain(nf: int) -> Chain:
            e = chain_edge[nf:n]  # either direction: the same weight on p_j - p_{j-1}
            return Chain(inverse_weight_blocks(mu[e], z[e]))

        def matrix():
            m = len(ei)
            W = np.empty((m, 2, 2))
            W[:, 0, 0], W[:, 1, 1] = mu + z.real, mu - z.real
            W[:, 0, 1] = W[:, 1, 0] = z.imag
            r_, c_ = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
            rows, cols, vals = [], [], []
            for a_end, b_end, sign in ((ei, ei, 1.0), (ek, ek, 1.0), (ek, ei, -1.0)):
                rows.append((2 * a_end[:, None] + r_.ravel()).ravel())
                cols.append((2 * b_end[:, None] + c_.ravel()).ravel())
                vals.append(sign * W.reshape(m, 4).ravel())
            rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
            # the (k, i) block and its transpose (i, k): whichever lies below the diagonal
            rows, cols = np.maximum(rows, cols), np.minimum(rows, cols)
            # the diagonal blocks (i, i), (k, k) give both off-diagonal entries: keep one
            keep = np.ones(len(rows), dtype=bool)
            keep[: 2 * 4 * m] = np.tile([True, False, True, True], 2 * m)
            dofs = np.arange(2 * n)
            return (np.concatenate([rows[keep], dofs]), np.concatenate([cols[keep], dofs]),
                    np.concatenate([vals[keep], np.repeat(w_g, 2)]))  # fmt: skip

        b = (bincount(ek, weighted(d), n) - bincount(ei, weighted(d), n) + g)[:, None]
        start = p0 if self._p is None else np.concatenate([self._p, p0[len(self._p) :]])
        return self._positions.solve(apply, matrix, chain, b, start[:, None], self.stats)[:, 0]
