"""The seed's distributed iteration (appendix, "迭代算法的实现"): the similarity system solved
by message passing between neighbouring coincident sets, an alternative to `solve_shape`.

The seed's round, from its reference [2], for every node `i`:

    ζ_i(t+1) = (1/√σ_i) Σ_{j ∈ N_i} ω_ij p̂_j(t)          (gather from in-neighbours)
    p̂_i(t+1) = p̂_i(t) - (ε/√σ_i) Σ_k ω_ki ζ_k(t)         (scatter from out-neighbours)

then `i` sends `p̂_i(t+1)` to its out-neighbours and `ζ_i(t+1)` to its in-neighbours. On our
system (`linslam.similarity`) a *node* is a coincident set `g` holding its two unknowns
`p_g, v_g`; it *owns* the rows it writes (the row at end `s` of a constraint, the one with
`s`'s virtual node; a GPS triangle row belongs to its lowest-numbered vertex: each vertex
reads the same two neighbours, so any would do). Its auxiliaries are its rows' weighted
residuals `ζ_r = √w_r (L p)_r`; its in-neighbours are the sets whose unknowns appear in its
rows, its out-neighbours the owners of the rows it appears in. With `B = √W L` the round is

    ζ(t+1) = B p(t),   p(t+1) = p(t) - ε Bᴴ ζ(t)   on the free unknowns (p_0 = 0, p_1 = 1),

a gradient (Landweber) iteration on `Σ w |L p|²` whose gradient lags one round, because both
messages travel at once. Per mode of `H = Bᴴ B` (eigenvalue λ) the error obeys
`e(t+1) = e(t) - ελ e(t-1)`: stable iff `ελ < 1` (half the bound of the undelayed
gradient), contracting by `≈ 1 - ελ` on slow modes. The fixed point is the normal equations
`solve_shape` factorises, so both give the same `φ`.

Methods:
    "seed":     the round above, scalar step `ε = 0.9 / λ_max(H)`.
    "jacobi":   the same round, each node scaling its update by the inverse of its own 2x2
                block of `H` (computed from the rows it appears in: still local).
    "momentum": heavy-ball on the Jacobi-scaled system, `p += -α M⁻¹ ∇ + β (p - p_prev)`,
                each node keeping its previous estimate; gather and scatter in turn, so
                two message exchanges per iteration. `α, β` follow from `λ_max` and a lower
                bound on `λ_min`, lowered whenever the observed contraction shows a slower
                mode (below): no centralised eigenvalue is ever computed.

What is not neighbour-only (a one-off or occasional global reduction, as in any distributed
solver): the power iteration that bounds `λ_max` before the first round, and, every
`check` rounds, two norms for the stopping rule (and for momentum's tuning).

The seed's scalar form needs of order `κ(H)` rounds, which grows steeply with the graph;
"momentum" needs of order `√κ(M⁻¹H)` and is the one that converges on real graphs, still
far slower on one machine than the direct solve: its merit is that no node ever holds the
whole system (figures: docs/decisions.md, "Distributed iteration").
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.errors import InputError, SolverError
from linslam.similarity import SimilaritySystem

logger = logging.getLogger(__name__)

Method = Literal["seed", "jacobi", "momentum"]
METHOD_CHOICES: tuple[str, ...] = get_args(Method)

#: Fraction of the stability bound the default step takes (power iteration estimates λ_max
#: from below, so the margin also covers its error).
STEP_SAFETY = 0.9
#: λ_max estimate is inflated by this before use (a Rayleigh quotient is a lower bound).
LAMBDA_MAX_MARGIN = 1.05
POWER_ITERATIONS = 60
#: Momentum starts by assuming this condition number; the observed rate lowers λ_min from there.
INITIAL_CONDITION = 10.0
DEFAULT_MAX_ITERATIONS = 1_000_000


@dataclass(frozen=True)
class DistributedResult:
    """The answer of `solve_shape_distributed`.

    Attributes:
        phi: `(G,)` complex set positions for the anchors `p_0 = 0`, `p_1 = 1` (as `solve_shape`).
        iterations: rounds run (each node updated its estimate this many times).
        relative_change: `‖Δp‖ / ‖p‖` of the last round.
        seconds: wall time of the iteration, setup (power iteration) included.
        converged: the stopping rule was met before `max_iterations`.
        estimated_error: the stopping rule's estimate of `‖p - p*‖ / ‖p‖` at the end.
        method: the method run.
        step: the step `ε` (for "momentum": `α`) last used.
        message_rounds: neighbour exchanges: one per iteration for "seed"/"jacobi" (both
            messages travel at once), two for "momentum" (gather, then scatter).
    """

    phi: NDArray[np.complex128]
    iterations: int
    relative_change: float
    seconds: float
    converged: bool = True
    estimated_error: float = 0.0
    method: str = "seed"
    step: float = 0.0
    message_rounds: int = 0


def _row_owners(L: sp.csr_matrix) -> NDArray[np.intp]:
    """Set owning each row: the set of its virtual-node column, else its lowest set."""
    coo = L.tocoo()
    R = L.shape[0]
    group = coo.col // 2
    lowest = np.full(R, np.iinfo(np.intp).max, dtype=np.intp)
    np.minimum.at(lowest, coo.row, group)
    owner = lowest.copy()
    virtual = coo.col % 2 == 1
    owner[coo.row[virtual]] = group[virtual]
    return owner


class NodeNetwork:
    """The message-passing structure of the seed's iteration over a similarity system.

    Node `g` holds the unknowns `[p_g, v_g]` (columns `2g, 2g+1`) and owns the rows in
    `row_owner == g`. `gather` computes every node's auxiliaries from its in-neighbours'
    estimates; `scatter` sums, for every unknown, the weighted auxiliaries of the rows it
    appears in (its out-neighbours' messages). Both are sparse products, but every row of
    `B` only touches its owner's in-neighbours, which `in_neighbours` makes explicit.
    """

    def __init__(self, system: SimilaritySystem):
        G = system.num_groups
        self.num_groups = G
        self.B = sp.csr_matrix(sp.diags(np.sqrt(system.weight)) @ system.L)
        self.B.sort_indices()
        self.B_h = sp.csr_matrix(self.B.conj().T)
        self.row_owner = _row_owners(self.B)
        self.free = np.ones(2 * G, dtype=bool)
        self.free[[0, 2]] = False  # anchors p_0 = 0, p_1 = 1 (§2.4)
        self._M_inv = self._jacobi_blocks()

    def initial_estimate(self) -> NDArray[np.complex128]:
        """Anchors at their values, every other node starting at 0."""
        p = np.zeros(2 * self.num_groups, dtype=complex)
        p[2] = 1.0
        return p

    def gather(self, p: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """`(R,)` auxiliaries `ζ_r = √w_r Σ_c L_rc p_c`: each owner reads its in-neighbours."""
        return self.B @ p

    def scatter(self, zeta: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """`(2G,)` `Σ_r conj(B_rc) ζ_r` per unknown: each node reads its out-neighbours' ζ.

        Zero at the anchors, which never move.
        """
        g = self.B_h @ zeta
        g[~self.free] = 0.0
        return g

    def in_neighbours(self, node: int) -> NDArray[np.intp]:
        """Sets (other than `node`) whose unknowns appear in the rows `node` owns."""
        rows = np.flatnonzero(self.row_owner == node)
        cols = self.B[rows].indices
        return np.setdiff1d(np.unique(cols // 2), [node])

    def out_neighbours(self, node: int) -> NDArray[np.intp]:
        """Owners (other than `node`) of the rows in which `node`'s unknowns appear."""
        rows = self.B_h[2 * node : 2 * node + 2].indices
        return np.setdiff1d(np.unique(self.row_owner[rows]), [node])

    def _jacobi_blocks(self) -> NDArray[np.complex128]:
        """`(G, 2, 2)` inverse of each node's own block of `H = Bᴴ B` (anchors: identity rows
        and columns, their update is zeroed anyway). A node sums its block from the rows it
        appears in, so the scaling is local."""
        G = self.num_groups
        # Only the block diagonal of H is read; node g's block sums conj(B_ra) B_rb over the
        # rows r it appears in, so each node could form it from its out-neighbours' rows.
        H = sp.csr_matrix(self.B_h @ self.B)
        diagonal = H.diagonal()
        off = H.diagonal(1)[0::2]  # H[2g, 2g+1]
        blocks = np.zeros((G, 2, 2), dtype=complex)
        blocks[:, 0, 0] = diagonal[0::2]
        blocks[:, 1, 1] = diagonal[1::2]
        blocks[:, 0, 1] = off
        blocks[:, 1, 0] = np.conj(off)
        fixed = np.flatnonzero(~self.free)
        for column in fixed:
            g, a = divmod(int(column), 2)
            blocks[g, a, :] = 0.0
            blocks[g, :, a] = 0.0
            blocks[g, a, a] = 1.0
        singular = np.abs(np.linalg.det(blocks)) <= 1e-300
        blocks[singular] = np.eye(2)  # an unconstrained node: leave its update unscaled
        return np.linalg.inv(blocks)

    def jacobi_scale(self, g: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """Apply every node's own inverse block to its part of `g` (no communication)."""
        scaled = np.einsum("gab,gb->ga", self._M_inv, g.reshape(-1, 2)).ravel()
        scaled[~self.free] = 0.0
        return scaled

    def largest_eigenvalue(self, jacobi: bool) -> float:
        """`λ_max` of `H` (or of `M⁻¹ H`) by power iteration, inflated by a margin.

        Seeded start, so deterministic. In a network this is the one setup step that needs
        a global reduction (a norm per iteration).
        """
        rng = np.random.default_rng(0)
        x = rng.normal(size=2 * self.num_groups) + 0j
        x[~self.free] = 0.0
        lam = 0.0
        for _ in range(POWER_ITERATIONS):
            y = self.scatter(self.gather(x))
            if jacobi:
                y = self.jacobi_scale(y)
            norm_x, norm_y = np.linalg.norm(x), np.linalg.norm(y)
            if norm_y == 0.0:
                break
            lam = norm_y / norm_x
            x = y / norm_y
        return LAMBDA_MAX_MARGIN * lam


def _heavy_ball(lam_max: float, lam_min: float) -> tuple[float, float]:
    """Polyak's optimal step and momentum for eigenvalues in `[lam_min, lam_max]`."""
    root_k = np.sqrt(lam_max / lam_min)
    alpha = 4.0 / (np.sqrt(lam_max) + np.sqrt(lam_min)) ** 2
    beta = ((root_k - 1.0) / (root_k + 1.0)) ** 2
    return float(alpha), float(beta)


def solve_shape_distributed(
    system: SimilaritySystem,
    tol: float = 1e-10,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    step: float | None = None,
    method: Method = "seed",
    check_every: int = 100,
) -> DistributedResult:
    """Solve the similarity system by the seed's distributed iteration (appendix).

    Args:
        system: the system `build_similarity_system` made (`solve_shape` solves the same).
        tol: stop when the estimated relative error `‖p - p*‖/‖p‖` falls below this at two
            checks running. The estimate is `(‖Δp‖/‖p‖) r / (1 - r)`, `r` the contraction per
            round observed between checks (for a slowly contracting iteration a small
            update does not mean a small error: `1/(1 - r)` can be 10⁶).
        max_iterations: rounds at most; the result says `converged=False` when reached.
        step: `ε` for "seed"/"jacobi" (stable iff `ε λ_max < 1`, λ of `H` resp. `M⁻¹H`),
            `α` for "momentum" (then `β` is 0.9; no tuning); None picks it from `λ_max`.
        method: "seed" (the seed's plain round), "jacobi" or "momentum" (module docstring).
        check_every: rounds between stopping checks for "seed"/"jacobi" (momentum checks
            on its own time scale, `√κ` rounds).

    Raises:
        InputError: an unknown method or a non-positive tol, step or max_iterations.
        SolverError: the iteration diverged (a step above the stability bound).
    """
    if method not in METHOD_CHOICES:
        raise InputError(f"method must be one of {', '.join(METHOD_CHOICES)}, not {method!r}")
    if not (np.isfinite(tol) and tol > 0.0):
        raise InputError(f"tol must be a positive number, not {tol!r}")
    if max_iterations < 1 or check_every < 1:
        raise InputError(
            f"max_iterations and check_every must be at least 1, not {max_iterations}, "
            f"{check_every}"
        )
    if step is not None and not (np.isfinite(step) and step > 0.0):
        raise InputError(f"step must be a positive number, not {step!r}")
    start = time.perf_counter()
    G = system.num_groups
    if G == 1:
        return DistributedResult(np.zeros(1, complex), 0, 0.0, 0.0, method=method)

    net = NodeNetwork(system)
    jacobi = method != "seed"
    lam_max = net.largest_eigenvalue(jacobi) if step is None or method == "momentum" else 0.0
    if method == "momentum":
        lam_min = lam_max / INITIAL_CONDITION
        alpha, beta = (step, 0.9) if step is not None else _heavy_ball(lam_max, lam_min)
        adaptive = step is None
        check = max(20, int(np.sqrt(lam_max / lam_min)))
    else:
        alpha = step if step is not None else STEP_SAFETY / lam_max
        beta, adaptive, check = 0.0, False, check_every

    p = net.initial_estimate()
    p_prev = p.copy()
    zeta = net.gather(p)  # ζ(0): every node's first auxiliaries, from the initial estimates
    update_norms: list[float] = []
    rates: list[float] = []
    below_tol = 0
    estimated_error = np.inf
    relative_change = np.inf
    next_check = check
    iteration = 0
    converged = False
    first_size: float | None = None
    for iteration in range(1, max_iterations + 1):
        if method == "momentum":
            gradient = net.jacobi_scale(net.scatter(net.gather(p)))
            p_next = p - alpha * gradient + beta * (p - p_prev)
        else:
            # The seed's round: ζ(t+1) from p(t), p(t+1) from ζ(t), sent at the same time.
            zeta_next = net.gather(p)
            gradient = net.scatter(zeta)
            if jacobi:
                gradient = net.jacobi_scale(gradient)
            p_next = p - alpha * gradient
            zeta = zeta_next
        p_prev, p = p, p_next
        if iteration < next_check and iteration != max_iterations:
            continue

        # Stopping check (and momentum's tuning): one global reduction of two norms.
        with np.errstate(over="ignore", invalid="ignore"):
            update = float(np.linalg.norm(p - p_prev))
            size = float(np.linalg.norm(p))
        # A converging iteration's estimates stay within a transient of the answer (at most
        # ~√κ for heavy-ball); growth by 10¹² over the first check is divergence.
        first_size = size if first_size is None else first_size
        if not (np.isfinite(size) and size < 1e12 * max(first_size, 1.0)):
            raise SolverError(
                f"the distributed iteration ({method}) diverged at round {iteration}: the "
                f"step {alpha:.3g} exceeds the stability bound; leave step=None"
            )
        relative_change = update / size
        update_norms.append(update)
        if len(update_norms) >= 2 and update_norms[-2] > 0.0:
            rates.append((update_norms[-1] / update_norms[-2]) ** (1.0 / check))
        next_check = iteration + check
        if not rates:
            continue
        rate = rates[-1]
        estimated_error = relative_change * rate / (1.0 - rate) if rate < 1.0 else np.inf
        if update == 0.0:
            estimated_error = 0.0
        below_tol = below_tol + 1 if estimated_error < tol else 0
        if below_tol >= 2:
            converged = True
            break
        if adaptive and len(rates) >= 2:
            slower = _slower_mode(rates[-2], rates[-1], alpha, beta)
            if slower is not None and slower < 0.9 * lam_min:
                # A mode below the assumed spectrum dominates: retune to cover it, with a
                # margin (underestimating λ_min costs little, overestimating a lot).
                lam_min = 0.7 * slower
                alpha, beta = _heavy_ball(lam_max, lam_min)
                check = max(20, int(np.sqrt(lam_max / lam_min)))
                next_check = iteration + check
                update_norms, rates, below_tol = [], [], 0
                logger.debug("momentum: λ_min lowered to %.3g at round %d", lam_min, iteration)

    if not converged:
        logger.warning(
            "distributed %s iteration stopped at %d rounds, estimated relative error %.3g "
            "(tol %.3g)",
            method,
            iteration,
            estimated_error,
            tol,
        )
    return DistributedResult(
        phi=p[0::2].copy(),
        iterations=iteration,
        relative_change=float(relative_change),
        seconds=time.perf_counter() - start,
        converged=converged,
        estimated_error=float(estimated_error),
        method=method,
        step=float(alpha),
        message_rounds=iteration * (2 if method == "momentum" else 1),
    )


def _slower_mode(r1: float, r2: float, alpha: float, beta: float) -> float | None:
    """λ of the mode that heavy-ball contracts at the observed rate, when one below the
    tuned spectrum dominates; else None.

    Inside the tuned spectrum the roots are complex with modulus `√β`; a slower, steady
    rate `r` (two checks agreeing) is a real root of `z² - (1 + β - αλ) z + β`, so
    `αλ = 1 + β - r - β/r`.
    """
    steady = abs(np.log(r1) - np.log(r2)) < 0.2 * abs(np.log(r2)) if 0 < r2 < 1 else False
    if not steady or (1.0 - r2) >= 0.9 * (1.0 - np.sqrt(beta)):
        return None
    return (1.0 + beta - r2 - beta / r2) / alpha


def distributed_shape_solver(
    method: Method = "momentum", tol: float = 1e-8, max_iterations: int = DEFAULT_MAX_ITERATIONS
) -> Callable[[SimilaritySystem], NDArray[np.complex128]]:
    """A drop-in for `solve_shape` (system -> `φ`) that runs the distributed iteration.

    Raises (when called):
        SolverError: the iteration did not meet `tol` within `max_iterations`.
    """

    def solve(system: SimilaritySystem) -> NDArray[np.complex128]:
        result = solve_shape_distributed(
            system, tol=tol, max_iterations=max_iterations, method=method
        )
        if not result.converged:
            raise SolverError(
                f"the distributed {method} iteration did not converge in {result.iterations} "
                f"rounds (estimated relative error {result.estimated_error:.2g}, tol {tol:g}); "
                "raise max_iterations or use the direct solve"
            )
        return result.phi

    return solve
