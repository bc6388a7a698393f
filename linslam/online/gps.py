"""The online back-end's estimate with GPS (§4.2), incremental: warm-started PCG.

With GPS the batch's linear stages are (`linslam.solver.refine_linear`, DESIGN.md):

1. the chordal stage: positions `p` and heading vectors `r = e^{iθ}` (relaxed to any complex
   number) by one linear least squares over `p_k - p_i = t_ik r_i` (weight `w_t`),
   `r_k = e^{iθ_ik} r_i` (`w_θ`) and the fixes `p_j = enu_j` (`1/σ_j²`); `θ = arg r`;
2. the positions given `θ`, with the anisotropic information `R Λ Rᵀ` and the fixes as
   priors;
3. the gate: a fix whose χ² against the answer exceeds `gate_chi2` is left out and the two
   stages repeat (at most `gate_rounds` rounds).

Online, each stage is one sparse SPD system that only grows. It is solved by conjugate
gradients warm-started at the last solution (a new keyframe starts from its predecessor
composed with its odometry, which already satisfies its own constraint), preconditioned
by the Cholesky factor of the system at its last refactorisation, block-diagonal (Jacobi)
on the keyframes added since. When PCG needs more than `max_iterations`, the stage
refactorises (amortised), so no keyframe rebuilds the system by itself. PCG runs to
round-off, so the estimate is the batch GPS solve's (tests: 1e-9).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.gps import GpsMeasurements, GpsOptions, gate_fixes
from linslam.sparse import SparseCholesky

logger = logging.getLogger(__name__)

#: Relative preconditioned residual at which PCG stops (round-off).
PCG_TOLERANCE = 1e-13
#: PCG iterations beyond which a stage refactorises before its next solve.
MAX_ITERATIONS = 25
#: PCG iterations after which a solve gives up on the stale factor, refactorises and resumes
#: (the fresh factor is of the very system, so PCG then ends in an iteration or two).
STALL_ITERATIONS = 200


@dataclass
class GpsStats:
    """Work done by the incremental GPS stages."""

    solves: int = 0
    pcg_iterations: int = 0
    refactorisations: int = 0


class _Stage:
    """One growing SPD system `H x = b` solved by warm-started, preconditioned CG.

    Unknowns are complex, `q` per keyframe; `apply(x)` gives `H x` (`(n, q)` complex),
    `blocks()` the `(n, q, q)` diagonal blocks of `H`, `matrix()` `H` itself (sparse, real
    or complex Hermitian over the `q n` unknowns, keyframe-major). `real_linear`: `H` is
    real-linear in the real and imaginary parts rather than complex-linear (positions with
    anisotropic information); then the system is the real one over `(Re, Im)` pairs.
    """

    def __init__(self, what: str, real_linear: bool) -> None:
        self.what = what
        self.real_linear = real_linear
        self.factor: SparseCholesky | None = None
        self.n_factor = 0
        self.refactor_next = True

    def _to_real(self, x: NDArray) -> NDArray:
        return np.stack([x.real, x.imag], axis=-1).reshape(len(x), -1)

    def _from_real(self, v: NDArray) -> NDArray:
        v = v.reshape(len(v), -1, 2)
        return v[..., 0] + 1j * v[..., 1]

    def solve(self, apply, blocks, matrix, b: NDArray, x0: NDArray, stats: GpsStats) -> NDArray:
        x = x0.copy()
        for _ in range(2):  # a stale factor that stalls PCG is replaced, and PCG resumes
            if self.refactor_next or self.factor is None:
                stats.refactorisations += 1
                self.factor = SparseCholesky.from_matrix(matrix(), self.what)
                self.n_factor = len(b)
                self.refactor_next = False
            x, converged, iterations = self._pcg(apply, blocks, b, x)
            stats.pcg_iterations += iterations
            self.refactor_next = iterations > MAX_ITERATIONS or not converged
            if converged:
                break
        else:
            logger.warning("the %s system did not converge to round-off; the estimate is "
                           "approximate (is the graph nearly degenerate?)", self.what)  # fmt: skip
        stats.solves += 1
        return x

    def _pcg(self, apply, blocks, b: NDArray, x: NDArray) -> tuple[NDArray, bool, int]:
        nf = self.n_factor
        D = blocks()[nf:]
        D_inv = np.linalg.inv(D) if len(D) else D

        def precondition(r: NDArray) -> NDArray:
            z = np.empty_like(r)
            if self.real_linear:
                old = self.factor.solve(self._to_real(r[:nf]).ravel())
                z[:nf] = self._from_real(old.reshape(nf, -1))
                if len(D):
                    new = np.einsum("nab,nb->na", D_inv, self._to_real(r[nf:]))
                    z[nf:] = self._from_real(new)
            else:
                z[:nf] = self.factor.solve(r[:nf].ravel()).reshape(nf, -1)
                if len(D):
                    z[nf:] = np.einsum("nab,nb->na", D_inv, r[nf:])
            return z

        def dot(a: NDArray, c: NDArray) -> float:
            return float(np.vdot(a, c).real)

        r = b - apply(x)
        z = precondition(r)
        rz = dot(r, z)
        scale = max(dot(b, precondition(b)), 1e-300)
        p = z
        iterations = 0
        while rz > PCG_TOLERANCE**2 * scale:
            if iterations == STALL_ITERATIONS:
                return x, False, iterations
            Ap = apply(p)
            alpha = rz / dot(p, Ap)
            x = x + alpha * p
            r = r - alpha * Ap
            z = precondition(r)
            rz_new = dot(r, z)
            p = z + (rz_new / rz) * p
            rz = rz_new
            iterations += 1
        return x, True, iterations


class OnlineGps:
    """The two GPS stages and the gate over the online back-end's buffers.

    Args:
        options: the gate's settings (`linslam.gps.GpsOptions`).
    """

    def __init__(self, options: GpsOptions | None = None) -> None:
        self.options = options or GpsOptions()
        self.stats = GpsStats()
        self._chordal = _Stage("online chordal (GPS)", real_linear=False)
        self._positions = _Stage("online position (GPS)", real_linear=True)
        self._pr: NDArray | None = None  # (n, 2) complex: p, r of the last chordal solve
        self._p: NDArray | None = None  # (n,) complex: positions of the last solve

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
    ) -> tuple[NDArray, NDArray]:
        """`(N, 3)` poses in ENU and `(M,)` the fixes the gate left out.

        Args:
            ei, ek, T: the constraints (arrival order).
            w_t, w_th: their chordal weights, `2 / (Σxx + Σyy)` and `1 / Σθθ` (the batch's).
            mu, kappa: their translation information as `(μ, κ)` (`linslam.online`).
            chain_edge: `(N,)` each keyframe's odometry constraint (-1 at keyframe 0).
            gps: the fixes so far, fused per keyframe.
        """
        n = len(chain_edge)
        t = T[:, 0] + 1j * T[:, 1]
        rho = np.exp(1j * T[:, 2])
        pr0 = self._extend_chordal(n, ei, ek, t, rho, chain_edge)

        def both_stages(used: GpsMeasurements) -> NDArray:
            nonlocal pr0
            w_g = np.zeros(n)
            np.add.at(w_g, used.keyframe, used.sigma_m**-2)
            g = np.zeros(n, dtype=complex)
            enu = used.enu_m[:, 0] + 1j * used.enu_m[:, 1]
            np.add.at(g, used.keyframe, used.sigma_m**-2 * enu)
            pr = self._solve_chordal(n, ei, ek, t, rho, w_t, w_th, w_g, g, pr0)
            theta = np.angle(pr[:, 1])
            p = self._solve_positions(n, ei, ek, t, mu, kappa, theta, w_g, g, pr[:, 0])
            pr0 = self._pr = pr  # the next round and the next call start here
            self._p = p
            return np.column_stack([p.real, p.imag, theta])

        options = self.options
        return gate_fixes(gps, options.gate_chi2, options.gate_rounds, both_stages)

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

    def _solve_chordal(self, n, ei, ek, t, rho, w_t, w_th, w_g, g, pr0) -> NDArray:
        def apply(x: NDArray) -> NDArray:
            P, R = x[:, 0], x[:, 1]
            a = w_t * (P[ek] - P[ei] - t * R[ei])
            b = w_th * (R[ek] - rho * R[ei])
            out = np.zeros((n, 2), dtype=complex)
            out[:, 0] = _bincount(ek, a, n) - _bincount(ei, a, n) + w_g * P
            out[:, 1] = _bincount(ek, b, n) - _bincount(ei, np.conj(t) * a + np.conj(rho) * b, n)
            return out

        def blocks() -> NDArray:
            D = np.zeros((n, 2, 2), dtype=complex)
            D[:, 0, 0] = _bincount(ek, w_t, n) + _bincount(ei, w_t, n) + w_g
            D[:, 1, 1] = _bincount(ek, w_th, n) + _bincount(ei, w_t * np.abs(t) ** 2 + w_th, n)
            cross = _bincount(ei, w_t * t, n)  # H[p_i, r_i] = w_t t
            D[:, 0, 1] = cross
            D[:, 1, 0] = np.conj(cross)
            return D

        def matrix() -> sp.csc_matrix:
            # Rows a (position) and b (heading vector) of every constraint, and the fixes.
            m = len(ei)
            rows = np.concatenate(
                [np.arange(m)] * 3 + [m + np.arange(m)] * 2 + [2 * m + np.arange(n)]
            )
            cols = np.concatenate(
                [2 * ek, 2 * ei, 2 * ei + 1, 2 * ek + 1, 2 * ei + 1, 2 * np.arange(n)]
            )
            vals = np.concatenate([np.ones(m), -np.ones(m), -t, np.ones(m), -rho, np.ones(n)])
            weights = np.concatenate([w_t, w_th, w_g])
            J = sp.csr_matrix((vals, (rows, cols)), shape=(2 * m + n, 2 * n))
            return (J.conj().T.multiply(weights[None, :]) @ J).tocsc()

        b = np.zeros((n, 2), dtype=complex)
        b[:, 0] = g
        return self._chordal.solve(apply, blocks, matrix, b, pr0, self.stats)

    # --- stage 2: positions given the headings ----------------------------------------------

    def _solve_positions(self, n, ei, ek, t, mu, kappa, theta, w_g, g, p0) -> NDArray:
        rotation = np.exp(1j * theta)
        d = rotation[ei] * t
        z = (rotation * rotation)[ei] * kappa  # W_e = μ I + [[Re z, Im z], [Im z, -Re z]]

        def weighted(v: NDArray) -> NDArray:
            return mu * v + z * np.conj(v)

        def apply(x: NDArray) -> NDArray:
            p = x[:, 0]
            f = weighted(p[ek] - p[ei])
            return (_bincount(ek, f, n) - _bincount(ei, f, n) + w_g * p)[:, None]

        def blocks() -> NDArray:
            # 2x2 real blocks over (Re, Im): Σ W_e at both ends + w_g I.
            a = mu + z.real
            c = mu - z.real
            off = z.imag
            D = np.zeros((n, 2, 2))
            for end in (ei, ek):
                D[:, 0, 0] += np.bincount(end, a, n)
                D[:, 1, 1] += np.bincount(end, c, n)
                D[:, 0, 1] += np.bincount(end, off, n)
            D[:, 1, 0] = D[:, 0, 1]
            D[:, 0, 0] += w_g
            D[:, 1, 1] += w_g
            return D

        def matrix() -> sp.csc_matrix:
            m = len(ei)
            W = np.empty((m, 2, 2))
            W[:, 0, 0], W[:, 1, 1] = mu + z.real, mu - z.real
            W[:, 0, 1] = W[:, 1, 0] = z.imag
            r_, c_ = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
            rows, cols, vals = [], [], []
            for a_end, b_end, sign in (
                (ei, ei, 1.0),
                (ek, ek, 1.0),
                (ei, ek, -1.0),
                (ek, ei, -1.0),
            ):
                rows.append((2 * a_end[:, None] + r_.ravel()).ravel())
                cols.append((2 * b_end[:, None] + c_.ravel()).ravel())
                vals.append(sign * W.reshape(m, 4).ravel())
            dofs = np.arange(2 * n)
            rows.append(dofs)
            cols.append(dofs)
            vals.append(np.repeat(w_g, 2))
            return sp.csc_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                shape=(2 * n, 2 * n),
            )

        b = (_bincount(ek, weighted(d), n) - _bincount(ei, weighted(d), n) + g)[:, None]
        start = p0 if self._p is None else np.concatenate([self._p, p0[len(self._p) :]])
        return self._positions.solve(apply, blocks, matrix, b, start[:, None], self.stats)[:, 0]


def _bincount(index: NDArray, weights: NDArray, n: int) -> NDArray:
    """`np.bincount` for real or complex weights."""
    if np.iscomplexobj(weights):
        return np.bincount(index, weights.real, n) + 1j * np.bincount(index, weights.imag, n)
    return np.bincount(index, weights, n)
