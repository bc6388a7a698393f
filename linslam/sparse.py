"""Sparse Cholesky factorisation for every linear stage, in one place.

All normal matrices here are symmetric (or Hermitian) positive definite. CHOLMOD (through
cvxopt, whose wheels ship SuiteSparse) factors them with a supernodal Cholesky after a
fill-reducing ordering: its own AMD, or nested dissection by METIS (`pymetis`), passed in
as a permutation. The symbolic analysis can be kept and reused when only the values change
(Gauss-Newton). Nothing here ever densifies.

`recorded_factorizations()` collects, for the code run inside it, what every factorisation
cost (sizes, nnz(L), seconds): the benchmarks report it per stage.
"""

from __future__ import annotations

import contextvars
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.errors import SolverError

Ordering = Literal["amd", "metis", "best"]


@dataclass(frozen=True)
class FactorizationRecord:
    """What one factorisation cost: unknowns, non-zeros of the lower triangle of A and of
    its factor L, the ordering, the seconds of ordering + analysis and of the numbers, and
    the seconds spent counting nnz(L) (not part of any solve: subtract them from a stage)."""

    what: str
    size: int
    nnz_lower: int
    nnz_factor: int
    ordering: str
    analysis_seconds: float
    numeric_seconds: float
    counting_seconds: float


_records: contextvars.ContextVar[list[FactorizationRecord] | None] = contextvars.ContextVar(
    "linslam_factorization_records", default=None
)


@contextmanager
def recorded_factorizations() -> Iterator[list[FactorizationRecord]]:
    """Collect a `FactorizationRecord` of every `SparseCholesky` built inside the block.

    Counting nnz(L) factors a second time and reads that factor back from CHOLMOD (a
    transient copy of L), so it is done only here, never in a plain solve; its seconds are
    recorded apart (`counting_seconds`), its memory is not.
    """
    records: list[FactorizationRecord] = []
    token = _records.set(records)
    try:
        yield records
    finally:
        _records.reset(token)


def _out_of_memory(what: str, size: int, nnz: int) -> SolverError:
    return SolverError(
        f"out of memory factoring the {what} system ({size:,} unknowns, {nnz:,} non-zeros in "
        "its lower triangle); try a machine with more memory, or a graph with fewer "
        "keyframes or fewer loop closures per place"
    )


def nested_dissection(rows: NDArray, cols: NDArray, size: int, block: int = 1) -> NDArray[np.int64]:
    """A fill-reducing permutation of a `size x size` pattern (lower-triangle triplets) by
    METIS's multilevel nested dissection, computed on the graph of `block x block` blocks
    (positions are 2x2 blocks: ordering the keyframes' graph is 4x smaller and keeps each
    keyframe's unknowns together)."""
    import pymetis

    r, c = np.asarray(rows, np.int64) // block, np.asarray(cols, np.int64) // block
    off = r != c
    m = size // block
    adjacency = sp.coo_matrix(
        (np.ones(2 * int(off.sum()), np.int8), (np.r_[r[off], c[off]], np.r_[c[off], r[off]])),
        shape=(m, m),
    ).tocsr()  # duplicates summed: one entry per neighbour
    if adjacency.nnz == 0:
        return np.arange(size, dtype=np.int64)
    order, _ = pymetis.nested_dissection(
        pymetis.CSRAdjacency(adjacency.indptr.astype(np.int64), adjacency.indices.astype(np.int64))
    )
    # np.int_ is C long, the only integer buffer format cvxopt takes (pymetis gives idx_t).
    order = np.asarray(order).astype(np.int_)
    return (block * order[:, None] + np.arange(block, dtype=np.int_)).ravel()


def amd_order(rows: NDArray, cols: NDArray, size: int) -> NDArray[np.int_]:
    """A fill-reducing permutation of a `size x size` pattern (lower-triangle triplets) by
    approximate minimum degree (SuiteSparse's AMD, through cvxopt), for callers that share
    one order among several systems (`pose_system.keyframe_order`)."""
    import cvxopt
    import cvxopt.amd

    if size == 0:
        return np.zeros(0, dtype=np.int_)
    pattern = cvxopt.spmatrix(
        1.0,
        cvxopt.matrix(np.asarray(rows, dtype=np.int64)),
        cvxopt.matrix(np.asarray(cols, dtype=np.int64)),
        size=(size, size),
    )
    return np.array(cvxopt.amd.order(pattern, "L")).ravel().astype(np.int_)


