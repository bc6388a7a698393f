"""Sparse Cholesky factorisation for every linear stage, in one place.

All normal matrices here are symmetric (or Hermitian) positive definite. CHOLMOD (through
cvxopt, whose wheels ship SuiteSparse) factors them with a supernodal Cholesky and a
fill-reducing ordering; on city10000's similarity system it is ~30x faster than SuperLU's
LU. The symbolic analysis can be kept and reused when only the values change (Gauss-Newton).
Nothing here ever densifies.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.errors import SolverError


def _cvxopt():
    import cvxopt
    import cvxopt.cholmod

    return cvxopt


def _cholmod(function, *args, supernodal: int = 2, **kwargs):
    """`function(*args, **kwargs)` of `cvxopt.cholmod` with our options only (supernodal or
    simplicial analysis, no printing, CHOLMOD's defaults otherwise), the caller's options
    restored afterwards: `cholmod.options` is one dict for the whole process."""
    options = _cvxopt().cholmod.options
    saved = dict(options)
    options.clear()
    options["supernodal"] = supernodal
    options["print"] = 0
    try:
        return function(*args, **kwargs)
    finally:
        options.clear()
        options.update(saved)


class SparseCholesky:
    """`A = L Lᴴ` of a sparse symmetric/Hermitian positive-definite matrix.

    Built from triplets of the lower triangle (duplicates are summed). The sparsity pattern is
    that of the triplets, explicit zeros included, so `refactor` with new values for the same
    triplets reuses the symbolic analysis even when some values happen to be zero.

    Args:
        rows, cols: `(T,)` indices with `rows >= cols`.
        values: `(T,)` real or complex values.
        size: the matrix is `size x size`.
        what: names the system in error messages ("heading", "similarity (seed §2)").
        simplicial: a simplicial (not supernodal) factor. Graph Laplacians of pose graphs have
            small supernodes; there a simplicial factor solves ~3x faster (city10000's heading
            system: 0.46 ms against 1.7 ms), which matters when one factor serves many solves.
    """

    def __init__(
        self,
        rows: NDArray,
        cols: NDArray,
        values: NDArray,
        size: int,
        what: str,
        simplicial: bool = False,
    ):
        cvxopt = _cvxopt()
        self.what = what
        self.size = size
        self.is_complex = np.iscomplexobj(values)
        self._rows = cvxopt.matrix(np.asarray(rows, dtype=np.int64))
        self._cols = cvxopt.matrix(np.asarray(cols, dtype=np.int64))
        matrix = self._matrix(values)
        self._A = matrix  # kept for `update_values`
        self._ccs_of_triplet: NDArray | None = None
        try:
            self._symbolic = _cholmod(
                cvxopt.cholmod.symbolic, matrix, supernodal=0 if simplicial else 2
            )
        except (ArithmeticError, ValueError) as error:
            raise SolverError(f"cannot analyse the {what} system: {error}") from None
        self._numeric(matrix)

    @staticmethod
    def from_matrix(normal: sp.spmatrix, what: str) -> SparseCholesky:
        """From a scipy sparse matrix (only its lower triangle is read)."""
        lower = sp.tril(sp.coo_matrix(normal)).tocoo()
        return SparseCholesky(lower.row, lower.col, lower.data, normal.shape[0], what)

    def _matrix(self, values: NDArray):
        cvxopt = _cvxopt()
        tc = "z" if self.is_complex else "d"
        data = cvxopt.matrix(np.asarray(values, dtype=complex if self.is_complex else float))
        return cvxopt.spmatrix(data, self._rows, self._cols, size=(self.size, self.size), tc=tc)

    def _numeric(self, matrix) -> None:
        try:
            _cholmod(_cvxopt().cholmod.numeric, matrix, self._symbolic)
        except ArithmeticError:
            raise SolverError(
                f"the {self.what} system is not positive definite (singular or indefinite); "
                "is the graph localizable?"
            ) from None

    def refactor(self, values: NDArray) -> None:
        """New values for the same triplets: reuse the symbolic analysis."""
        self._numeric(self._matrix(values))

    def update_values(self, values: NDArray) -> None:
        """As `refactor`, but writes the values into the kept matrix's pattern in place.

        The triplets' place in the compressed columns is computed once (duplicates summed by
        `bincount`), so repeated refactorisations skip rebuilding the sparse matrix.
        """
        cvxopt = _cvxopt()
        if self._ccs_of_triplet is None:
            rows, cols = np.array(self._rows).ravel(), np.array(self._cols).ravel()
            _, self._ccs_of_triplet = np.unique(cols * self.size + rows, return_inverse=True)
        values = np.asarray(values)
        if self.is_complex:
            summed = np.bincount(self._ccs_of_triplet, values.real) + 1j * np.bincount(
                self._ccs_of_triplet, values.imag
            )
        else:
            summed = np.bincount(self._ccs_of_triplet, values)
        self._A.V = cvxopt.matrix(summed)
        self._numeric(self._A)

    def solve(self, rhs: NDArray) -> NDArray:
        """`A⁻¹ rhs` for a vector or an `(n, k)` array; checks the answer is finite."""
        cvxopt = _cvxopt()
        rhs = np.asarray(rhs)
        dtype = complex if (self.is_complex or np.iscomplexobj(rhs)) else float
        b = cvxopt.matrix(np.ascontiguousarray(rhs.reshape(self.size, -1), dtype=dtype))
        _cholmod(cvxopt.cholmod.solve, self._symbolic, b)
        x = np.array(b).reshape(rhs.shape)
        if not np.all(np.isfinite(x)):
            raise SolverError(
                f"the {self.what} system gave a non-finite solution; the graph is degenerate"
            )
        return x

    def solve_in_place(self, buffer, nrhs: int, ld: int, offset: int) -> None:
        """`A⁻¹` applied in place to `nrhs` columns of the column-major cvxopt matrix `buffer`
        (leading dimension `ld`, the first column's first row at `offset`). The caller
        checks the answer is finite."""
        _cholmod(_cvxopt().cholmod.solve, self._symbolic, buffer, nrhs=nrhs, ldB=ld, offsetB=offset)


def solve_normal(normal: sp.spmatrix, rhs: NDArray, what: str) -> NDArray:
    """Solve `normal @ x = rhs` for a symmetric/Hermitian positive-definite `normal`."""
    return SparseCholesky.from_matrix(normal, what).solve(rhs)
