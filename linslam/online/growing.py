"""A weighted block graph Laplacian that grows, solved without refactorising per addition.

`GrowingLaplacian` holds `A = Σ_e B_eᵀ W_e B_e` (`B_e x = x_k - x_i`, `d x d` weights,
node 0 anchored at 0) as `M + U C Uᵀ`:

- `M`: a sparse Cholesky factor (CHOLMOD, simplicial) of the system at the last rebuild,
  plus the nodes added since as a pendant chain (each attached by one edge to the previous
  node). A pendant chain's Schur complement onto the factor is zero, so the chain is
  eliminated exactly in O(length), and a node attached by its chain edge alone leaves
  every earlier solution exact;
- `U C Uᵀ`: low-rank terms, by the Woodbury identity, with `Z = M⁻¹U` kept and extended
  row by row as the chain grows: the other edges added since the rebuild, and corrections
  `ΔW` to the weight of an edge inside `M` (symmetric, possibly indefinite, hence an
  `L D Lᵀ` of the small Woodbury matrix `S = C⁻¹ + UᵀZ`);
- after `max_extra` low-rank terms the owner rebuilds (amortised).

Every solve works column-major and in place: CHOLMOD solves the right-hand sides in their
own buffer and the new low-rank columns inside `Z`'s storage (a cvxopt matrix), and the
Woodbury product `y - Z s` is cvxopt's single-threaded BLAS on that storage.

Used by `linslam.online` for its heading (d = 1) and position (d = 2) stages.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linslam.errors import SolverError
from linslam.rows import Rows
from linslam.sparse import SparseCholesky

#: Signs of a constraint's four Laplacian blocks, in `_triplets`' order (ii, kk, ki, ik).
_BLOCK_SIGNS = np.array([1.0, 1.0, -1.0, -1.0])


class GrowingLaplacian:
    """Solves `A x = b` for a weighted block graph Laplacian that grows, node 0 anchored at 0.

    `A = Σ_e B_eᵀ W_e B_e` with `B_e x = x_k - x_i`, `d x d` weights (d = 1 or 2), right-hand
    sides of `c` columns, arrays shaped `(n, d, c)`. `A` is held as `M + U C Uᵀ`: `M` is the
    factor of the system at the last rebuild plus a pendant chain of the keyframes added
    since (eliminated exactly), `U C Uᵀ` low-rank terms (Woodbury): the other constraints
    added since, and *corrections* `ΔW` to the weight of a constraint inside `M` (symmetric,
    possibly indefinite, so the small Woodbury matrix is factored as `L D Lᵀ`).
    """

    def __init__(self, d: int, what: str, max_extra: int):
        self.d = d
        self.what = what
        self.max_extra = max_extra
        self.factor: SparseCholesky | None = None
        self.n0 = 1  # nodes covered by the factor (node 0 is the anchor)
        self.chain_winv = Rows((d, d))  # per node: inverse weight of its edge to node - 1
        self.extra_i: list[int] = []
        self.extra_k: list[int] = []
        self.extra_edge: list[int] = []  # constraint index of each low-rank term
        self.extra_winv = Rows((d, d))  # C⁻¹ blocks
        self.extra_correction: list[bool] = []  # a correction to a weight inside M
        self.pending = 0  # terms whose Z columns are not computed yet
        # Z = M⁻¹U, rows extended as the chain grows, in a column-major cvxopt matrix (for its
        # BLAS) of leading dimension `_z_ld`; `ZT` a numpy view of it, one row per column of
        # Z. UtZ: Uᵀ Z of the computed columns.
        self._Z = None
        self.ZT = np.zeros((0, 0))
        self._z_capacity = (0, 0)
        self.UtZ = np.zeros((d * max_extra + 8 * d, d * max_extra + 8 * d))
        self.z_rows = 0
        self.z_cols = 0
        self._ei_all = self._ek_all = np.zeros(0, dtype=np.intp)
        self.S_factor = None  # L D Lᵀ of S = C⁻¹ + UᵀZ; None: to be factored
        self._s_terms = 0  # the terms S_factor is of
        # The factor's triplets (lower triangle, node 0 removed), constraint by constraint:
        # row, column, the entry of the constraint's flattened weight and its sign.
        self._tri_rows = self._tri_cols = self._tri_source = np.zeros(0, dtype=np.intp)
        self._tri_sign = np.zeros(0)
        self._tri_end = np.zeros(0, dtype=np.intp)  # per constraint: triplets up to its own

    @property
    def num_extra(self) -> int:
        return len(self.extra_i)

    def add_node(self, winv: NDArray) -> None:
        self.chain_winv.append(winv)

    def add_extra(
        self, i: int, k: int, winv: NDArray, edge: int = -1, correction: bool = False
    ) -> int:
        """A low-rank term on `x_k - x_i` with `C⁻¹ = winv`; returns its index."""
        self.extra_edge.append(edge)
        self.extra_i.append(i)
        self.extra_k.append(k)
        self.extra_winv.append(np.reshape(winv, (self.d, self.d)))
        self.extra_correction.append(correction)
        self.pending += 1
        return self.num_extra - 1

    def set_winv(self, term: int, winv: NDArray) -> None:
        """A new `C⁻¹` for an existing term: only the small Woodbury matrix changes."""
        self.extra_winv.data[term] = np.reshape(winv, (self.d, self.d))
        self.S_factor = None

    def needs_rebuild(self) -> bool:
        return self.num_extra > self.max_extra

    def rebuild(self, n: int, i: NDArray, k: NDArray, W: NDArray, chain_winv: NDArray) -> None:
        """Factor the whole system (all `n` nodes, every constraint `(i, k, W)`) afresh."""
        d = self.d
        rows = self.chain_winv
        if len(rows.data) < n:
            rows.data = np.zeros((2 * n, d, d))
        rows.data[:n] = chain_winv
        rows.n = n
        self.extra_i, self.extra_k, self.extra_winv.n = [], [], 0
        self.extra_edge, self.extra_correction = [], []
        self.pending = 0
        self.z_rows = 0
        self.z_cols = 0
        self.S_factor = None
        self.n0 = n
        if n <= 1:
            self.factor = None
            return
        rows, cols = self._triplets(i, k)
        self._factor_edges = len(W)
        self.factor = SparseCholesky(
            rows, cols, self._values(W), d * (n - 1), self.what, simplicial=True
        )

    def _triplets(self, i: NDArray, k: NDArray) -> tuple[NDArray, NDArray]:
        """Rows and columns of the factor's triplets for the constraints `(i, k)`: the
        entries of each block `[W -W; -W W]` over nodes 1..n-1 (node 0 removed) that lie in
        the lower triangle.

        Constraints only ever append, so the triplets of earlier ones are kept between
        rebuilds, with where each value comes from (`_values`).
        """
        m, d, done = len(i), self.d, len(self._tri_end)
        if done < m:
            a, b = np.meshgrid(np.arange(d), np.arange(d), indexing="ij")
            ends = ((i[done:], i[done:]), (k[done:], k[done:]), (k[done:], i[done:]),
                    (i[done:], k[done:]))  # fmt: skip
            rows = np.concatenate([d * (r[:, None] - 1) + a.ravel() for r, _ in ends], axis=1)
            cols = np.concatenate([d * (c[:, None] - 1) + b.ravel() for _, c in ends], axis=1)
            keep = (rows >= cols) & (cols >= 0)
            entry = np.arange(done, m)[:, None] * d * d + np.tile(np.arange(d * d), 4)
            sign = np.broadcast_to(np.repeat(_BLOCK_SIGNS, d * d), rows.shape)
            total = self._tri_end[-1] if done else 0
            self._tri_rows = np.concatenate([self._tri_rows, rows[keep]])
            self._tri_cols = np.concatenate([self._tri_cols, cols[keep]])
            self._tri_source = np.concatenate([self._tri_source, entry[keep]])
            self._tri_sign = np.concatenate([self._tri_sign, sign[keep]])
            self._tri_end = np.concatenate([self._tri_end, total + np.cumsum(keep.sum(axis=1))])
        count = self._tri_end[m - 1] if m else 0
        return self._tri_rows[:count], self._tri_cols[:count]

    def _values(self, W: NDArray) -> NDArray:
        """The values of `_triplets` for the constraints' `(m, d, d)` weights `W`."""
        count = self._tri_end[len(W) - 1] if len(W) else 0
        return W.reshape(-1)[self._tri_source[:count]] * self._tri_sign[:count]

    def reweight(self, W: NDArray, chain_winv: NDArray, W_inv: NDArray) -> None:
        """New weights for the same constraints: numeric refactorisation on the symbolic
        analysis of the last rebuild, corrections dropped (the new weights include them),
        low-rank columns recomputed at the next solve.

        Args:
            W: `(M, d, d)` weights of every constraint so far, arrival order (the factor holds
                the first ones, as at the rebuild).
            chain_winv: `(n, d, d)` inverse weights of every keyframe's odometry constraint.
            W_inv: `(M, d, d)` inverse weights of every constraint.
        """
        n = self.chain_winv.n
        self.chain_winv.data[:n] = chain_winv[:n]
        keep = [t for t, fix in enumerate(self.extra_correction) if not fix]
        self.extra_i = [self.extra_i[t] for t in keep]
        self.extra_k = [self.extra_k[t] for t in keep]
        self.extra_edge = [self.extra_edge[t] for t in keep]
        self.extra_correction = [False] * len(keep)
        self.extra_winv.n = 0
        for winv in W_inv[np.asarray(self.extra_edge, dtype=np.intp)]:
            self.extra_winv.append(winv)
        self.pending = self.num_extra
        self.z_cols = 0
        self.S_factor = None
        if self.factor is not None:
            m = self._factor_edges
            self.factor.update_values(self._values(W[:m]))

    def _solve_m(self, buffer, ld: int, col0: int, q: int, n: int, runs) -> NDArray:
        """`M⁻¹ R` in place, `R` the `q` columns from `col0` of the column-major cvxopt matrix
        `buffer` (leading dimension `ld`), each holding `n` nodes of `d` rows; returns the
        `(q, n, d)` numpy view of the answer. Node 0, the anchor, is ignored.

        Working in place in one column-major buffer (CHOLMOD's and the BLAS's layout) saves
        every copy and transpose on the way. `runs`: `(first, count)` of the columns that do
        not vanish on the factor's nodes (the others, constraints within the pendant chain,
        have a right-hand side that sums to zero there: no factor solve).
        """
        d, n0, m = self.d, self.n0, n - self.n0
        R = np.asarray(buffer).T[col0 : col0 + q, : n * d].reshape(q, n, d)
        R[:, 0] = 0.0
        if m:
            # Pendant chain: node j carries the sum of the right-hand sides at and after it.
            tail = np.cumsum(R[:, n0:][:, ::-1], axis=1)[:, ::-1]
            if n0 > 1:
                R[:, n0 - 1] += tail[:, 0]
        if n0 > 1:
            for first, count in runs:
                self.factor.solve_in_place(buffer, count, ld, (col0 + first) * ld + d)
        if m:
            winv = self.chain_winv.data[n0:n]
            steps = (winv @ tail[..., None])[..., 0] if d > 1 else winv[:, :, 0] * tail
            R[:, n0:] = R[:, n0 - 1 : n0] + np.cumsum(steps, axis=1)
        return R

    def _reserve(self, rows: int, cols: int) -> None:
        """Room in `Z` for `rows` nodes and `cols` columns (amortised doubling)."""
        cap_rows, cap_cols = self._z_capacity
        if rows <= cap_rows and cols <= cap_cols:
            return
        from cvxopt import matrix

        cap_rows = max(rows, 2 * cap_rows) if rows > cap_rows else cap_rows
        cap_cols = max(cols, 2 * cap_cols) if cols > cap_cols else cap_cols
        cap_cols = max(cap_cols, len(self.UtZ))
        Z = matrix(0.0, (self.d * cap_rows, cap_cols))
        ZT = np.asarray(Z).T  # a view: (columns, d * rows), each column contiguous
        ZT[: self.z_cols, : self.d * self.z_rows] = self.ZT[: self.z_cols, : self.d * self.z_rows]
        self._Z, self.ZT, self._z_capacity = Z, ZT, (cap_rows, cap_cols)
        if cap_cols > len(self.UtZ):
            UtZ = np.zeros((cap_cols, cap_cols))
            UtZ[: self.z_cols, : self.z_cols] = self.UtZ[: self.z_cols, : self.z_cols]
            self.UtZ = UtZ

    @property
    def _z_ld(self) -> int:
        """Leading dimension of `Z`'s storage: `d` rows per node of its capacity."""
        return self.d * self._z_capacity[0]

    def _z(self, cols: int, rows: int) -> NDArray:
        """The `(cols, rows, d)` block of `Z`'s columns (a view)."""
        return self.ZT[:cols, : self.d * rows].reshape(cols, rows, self.d)

    def solve(self, b: NDArray, fold: bool = True) -> NDArray:
        """`A⁻¹ b` for `(n, d, c)` right-hand sides, the anchor row of the answer zero.

        The pending terms' columns of `Z = M⁻¹U` and the right-hand sides are solved by one
        call, side by side in `Z`'s storage (the right-hand sides in scratch columns after
        the terms'), then the Woodbury correction is subtracted there in place.

        `fold=False`: the pending terms are left out (no column computed for them): the
        inverse of the system without them, `A₀⁻¹ b` with `A₀ ⪯ A`, a preconditioner of `A`
        whose `rᵀ A₀⁻¹ r` bounds `rᵀ A⁻¹ r` from above (`linslam.online.linear`).
        """
        n, d, c = b.shape
        terms = self.num_extra if fold else self.z_cols // d  # the terms in the answer
        cols = d * terms
        self._reserve(n, cols + c)
        if self.z_rows < n and self.z_cols:
            # New chain nodes: the old columns have zero right-hand side there, so the pendant
            # elimination gives them their parent's value.
            Z = self._z(self.z_cols, n)
            Z[:, self.z_rows :] = Z[:, self.z_rows - 1 : self.z_rows]
        self.z_rows = n
        old = self.z_cols
        Z = self._z(cols + c, n)
        runs = self._pending_columns(Z[old:cols]) if fold and self.pending else []
        Z[cols:] = b.transpose(2, 0, 1)
        if runs and runs[-1][0] + runs[-1][1] == cols - old:
            runs[-1][1] += c
        else:
            runs.append([cols - old, c])
        self._solve_m(self._Z, self._z_ld, old, cols + c - old, n, runs)
        if fold and self.pending:
            self._add_utz(Z[old:cols], old, cols)
        x = Z[cols:]
        if terms == 0:
            return self._checked(x).transpose(1, 2, 0)
        if self.S_factor is None or self._s_terms != terms:
            # S = C⁻¹ + Uᵀ Z, small and dense; its factor serves every solve until it changes.
            S = self.UtZ[:cols, :cols].copy()
            blocks = np.einsum("iaib->iab", S.reshape(terms, d, terms, d))  # writable view of
            blocks += self.extra_winv.view[:terms]  # S's d x d diagonal blocks
            self.S_factor, self._s_terms = _ldl(S, self.what), terms
        ei, ek = self._ei_all[:terms], self._ek_all[:terms]
        t = (x[:, ek] - x[:, ei]).reshape(c, -1)
        self._subtract_z(_ldl_solve(self.S_factor, t.T), n, c)
        return self._checked(x).transpose(1, 2, 0)

    def _checked(self, x: NDArray) -> NDArray:
        """A copy of the answer `x` (a view of scratch columns), checked finite (non-finite
        low-rank columns reach it too)."""
        if not np.isfinite(x.sum()):
            raise SolverError(
                f"the {self.what} system gave a non-finite solution; the graph is degenerate"
            )
        return x.copy()

    def _pending_columns(self, new: NDArray) -> list[list[int]]:
        """The right-hand sides `U` (+I at `k`, -I at `i`) of the pending terms, written into
        their `(d r, n, d)` columns `new` of `Z`; returns the runs `[first, count]` of those
        columns that touch the factor's nodes (the others need no factor solve)."""
        d = self.d
        first = self.num_extra - self.pending
        self._ei_all = np.asarray(self.extra_i, dtype=np.intp)
        self._ek_all = np.asarray(self.extra_k, dtype=np.intp)
        new[...] = 0.0
        # Usually one or two terms: plain loops beat index arithmetic here.
        runs: list[list[int]] = []
        pending = zip(self.extra_i[first:], self.extra_k[first:], strict=True)
        for j, (i, k) in enumerate(pending):
            for a in range(d):
                new[d * j + a, k, a] = 1.0
                new[d * j + a, i, a] = -1.0
            if min(i, k) < self.n0:
                if runs and runs[-1][0] + runs[-1][1] == d * j:
                    runs[-1][1] += d
                else:
                    runs.append([d * j, d])
        return runs

    def _add_utz(self, new: NDArray, old: int, cols: int) -> None:
        """Rows and columns of `UᵀZ` for the just solved columns `old..cols` of `Z`."""
        ei, ek = self._ei_all, self._ek_all
        X = (new[:, ek] - new[:, ei]).reshape(cols - old, cols)  # Uᵀ Z, new columns only
        self.UtZ[:cols, old:cols] = X.T
        self.UtZ[old:cols, :old] = X[:, :old]
        self.UtZ[old:cols, old:cols] = 0.5 * (X[:, old:] + X[:, old:].T)  # symmetric
        self.z_cols = cols
        self.pending = 0
        self.S_factor = None

    def _subtract_z(self, s, n: int, c: int) -> None:
        """`y -= Z s` in place, `y` the `c` scratch columns after `Z`'s and `s` the
        `(cols, c)` cvxopt matrix, by cvxopt's BLAS, which is single-threaded: on a shared
        2-core machine multithreaded OpenBLAS made this product 15x slower (15.7 ms against
        1.05 ms for 98 columns of 9082 rows), and numpy's einsum takes 1.6x as long (357 µs
        against 224 µs, 96 columns of 7000 rows). `y` and `Z`'s columns share one matrix
        but not one element."""
        from cvxopt import blas

        m, ld, cols, Z = self.d * n, self._z_ld, self.z_cols, self._Z
        if c == 1:
            blas.gemv(Z, s, Z, m=m, n=cols, ldA=ld, alpha=-1.0, beta=1.0, offsety=cols * ld)
        else:
            blas.gemm(
                Z, s, Z, m=m, n=c, k=cols, ldA=ld, ldC=ld, alpha=-1.0, beta=1.0,
                offsetC=cols * ld,
            )  # fmt: skip


def _ldl(S: NDArray, what: str):
    """`L D Lᵀ` (Bunch-Kaufman) of the symmetric, possibly indefinite Woodbury matrix."""
    from cvxopt import lapack, matrix

    if not np.isfinite(S).all():
        raise SolverError(f"the {what} system gave a non-finite solution; the graph is degenerate")
    F = matrix(S.T)  # S is symmetric: its transpose is the column-major copy, made faster
    pivots = matrix(0, (len(S), 1))
    try:
        lapack.sytrf(F, pivots)
    except ArithmeticError:
        raise SolverError(
            f"the {what} system became singular after its low-rank update; is the graph "
            "localizable?"
        ) from None
    return F, pivots


def _ldl_solve(factor, t: NDArray):
    from cvxopt import lapack, matrix

    F, pivots = factor
    b = matrix(np.asfortranarray(t))
    lapack.sytrs(F, pivots, b)
    return b  # a cvxopt matrix, as `GrowingLaplacian._subtract_z` takes it