def _cvxopt():
    import cvxopt
    import cvxopt.cholmod

    return cvxopt


def _cholmod(function, *args, supernodal: int = 2, nmethods: int = 0, **kwargs):
    """`function(*args, **kwargs)` of `cvxopt.cholmod` with our options only (supernodal or
    simplicial analysis, how many orderings to try, no printing, CHOLMOD's defaults
    otherwise), the caller's options restored afterwards: `cholmod.options` is one dict for
    the whole process."""
    options = _cvxopt().cholmod.options
    saved = dict(options)
    options.clear()
    options["supernodal"] = supernodal
    options["nmethods"] = nmethods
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
            "auto": CHOLMOD chooses (supernodal when the flops per non-zero of L are many):
            simplicial on sparse graphs, supernodal where fill is heavy, where a simplicial
            factorisation is many times slower (docs/decisions.md).
        ordering: "amd" (CHOLMOD's own), "metis" (nested dissection, `nested_dissection`),
            "best" (both: CHOLMOD keeps the one of less fill), or a permutation of
            `range(size)` to use as it is. AMD is the default: on the synthetic families
            (bounded degree, planar-like) it measured within 10% of METIS's fill at a
            fraction of its time up to 10^6 keyframes (docs/decisions.md).
        block: unknowns per node for "metis" (2 for positions), see `nested_dissection`.
        ccs_ordered: the triplets are unique and already in compressed-column order (column,
            then row, ascending): `update_values` then writes the values as they are.
    """

    def __init__(
        self,
        rows: NDArray,
        cols: NDArray,
        values: NDArray,
        size: int,
        what: str,
        simplicial: bool | Literal["auto"] = False,
        ordering: Ordering | NDArray = "amd",
        block: int = 1,
        ccs_ordered: bool = False,
    ):
        cvxopt = _cvxopt()
        self.what = what
        self._ccs_ordered = ccs_ordered
        self.size = size
        self.is_complex = np.iscomplexobj(values)
        start = time.perf_counter()
        try:
            self._rows = cvxopt.matrix(np.asarray(rows, dtype=np.int64))
            self._cols = cvxopt.matrix(np.asarray(cols, dtype=np.int64))
            matrix = self._matrix(values) if ccs_ordered else self._canonical(rows, cols, values)
            if isinstance(ordering, str) and ordering in ("metis", "best"):
                permutation = nested_dissection(rows, cols, size, block)
            elif isinstance(ordering, str):
                permutation = None
            else:
                permutation = np.asarray(ordering).astype(np.int_)
        except MemoryError:
            raise _out_of_memory(what, size, len(rows)) from None
        self._A = matrix  # kept for `update_values`
        self._ccs_of_triplet: NDArray | None = None
        # Given a permutation, CHOLMOD by default also tries AMD and keeps the better:
        # "best" wants that, a given order or "metis" wants the permutation alone.
        best = isinstance(ordering, str) and ordering == "best"
        analysis = {
            "supernodal": 1 if simplicial == "auto" else 0 if simplicial else 2,
            "nmethods": 0 if permutation is None or best else 1,
        }
        if permutation is not None:
            analysis["p"] = cvxopt.matrix(permutation)
        try:
            self._symbolic = _cholmod(cvxopt.cholmod.symbolic, matrix, **analysis)
        except (ArithmeticError, ValueError) as error:
            raise SolverError(f"cannot analyse the {what} system: {error}") from None
        except MemoryError:
            raise _out_of_memory(what, size, len(rows)) from None
        analysed = time.perf_counter()
        self._numeric(matrix)
        records = _records.get()
        if records is not None:
            factored = time.perf_counter()
            # getfactor spoils the factor it reads (it turns it back into a symbolic one), so
            # count on a second factorisation with the same ordering, then drop it.
            copy = _cholmod(cvxopt.cholmod.symbolic, matrix, **analysis)
            _cholmod(cvxopt.cholmod.numeric, matrix, copy)
            nnz_factor = len(cvxopt.cholmod.getfactor(copy).V)
            del copy
            label = ordering if isinstance(ordering, str) else "given"
            records.append(
                FactorizationRecord(
                    what, size, len(rows), nnz_factor, label,
                    analysed - start, factored - analysed, time.perf_counter() - factored,
                )
            )  # fmt: skip

    @staticmethod
    def from_matrix(
        normal: sp.spmatrix, what: str, ordering: Ordering | NDArray = "amd", block: int = 1
    ) -> SparseCholesky:
        """From a scipy sparse matrix (only its lower triangle is read)."""
        lower = sp.tril(sp.coo_matrix(normal)).tocoo()
        return SparseCholesky(
            lower.row, lower.col, lower.data, normal.shape[0], what, ordering=ordering, block=block
        )

    def _matrix(self, values: NDArray):
        cvxopt = _cvxopt()
        tc = "z" if self.is_complex else "d"
        data = cvxopt.matrix(np.asarray(values, dtype=complex if self.is_complex else float))
        return cvxopt.spmatrix(data, self._rows, self._cols, size=(self.size, self.size), tc=tc)

    def _canonical(self, rows: NDArray, cols: NDArray, values: NDArray):
        """The matrix of triplets in any order, duplicates summed and columns sorted by scipy
        first: cvxopt builds a matrix from compressed-column-ordered triplets ~4x faster than
        from unsorted ones (0.15 s against 0.64 s for 2.6 M), more than scipy's pass costs."""
        cvxopt = _cvxopt()
        dtype = complex if self.is_complex else float
        csc = sp.csc_matrix(
            (np.asarray(values, dtype=dtype), (np.asarray(rows), np.asarray(cols))),
            shape=(self.size, self.size),
        )
        csc.sum_duplicates()  # also sorts each column's rows; explicit zeros stay
        column = np.repeat(np.arange(self.size, dtype=np.int64), np.diff(csc.indptr))
        return cvxopt.spmatrix(
            cvxopt.matrix(csc.data), cvxopt.matrix(csc.indices.astype(np.int64)),
            cvxopt.matrix(column), size=(self.size, self.size), tc="z" if self.is_complex else "d",
        )  # fmt: skip

    def _numeric(self, matrix) -> None:
        try:
            _cholmod(_cvxopt().cholmod.numeric, matrix, self._symbolic)
        except MemoryError:
            raise _out_of_memory(self.what, self.size, len(self._rows)) from None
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
        values = np.asarray(values)
        if self._ccs_ordered:
            self._A.V = cvxopt.matrix(values.astype(complex if self.is_complex else float))
            self._numeric(self._A)
            return
        if self._ccs_of_triplet is None:
            rows, cols = np.array(self._rows).ravel(), np.array(self._cols).ravel()
            _, self._ccs_of_triplet = np.unique(cols * self.size + rows, return_inverse=True)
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


def solve_normal(
    normal: sp.spmatrix,
    rhs: NDArray,
    what: str,
    ordering: Ordering | NDArray = "amd",
    block: int = 1,
) -> NDArray:
    """Solve `normal @ x = rhs` for a symmetric/Hermitian positive-definite `normal`."""
    return SparseCholesky.from_matrix(normal, what, ordering, block).solve(rhs)


def factor_triplets(
    rows: NDArray, cols: NDArray, values: NDArray, size: int, what: str
) -> Callable[[NDArray], NDArray]:
    """`rhs -> A⁻¹ rhs` for the lower-triangle triplets of a small real SPD `A` (duplicates
    summed), factored by CHOLMOD and not recorded: for small systems solved for a few
    right-hand sides known one after the other (the online local solve's headings, then its
    positions on the same window), where `SparseCholesky`'s setup costs 3x as much
    (1,000-keyframe windows of the spread world: 4.2 ms against 1.5 ms for factor and
    solve, `linslam.online.window`)."""
    cvxopt = _cvxopt()
    A = cvxopt.spmatrix(
        cvxopt.matrix(np.asarray(values, dtype=np.float64)),
        cvxopt.matrix(np.asarray(rows, dtype=np.int64)),
        cvxopt.matrix(np.asarray(cols, dtype=np.int64)),
        (size, size),
    )
    try:
        factor = _cholmod(cvxopt.cholmod.symbolic, A, uplo="L")
        _cholmod(cvxopt.cholmod.numeric, A, factor)
    except ArithmeticError:
        raise SolverError(
            f"the {what} system is not positive definite; is the graph localizable?"
        ) from None
    except MemoryError:
        raise _out_of_memory(what, size, len(rows)) from None

    def solve(rhs: NDArray) -> NDArray:
        X = cvxopt.matrix(np.ascontiguousarray(rhs, dtype=np.float64))
        _cholmod(cvxopt.cholmod.solve, factor, X)
        x = np.array(X)
        if not np.isfinite(x).all():
            raise SolverError(
                f"the {what} system gave a non-finite solution; the graph is degenerate"
            )
        return x

    return solve
