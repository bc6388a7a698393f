"""A growing SPD system solved by CG, preconditioned by a kept factor and a pendant chain.

The online systems that are not plain Laplacians (the GPS stages, `linslam.online.gps`; the
seed's similarity system, `linslam.online.seed`) share one structure: `q` complex unknowns
per keyframe (or per coincident set), and every new node `j` arrives attached to `j - 1` by
one row block `W_j (x_j - A_j x_{j-1})` that it alone can satisfy. Such a *pendant* chain
leaves every earlier solution exact, and is eliminated exactly in O(length).

`GrowingSystem.solve` runs conjugate gradients on the whole current system, warm-started
(the last solution, extended along the chain), preconditioned by `M⁻¹`: `M` is the system
at the last refactorisation plus the nodes added since as a pendant chain. PCG then
iterates only on what `M` lacks: rows added since among older nodes (fixes, closures) and
weights that moved. When it needs more than `max_iterations`, the next solve refactorises
(amortised), so no node rebuilds the system by itself; PCG runs to round-off.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.online.pcg import preconditioned_cg
from linslam.sparse import SparseCholesky

logger = logging.getLogger(__name__)

#: Relative preconditioned residual at which PCG stops (round-off).
PCG_TOLERANCE = 1e-13
#: PCG iterations beyond which a system refactorises before its next solve.
MAX_ITERATIONS = 12
#: PCG iterations after which a solve gives up on the stale factor, refactorises and resumes
#: (the fresh factor is of the very system, so PCG then ends in an iteration or two).
STALL_ITERATIONS = 200


@dataclass
class SolveStats:
    """Work done by a growing system (or several sharing the counters)."""

    solves: int = 0
    pcg_iterations: int = 0
    refactorisations: int = 0


@dataclass(frozen=True)
class Chain:
    """The nodes `j = nf..n-1` added since the last refactorisation, each attached to `j - 1`
    by its row block `W_j (x_j - A_j x_{j-1})`.

    Attributes:
        W_inv: `(L, 2, 2)` inverse weights: complex Hermitian over the node's two unknowns
            (`q = 2`), or real over `(Re x, Im x)` of its one unknown (real-linear, `q = 1`).
        c, d: `(L,)` complex, `A_j = [[1, c_j], [0, d_j]]` with `|d_j| = 1` (`q = 2`); None
            for `A_j = I` (`q = 1`).
    """

    W_inv: NDArray
    c: NDArray | None = None
    d: NDArray | None = None


class GrowingSystem:
    """`H x = b` over `q` complex unknowns per node, `H` growing (module docstring).

    Args:
        what: names the system in messages.
        q: unknowns per node (1 or 2).
        real_linear: `H` is real-linear in the real and imaginary parts (`q = 1` only:
            positions with anisotropic information): the system is the real one over
            `(Re, Im)` pairs, else complex Hermitian.
        fixed: `(n0, q)` unknowns of the first `n0` nodes held at zero (anchors): `matrix()`
            leaves them out, and so does every preconditioned vector.
        max_iterations: PCG iterations beyond which the next solve refactorises (default
            `MAX_ITERATIONS`).
    """

    def __init__(
        self,
        what: str,
        q: int,
        real_linear: bool = False,
        fixed: NDArray[np.bool_] | None = None,
        max_iterations: int | None = None,
    ) -> None:
        self.what = what
        self.q = q
        self.real_linear = real_linear
        self.fixed = np.zeros((0, q), dtype=bool) if fixed is None else np.asarray(fixed, bool)
        self.max_iterations = MAX_ITERATIONS if max_iterations is None else max_iterations
        self.factor: SparseCholesky | None = None
        self.n_factor = 0
        self.refactor_next = True

    def reset(self) -> None:
        """Forget the factor: the next solve refactorises."""
        self.factor = None
        self.n_factor = 0
        self.refactor_next = True

    def free_mask(self, n: int) -> NDArray[np.bool_]:
        """`(n, q)` true for the unknowns not held at zero."""
        free = np.ones((n, self.q), dtype=bool)
        k = min(n, len(self.fixed))
        free[:k] &= ~self.fixed[:k]
        return free

    def solve(
        self,
        apply: Callable[[NDArray], NDArray],
        matrix: Callable[[], tuple[NDArray, NDArray, NDArray]],
        chain: Callable[[int], Chain],
        b: NDArray,
        x0: NDArray,
        stats: SolveStats,
    ) -> NDArray:
        """Solve `H x = b` from `x0` (`(n, q)` complex, anchors zero in both).

        Args:
            apply: `H x` for `(n, q)` complex `x` (anchored entries of the result ignored).
            matrix: `H` over the free unknowns (node-major, real over `(Re, Im)` pairs when
                `real_linear`) for a refactorisation, as lower-triangle triplets `(rows,
                cols, values)` (duplicates summed; `normal_triplets` makes them).
            chain: `chain(nf)` the `Chain` of the nodes from `nf` on.
        """
        n = len(b)
        free = self.free_mask(n)
        x = np.where(free, x0, 0.0)
        b = np.where(free, b, 0.0)

        def apply_free(v: NDArray) -> NDArray:
            return np.where(free, apply(v), 0.0)

        for _ in range(2):  # a stale factor that stalls PCG is replaced, and PCG resumes
            if self.refactor_next or self.factor is None:
                stats.refactorisations += 1
                rows, cols, values = matrix()
                size = int(free.sum()) * (2 if self.real_linear else 1)
                # Real Laplacian-like patterns solve faster simplicial (sparse.py); CHOLMOD's
                # simplicial LDLᴴ refuses these complex systems, so those stay supernodal.
                self.factor = SparseCholesky(
                    rows, cols, values, size, self.what, simplicial=self.real_linear
                )
                self.n_factor = n
                self.refactor_next = False
            links = chain(self.n_factor)

            def precondition(r: NDArray, links: Chain = links) -> NDArray:
                return np.where(free, self._precondition(r, links, free), 0.0)

            # Stop at round-off of the solution's energy, estimated at the warm start (the
            # last solution extended: of the answer's order).
            scale = max(abs(float(np.vdot(x, b).real)), 1e-300)
            x, converged, iterations = preconditioned_cg(
                apply_free, precondition, b, x, PCG_TOLERANCE, STALL_ITERATIONS, scale
            )
            stats.pcg_iterations += iterations
            self.refactor_next = iterations > self.max_iterations or not converged
            if converged:
                break
        else:
            logger.warning("the %s system did not converge to round-off; the estimate is "
                           "approximate (is the graph nearly degenerate?)", self.what)  # fmt: skip
        stats.solves += 1
        return x

    def _precondition(self, r: NDArray, chain: Chain, free: NDArray[np.bool_]) -> NDArray:
        """`M⁻¹ r`: the pendant chain's right-hand sides carried back onto its root (the last
        factored node), the factor solved, the chain's solution carried forward.

        Node `j` of the chain solves `W_j (x_j - A_j x_{j-1}) = s_j`, `s_j = r_j +
        A_{j+1}ᴴ s_{j+1}` (its subtree's sum), so the root's right-hand side gains
        `A_nfᴴ s_nf`, and `x_j = A_j x_{j-1} + W_j⁻¹ s_j`. With `A = [[1, c], [0, d]]` both
        recurrences are cumulative sums, the rotations `d` (of modulus one) taken out by
        their running products, so nothing grows along the chain.
        """
        nf, length = self.n_factor, len(r) - self.n_factor
        r = r.copy()
        if length:
            tail = r[nf:]
            s = np.cumsum(tail[::-1], axis=0)[::-1]  # first component: A's first row is (1, 0)
            if chain.c is not None:
                # s^2_j = r^2_j + conj(c_{j+1}) s^1_{j+1} + conj(d_{j+1}) s^2_{j+1}
                beta = tail[:, 1].copy()
                beta[:-1] += np.conj(chain.c[1:]) * s[1:, 0]
                Q = np.concatenate([[1.0], np.cumprod(np.conj(chain.d[1:]))])
                s[:, 1] = np.cumsum((Q * beta)[::-1])[::-1] / Q
                r[nf - 1, 0] += s[0, 0]
                r[nf - 1, 1] += np.conj(chain.c[0]) * s[0, 0] + np.conj(chain.d[0]) * s[0, 1]
            else:
                r[nf - 1] += s[0]
        z = np.zeros_like(r)
        head = free[:nf]
        if self.real_linear:
            solved = self.factor.solve(_to_real(r[:nf]).ravel())
            z[:nf] = _from_real(solved.reshape(nf, -1))
        else:
            part = np.zeros((nf, self.q), dtype=complex)
            part[head] = self.factor.solve(r[:nf][head])
            z[:nf] = part
        if length:
            if self.real_linear:
                y = _from_real(np.einsum("nab,nb->na", chain.W_inv, _to_real(s)))
                z[nf:] = z[nf - 1] + np.cumsum(y, axis=0)
            else:
                y = np.einsum("nab,nb->na", chain.W_inv, s)
                D = np.cumprod(chain.d)  # x^2_j = d_j x^2_{j-1} + y^2_j
                z[nf:, 1] = D * (z[nf - 1, 1] + np.cumsum(y[:, 1] / D))
                before = np.concatenate([[z[nf - 1, 1]], z[nf:-1, 1]])
                z[nf:, 0] = z[nf - 1, 0] + np.cumsum(chain.c * before + y[:, 0])
        return z


def normal_triplets(
    columns: NDArray[np.intp],
    values: NDArray,
    weights: NDArray[np.float64],
    keep: NDArray[np.intp] | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray]:
    """Lower-triangle triplets of `Jᴴ W J` for rows of `k` entries each: `columns` and
    `values` `(R, k)`, `weights` `(R,)` (entry `(a, b)` of a row adds `w conj(v_a) v_b` at
    `(c_a, c_b)`). `keep`: the new index of every column, -1 to leave it out (anchors)."""
    if keep is not None:
        columns = keep[columns]
    k = columns.shape[1]
    a, b = np.triu_indices(k)  # each unordered pair once, the diagonal included
    ca, cb = columns[:, a], columns[:, b]
    v = weights[:, None] * np.conj(values[:, a]) * values[:, b]
    lower = ca >= cb  # H[c_a, c_b] = w conj(v_a) v_b; its mirror is the conjugate
    rows = np.where(lower, ca, cb).ravel()
    cols = np.where(lower, cb, ca).ravel()
    v = np.where(lower, v, np.conj(v))
    # A pair on one column (a row naming an unknown twice) is w |v_a|²·... summed twice
    # over (a, b) and (b, a): once here, so add its mirror's share on the diagonal.
    same = (ca == cb) & (a != b)[None, :]
    v = np.where(same, 2.0 * v.real, v).ravel()
    ok = (rows >= 0) & (cols >= 0)
    return rows[ok], cols[ok], v[ok]


def _to_real(x: NDArray) -> NDArray:
    return np.stack([x.real, x.imag], axis=-1).reshape(len(x), -1)


def _from_real(v: NDArray) -> NDArray:
    v = v.reshape(len(v), -1, 2)
    return v[..., 0] + 1j * v[..., 1]


def bincount(index: NDArray, weights: NDArray, n: int) -> NDArray:
    """`np.bincount` for real or complex weights."""
    if np.iscomplexobj(weights):
        return np.bincount(index, weights.real, n) + 1j * np.bincount(index, weights.imag, n)
    return np.bincount(index, weights, n)
