"""Global-optimality check of the Gauss-Newton answer, and an escape when it fails.

With isotropic translation information and chordal heading errors, the pose-graph cost is
a quadratic form in the unit complex headings `x_i = e^{iθ_i}` once the translations are
eliminated: `f(x) = xᴴ Q x` (Carlone, Tron, Daniilidis & Dellaert 2015, "Planar pose graph
optimization: duality, optimal solutions, and verification"). A stationary `x` is its global
minimum when `S = Q − diag(λ)`, `λ_i = Re(x̄_i (Qx)_i)`, is positive semidefinite (the dual
certificate). Otherwise the eigenvector of `S`'s most negative eigenvalue is a descent
direction of the rank-2 relaxation (SE-Sync's Riemannian staircase, Rosen et al. 2019),
whose minimum, rounded back to unit headings, starts the polish in another basin.

g2o's χ² has anisotropic information and geodesic heading errors, so this certifies a proxy
of it, not the χ² itself: an escape is a start, kept only when its polish lowers g2o's χ².
Not part of the seed's method; it serves the "gauss-newton" stage (issue 11: no local
minimum that a better start escapes). Without GPS only (GPS fixes the frame, the proxy's
rotation gauge is gone).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl
from numpy.typing import NDArray

from linslam.errors import SolverError
from linslam.graph import PoseGraph
from linslam.sparse import SparseCholesky

#: Riemannian descent stops when the gradient's norm falls below this fraction of the cost
#: (a stationary point to well below the escape's settling criterion).
GRADIENT_TOLERANCE = 1e-7
#: Gauss-Newton on the proxy stops when an iteration gains less than this fraction of the
#: cost. The certificate is sound at any point (weak duality, `is_certified`); nearer the
#: stationary point it passes more often, and 1e-6 gets there in a few iterations (GN on
#: this large-residual problem converges linearly: 50 iterations to 1e-13 on manhattan, 5 s).
STATIONARY_GAIN = 1e-6
#: Descent iterations at most per rank (Barzilai-Borwein steps; the measured rank-2 escape on
#: a 3,500-keyframe grid converged in ~1,500).
MAX_DESCENT_ITERATIONS = 3000
#: The escape's descent stops once 100 iterations gained less than 1e-5 of the cost: basins
#: of g2o's χ² differ by whole units per misturned constraint, far more than 1e-5 of the
#: total (measured: a grid's escape settled in ~600 iterations, its polish unchanged).
SETTLED_WINDOW, SETTLED_GAIN = 100, 1e-5
#: How far above the best cost a Barzilai-Borwein step may go before it is undone: BB steps
#: converge only when allowed to rise now and then (Raydan 1997).
NONMONOTONE_SLACK = 1e-3
#: Relative accuracy of the least eigenpair (Lanczos), computed only once the certificate has
#: failed: its vector is the direction the escape lifts along.
EIGEN_TOLERANCE = 1e-6
#: Margin of the positive-semidefinite test as a fraction of the largest multiplier: far
#: below a real direction of descent (least eigenvalues of -0.15 to -0.91 against multipliers
#: up to 53 on the grid), far above what a point stationary to 1e-6 leaves (all four dev
#: graphs pass).
CERTIFICATE_TOLERANCE = 1e-6
#: ... plus this fraction of the largest heading weight: 1e7 times the round-off (ε ≈ 2e-16)
#: of the normal matrix's entries, so an exactly solved graph is not failed by round-off.
ROUND_OFF_MARGIN = 1e-9


@dataclass(frozen=True)
class HeadingQuadratic:
    """The proxy cost `xᴴ Q x` of a graph, `Q` applied implicitly (never formed: it is dense).

    Per constraint `i -> k` with measurement `(t_ik, θ_ik)`: translation residual
    `t_k − t_i − x_i t_ik` weighted by the mean of its marginal translation information's
    two eigenvalues, heading residual `x_k − x_i e^{iθ_ik}` (`|·|² = 2 − 2cos r ≈ r²`)
    weighted by its marginal heading information. Keyframe 0's translation is held at 0.
    """

    num_keyframes: int
    edges: tuple[NDArray, NDArray, NDArray, NDArray, NDArray, NDArray]  # i, k, t, z, τ, κ
    normal: sp.csr_matrix  # (2N-1, 2N-1) complex Hermitian over [t_1..t_{N-1}, x_0..x_{N-1}]
    translations: SparseCholesky  # its translation block, real
    cross: sp.csr_matrix  # (N-1, N) complex: translation rows, heading columns
    headings: sp.csr_matrix  # (N, N) complex Hermitian

    @staticmethod
    def of(graph: PoseGraph) -> HeadingQuadratic:
        n, m = graph.num_nodes, graph.num_edges
        i, k = graph.edge_i, graph.edge_k
        cov = graph.covariance()
        a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        tau = 0.5 * (a + d) / (a * d - b * b)  # trace of the 2x2 inverse, halved
        kappa = 1.0 / cov[:, 2, 2]
        t_ik = graph.T_ik[:, 0] + 1j * graph.T_ik[:, 1]
        z_ik = np.exp(1j * graph.T_ik[:, 2])
        rows = np.arange(m)
        # Residuals as rows over the unknowns [t (N), x (N)].
        a_t = sp.csr_matrix(
            (np.r_[np.ones(m), -np.ones(m), -t_ik], (np.r_[rows, rows, rows], np.r_[k, i, n + i])),
            shape=(m, 2 * n),
        )
        a_r = sp.csr_matrix(
            (np.r_[np.ones(m), -z_ik], (np.r_[rows, rows], np.r_[n + k, n + i])), shape=(m, 2 * n)
        )
        h = (a_t.conj().T @ sp.diags(tau) @ a_t + a_r.conj().T @ sp.diags(kappa) @ a_r).tocsr()
        h = h[1:, 1:]  # keyframe 0's translation held
        lower = sp.tril(h[: n - 1, : n - 1].real).tocoo()
        factor = SparseCholesky(
            lower.row, lower.col, lower.data, n - 1, "certificate translations", simplicial="auto"
        )
        return HeadingQuadratic(
            n,
            (i, k, t_ik, z_ik, tau, kappa),
            h,
            factor,
            h[: n - 1, n - 1 :].tocsr(),
            h[n - 1 :, n - 1 :].tocsr(),
        )

    def _translations_of(self, y: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """`−A_tt⁻¹ A_tx y`: the translations (keyframes 1..N-1) that minimise for headings y."""
        rhs = self.cross @ y
        r = rhs.reshape(rhs.shape[0], -1)
        solved = self.translations.solve(np.hstack([r.real, r.imag]))
        half = r.shape[1]
        return -(solved[:, :half] + 1j * solved[:, half:]).reshape(rhs.shape)

    def apply(self, y: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """`Q y` for an `(N,)` or `(N, r)` complex array."""
        return self.headings @ y + self.cross.conj().T @ self._translations_of(y)

    def cost(self, y: NDArray[np.complex128]) -> float:
        return float(np.real(np.vdot(y, self.apply(y))))

    def positions(self, x: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """`(N,)` complex positions minimising the proxy for unit headings `x`."""
        return np.r_[0.0, self._translations_of(x)]


def stationary_point(
    q: HeadingQuadratic, poses: NDArray[np.float64], max_iterations: int = 20
) -> NDArray[np.complex128]:
    """The proxy's local minimum nearest `poses`, as `(N, 1)` unit headings.

    Gauss-Newton on the proxy's residuals in `(t, θ)` (a sparse least-squares problem,
    keyframe 0's pose held), step halved while the cost rises, until an iteration gains
    less than `STATIONARY_GAIN` of the cost.
    """
    i, k, t_ik, z_ik, tau, kappa = q.edges
    n, m = q.num_keyframes, len(i)
    sq_t, sq_r = np.sqrt(tau), np.sqrt(kappa)
    t = poses[:, 0] + 1j * poses[:, 1]
    t = t - t[0]
    theta = poses[:, 2] - poses[0, 2]
    rows = np.arange(m)

    def residuals(t, theta):
        x = np.exp(1j * theta)
        return np.r_[sq_t * (t[k] - t[i] - x[i] * t_ik), sq_r * (x[k] - x[i] * z_ik)]

    r = residuals(t, theta)
    cost = float(np.vdot(r, r).real)
    for _ in range(max_iterations):
        x = np.exp(1j * theta)
        # Columns: Re t_1.., Im t_1.., θ_1.. (keyframe 0 held); complex rows split Re / Im.
        d_ti = -1j * x[i] * t_ik * sq_t
        d_rk, d_ri = 1j * x[k] * sq_r, -1j * x[i] * z_ik * sq_r
        cr = np.r_[rows, rows, rows, m + rows, m + rows]
        cc = np.r_[k, i, 2 * n + i, 2 * n + k, 2 * n + i]
        cv = np.r_[sq_t, -sq_t, d_ti, d_rk, d_ri]
        real_part = sp.csr_matrix((cv.real, (cr, cc)), shape=(2 * m, 3 * n))
        imag_part = sp.csr_matrix((cv.imag, (cr, cc)), shape=(2 * m, 3 * n))
        # d Re(r)/d Re t = Re(c), d Im(r)/d Re t = Im(c); d/d Im t: the same times i.
        jac = sp.vstack([
            sp.hstack([real_part[:, :n], -imag_part[:, :n], real_part[:, 2 * n :]]),
            sp.hstack([imag_part[:, :n], real_part[:, :n], imag_part[:, 2 * n :]]),
        ]).tocsc()  # fmt: skip
        free = np.r_[np.arange(1, n), n + np.arange(1, n), 2 * n + np.arange(1, n)]
        jac = jac[:, free]
        normal = (jac.T @ jac).tocoo()
        lower = normal.row >= normal.col
        rhs = -(jac.T @ np.r_[r.real, r.imag])
        factor = SparseCholesky(
            normal.row[lower], normal.col[lower], normal.data[lower], len(free),
            "certificate stationary point", simplicial="auto",
        )  # fmt: skip
        step = factor.solve(rhs)
        dt = np.r_[0.0, step[: n - 1] + 1j * step[n - 1 : 2 * n - 2]]
        dtheta = np.r_[0.0, step[2 * n - 2 :]]
        for _halving in range(20):
            r_new = residuals(t + dt, theta + dtheta)
            cost_new = float(np.vdot(r_new, r_new).real)
            if cost_new <= cost:
                break
            dt, dtheta = 0.5 * dt, 0.5 * dtheta
        else:
            break
        t, theta, r = t + dt, theta + dtheta, r_new
        done = cost - cost_new <= STATIONARY_GAIN * cost
        cost = cost_new
        if done:
            break
    return np.exp(1j * theta)[:, None]


def _normalised_rows(y: NDArray[np.complex128]) -> NDArray[np.complex128]:
    return y / np.linalg.norm(y, axis=1, keepdims=True)


def _tangent(y: NDArray[np.complex128], gradient: NDArray[np.complex128]) -> NDArray:
    """The gradient projected on the tangent space of the product of unit spheres."""
    return gradient - np.real(np.sum(y.conj() * gradient, axis=1))[:, None] * y


def descend(
    q: HeadingQuadratic,
    y: NDArray[np.complex128],
    max_iterations: int = MAX_DESCENT_ITERATIONS,
    settled: bool = False,
) -> tuple[NDArray[np.complex128], float, int]:
    """Minimise `tr(Yᴴ Q Y)` over `(N, r)` complex `Y` with unit rows (Burer-Monteiro).

    Stops at a stationary point (`GRADIENT_TOLERANCE`), or with `settled` once the cost
    gained less than `SETTLED_GAIN` of itself over `SETTLED_WINDOW` iterations (enough to
    tell which basin the minimum is in; the polish does the rest).

    Riemannian gradient descent with Barzilai-Borwein steps (non-monotone, as BB needs),
    retraction by row normalisation; a step that raises the cost more than
    `NONMONOTONE_SLACK` above the best is undone and the step length cut tenfold.
    Returns the best `Y` met, its cost and the iterations taken.
    """
    y = _normalised_rows(np.asarray(y, dtype=np.complex128).reshape(q.num_keyframes, -1))
    qy = q.apply(y)
    cost = float(np.real(np.vdot(y, qy)))
    grad = _tangent(y, 2.0 * qy)
    best_y, best_cost = y, cost
    step = 1.0 / max(float(np.abs(q.headings.diagonal()).max()), 1e-300)
    iterations = 0
    history = [best_cost]
    while iterations < max_iterations:
        if np.linalg.norm(grad) <= GRADIENT_TOLERANCE * max(abs(best_cost), 1e-300):
            break
        history.append(best_cost)
        if (
            settled
            and len(history) > SETTLED_WINDOW
            and history[-SETTLED_WINDOW - 1] - best_cost < SETTLED_GAIN * abs(best_cost)
        ):
            break
        iterations += 1
        y_new = _normalised_rows(y - step * grad)
        qy_new = q.apply(y_new)
        cost_new = float(np.real(np.vdot(y_new, qy_new)))
        if cost_new > best_cost + NONMONOTONE_SLACK * abs(best_cost):  # overshot: back, shorter
            y, step = best_y, step * 0.1
            grad = _tangent(y, 2.0 * q.apply(y))
            continue
        grad_new = _tangent(y_new, 2.0 * qy_new)
        s, g = (y_new - y).ravel(), (grad_new - grad).ravel()
        curvature = float(np.real(np.vdot(s, g)))
        step = float(np.real(np.vdot(s, s))) / curvature if curvature > 0 else 2.0 * step
        y, grad = y_new, grad_new
        if cost_new < best_cost:
            best_y, best_cost = y, cost_new
    return best_y, best_cost, iterations


def multipliers_of(q: HeadingQuadratic, y: NDArray[np.complex128]) -> NDArray[np.float64]:
    """`λ_i = Re(y_iᴴ (QY)_i)`: the Lagrange multipliers of the unit-row constraints."""
    return np.real(np.sum(y.conj() * q.apply(y), axis=1))


def certificate_margin(q: HeadingQuadratic, multipliers: NDArray[np.float64]) -> float:
    """The margin of the positive-semidefinite test: `CERTIFICATE_TOLERANCE` of the largest
    multiplier, plus `ROUND_OFF_MARGIN` of the largest heading weight at a keyframe (at zero
    residual every multiplier is 0, and the normal matrix's round-off scales with its
    entries)."""
    return float(
        CERTIFICATE_TOLERANCE * np.abs(multipliers).max()
        + ROUND_OFF_MARGIN * np.abs(q.headings.diagonal()).max()
    )


def is_certified(q: HeadingQuadratic, multipliers: NDArray[np.float64], margin: float) -> bool:
    """Whether `S + margin·I ⪰ 0`, by a sparse Cholesky factorisation, exactly.

    Sound at any unit `x` whose multipliers these are (weak duality): for every unit `z`,
    `zᴴ Q z ≥ Σ λ_i − margin·N = xᴴ Q x − margin·N`, so `x` is then the proxy's global
    minimum to within `margin·N`. It passes only near a stationary point.

    `S` is the Schur complement of the translations in the sparse normal matrix with
    `diag(λ)` taken off its heading block (the translation block is positive definite), so
    `S` is positive semidefinite exactly when that sparse matrix is (Haynsworth): no dense
    `S`, no iterative eigen-solver that can miss the least eigenvalue.
    """
    n = q.num_keyframes
    shift = np.r_[np.zeros(n - 1), multipliers]
    shifted = (q.normal - sp.diags(shift) + margin * sp.identity(2 * n - 1)).tocsr()
    lower = sp.tril(shifted).tocoo()
    try:
        # Supernodal: cvxopt's simplicial complex factorisation fails on definite matrices.
        SparseCholesky(lower.row, lower.col, lower.data, 2 * n - 1, "certificate")
    except SolverError:
        return False
    return True


def least_eigenpair(
    q: HeadingQuadratic, y: NDArray[np.complex128]
) -> tuple[float, NDArray[np.complex128]]:
    """`S = Q − diag(λ)` at a rank-1 `Y`: its least eigenvalue and eigenvector, the gauge
    direction `Y` itself deflated."""
    multipliers = multipliers_of(q, y)
    n = q.num_keyframes
    gauge = y[:, 0] / np.linalg.norm(y[:, 0])  # S y = 0 at a stationary rank-1 y: deflated

    def real_form(v: NDArray[np.float64]) -> NDArray[np.float64]:
        # S on C^n as the real symmetric operator on R^2n (each eigenvalue twice): ARPACK's
        # real symmetric Lanczos, ~15x faster here than its complex non-Hermitian path.
        z = v[:n] + 1j * v[n:]
        z = z - gauge * np.vdot(gauge, z)
        out = q.apply(z) - multipliers * z
        out = out - gauge * np.vdot(gauge, out)
        return np.r_[out.real, out.imag]

    operator = spl.LinearOperator((2 * n, 2 * n), matvec=real_form, dtype=np.float64)
    start = np.cos(np.arange(2 * n) * 0.7)  # deterministic: eigsh's default start is random
    value, vector = spl.eigsh(
        operator, k=1, which="SA", tol=EIGEN_TOLERANCE, v0=start, maxiter=100 * n
    )
    return float(value[0]), vector[:n, 0] + 1j * vector[n:, 0]


@dataclass(frozen=True)
class CertificateReport:
    """What the check found (JSON-ready through `as_dict`)."""

    least_eigenvalue: float | None  # computed only when the certificate fails
    scale: float
    certified: bool
    descent_iterations: int  # of the escape's rank-2 descent (0 without one)
    escape_cost: float | None = None  # the rank-2 relaxation's minimum, if it escaped

    def as_dict(self) -> dict:
        return {
            "least_eigenvalue": self.least_eigenvalue,
            "scale": self.scale,
            "certified": self.certified,
            "descent_iterations": self.descent_iterations,
            "escape_cost": self.escape_cost,
        }


def escape_start(
    graph: PoseGraph, poses: NDArray[np.float64], escape_iterations: int = MAX_DESCENT_ITERATIONS
) -> tuple[NDArray[np.float64] | None, CertificateReport]:
    """Check `(N, 3)` poses with the proxy's certificate; when it fails, a start elsewhere.

    Returns `(poses, report)`: the start (in the frame of `poses`' keyframe 0), or None when
    the proxy's minimum near `poses` is certified global.
    """
    q = HeadingQuadratic.of(graph)
    x = stationary_point(q, poses)
    multipliers = multipliers_of(q, x)
    scale = float(np.abs(multipliers).max())
    if is_certified(q, multipliers, certificate_margin(q, multipliers)):
        return None, CertificateReport(None, scale, True, 0)
    least, direction = least_eigenpair(q, x)
    # Lift to rank 2 along the negative curvature; the longest trial step that lowers the cost.
    base = q.cost(x)
    lifted = None
    for size in np.sqrt(graph.num_nodes) * 10.0 ** -np.arange(4):
        trial = _normalised_rows(np.column_stack([x[:, 0], size * direction]))
        if q.cost(trial) < base:
            lifted = trial
            break
    if lifted is None:  # the curvature is too slight to step along: nothing to escape to
        return None, CertificateReport(least, scale, False, 0)
    y, cost, iterations = descend(q, lifted, escape_iterations, settled=True)
    # Round: the rows' principal direction, each row's component on it, made unit.
    _, vectors = np.linalg.eigh(y.conj().T @ y)
    x_round = y @ vectors[:, -1]
    x_round = x_round / np.abs(x_round)
    # Into the frame of the given keyframe 0.
    turn = np.exp(1j * poses[0, 2]) / x_round[0]
    x_round = x_round * turn
    p = q.positions(x_round) + (poses[0, 0] + 1j * poses[0, 1])
    start = np.column_stack([p.real, p.imag, np.angle(x_round)])
    return start, CertificateReport(least, scale, False, iterations, cost)
