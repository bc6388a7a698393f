"""The incremental linear estimate (`refine="linear"`): headings, then positions.

The batch's linear stages (DESIGN.md, "Beyond the seed") are two sparse least-squares
problems on graph Laplacians: headings `θ_k - θ_i = θ_ik + 2π n_ik`, then positions
`p_k - p_i = R(θ_i) t_ik`. They depend on the seed only through the unwrapping integers
`n_ik`: online, `n_ik` is read off the current estimate when the constraint arrives and
checked after the solve that includes it (a residual beyond π is re-unwrapped and solved
again).

Each Laplacian is solved on a factor that is *grown*, never rebuilt per keyframe
(`linslam.online.growing`): a keyframe attached only by its odometry hangs off the factor
as a pendant chain, which leaves every earlier solution exact, so its pose follows by
propagation in O(1) without any solve; every other constraint is a low-rank (Woodbury)
term; after `max_extra` of them the factor is rebuilt (amortised). When the position
weights are one multiple of the heading weights (isotropic information, as city10000),
the two Laplacians are proportional and the heading factor serves both.

With anisotropic translation information the position weights `W_e = R Λ_e Rᵀ` rotate
with the headings (R by θ_i + θ_ik, where g2o's error lives). *Complex weights*:
`W_e = μ_e I + [[Re z_e, Im z_e], [Im z_e, -Re z_e]]` with `μ_e` fixed and
`z_e = e^{2iθ_i} κ_e`, so rotating every weight is one complex product. The solver keeps
*lagged* weights `W̃_e` (those at arrival, at the last refresh, or as last corrected), for
which the grown factor is exact. At the lagged solution `x̃`, with residuals `r_e`, the
position objective `f` exceeds its exact minimum by at most `δ(x̃) + δ(x*) ≈ 2 δ(x̃)`,
`δ(x) = Σ_e |r_eᵀ (W_e - W̃_e) r_e|`. This bound is computed at every solve (O(m)); when it
exceeds `lag_tolerance · f`, the constraints contributing most are brought to the current
weights (at most `correction_max` low-rank corrections on the kept factor, else every
weight is refreshed) and the positions re-solved. `exact` estimates polish with conjugate
gradients on the current weights, preconditioned by the grown factor, to round-off.
Between full solves closures may wait (`DEFER_TOLERANCE`); when they exceed that budget, a
*local solve* first solves only the newest keyframes and the places their closures return to,
every other keyframe held (`linslam.online.window`), kept while the estimate's χ² stays
within the same budget of the last full solve's.
What was measured to choose this, and the defaults: docs/decisions.md ("Online back-end",
"Online stream").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.cost import chi2
from linslam.online.arrivals import Arrivals
from linslam.online.growing import GrowingLaplacian
from linslam.online.incidence import Incidence, union_of_ranges
from linslam.online.pcg import preconditioned_cg
from linslam.online.window import WindowSystem
from linslam.pose_system import PosePattern, PositionPattern
from linslam.refine import joint_heading_correction, linear_positions, poses_from
from linslam.rows import Rows
from linslam.se2 import wrap_angle
from linslam.unwrapping import turns_from

#: A refresh of every anisotropic weight with at most this many low-rank terms: numeric
#: refactorisation on the old symbolic analysis and recomputed columns; with more, a full
#: rebuild is cheaper.
REWEIGHT_MAX_EXTRA = 3
#: At most this many lagging constraints are corrected one by one (low-rank terms on the
#: kept factor); with more, every weight is refreshed.
CORRECTION_MAX = 8
#: Absolute slack of the lag test (χ² units): noise-free graphs have f ≈ 0 at any lag.
LAG_FLOOR = 1e-12
#: PCG tolerance of an `exact` estimate: relative preconditioned residual at round-off.
EXACT_TOLERANCE = 1e-13
#: PCG iterations at most for an `exact` estimate (warm-started, it needs a handful).
EXACT_MAX_ITERATIONS = 200
TWO_PI = 2.0 * math.pi
#: The joint heading correction is recomputed once the constraints that arrived since the
#: last one reach this fraction of those it saw (else the last correction is carried): its
#: solve is O(m), so its cost per arriving constraint stays bounded (1/fraction constraint-
#: sized solves) at any graph size, while graphs under 1/fraction constraints get it at
#: every solve. The `exact` estimate always recomputes it.
JOINT_GROWTH = 0.02
#: A closure may wait for the next solve (the estimate is then the one of the graph without
#: the closures waiting) while the χ² those closures have at the estimate is at most this
#: fraction of the estimate's χ² on the constraints it solved: the estimate's χ² on the graph
#: so far is then at most (1 + fraction) times its χ² on the graph it solved, whose optimum
#: is no larger than the graph so far's (adding constraints never lowers the minimum).
DEFER_TOLERANCE = 0.1
#: Intermediate estimates with more closures pending than `FOLD_MAX` may be solved by
#: conjugate gradients on every constraint, preconditioned by the grown factor without those
#: closures, until each stage's least-squares objective is certified within this fraction of
#: its minimum (`IncrementalLinear._bounded`), instead of a factor solve per pending closure.
#: Off by default: up to 3·10^4 keyframes it measured no faster (docs/decisions.md).
SOLVE_TOLERANCE = 0.0
#: Pending closures up to this many are folded into the factor exactly (one column each: as
#: cheap as an iteration of conjugate gradients).
FOLD_MAX = 12
BOUNDED_MAX_ITERATIONS = 10
#: A local solve (`IncrementalLinear._solve_local`) is kept when the estimate's χ² excess
#: over the last exact solve's is at most this share of the `defer_tolerance` budget: the
#: rest is left for closures to wait in, else the next keyframe would ask for another.
LOCAL_SHARE = 0.5


@dataclass
class OnlineStats:
    """Counters of the work done: solves, factor rebuilds, PCG iterations."""

    solves: int = 0
    propagations: int = 0
    heading_rebuilds: int = 0
    position_rebuilds: int = 0
    pcg_iterations: int = 0
    rewraps: int = 0
    position_reweights: int = 0
    position_corrections: int = 0
    #: Joint heading corrections (one linear solve over positions and heading corrections),
    #: and repairs of the integers they proposed that lowered χ².
    joint_corrections: int = 0
    joint_repairs: int = 0
    #: The lag's bound on the position objective's excess (fraction): last solve, and worst.
    last_lag_bound: float = 0.0
    max_lag_bound: float = 0.0
    #: Estimates given without a solve although closures had arrived (they wait for the next
    #: solve, `DEFER_TOLERANCE`), and the worst bound of such an estimate's χ² excess over
    #: its χ² on the graph it solved (fraction).
    deferred: int = 0
    max_defer_bound: float = 0.0
    #: Stage solves certified by conjugate gradients (`SOLVE_TOLERANCE`), their iterations,
    #: those that were not (solved exactly instead), and the worst certified bound.
    bounded_solves: int = 0
    bounded_iterations: int = 0
    bounded_failures: int = 0
    max_solve_bound: float = 0.0
    #: Local solves kept (the newest keyframes solved with the older ones held,
    #: `IncrementalLinear._solve_local`), window solves tried (kept or not), the keyframes
    #: they solved in all, and local solves given up for a full solve.
    local_solves: int = 0
    local_windows: int = 0
    local_keyframes: int = 0
    local_failures: int = 0


class IncrementalLinear:
    """The linear stages over the arrivals, grown with them (module docstring).

    Args:
        arrivals: the keyframes and constraints (shared with the other stages).
        max_extra: low-rank terms beyond the chain before a factor is rebuilt.
        lag_tolerance, correction_max, reweight_max_extra: see `OnlineBackEnd`.
        joint_headings: correct the headings by the translations, as the batch's linear
            stage (`linslam.refine.joint_heading_correction`); False: the decoupled stages
            (headings, then positions).
        joint_growth: the correction is recomputed when the constraints since the last one
            reach this fraction of those it saw (`JOINT_GROWTH`); in between each keyframe
            keeps the correction it had (new keyframes their predecessor's). 0: at every
            solve, every estimate equal to the batch's linear stage.
        defer_tolerance: closures wait for a later solve while their χ² at the estimate is
            at most this fraction of the estimate's χ² on the graph it solved
            (`DEFER_TOLERANCE`); 0: every closure is solved at the next estimate.
        solve_tolerance: intermediate solves with many closures pending stop once each
            stage's objective is certified within this fraction of its minimum
            (`SOLVE_TOLERANCE`); 0: every solve exact.
        local_solves: when waiting closures exceed `defer_tolerance`, first solve only the
            newest keyframes with the older ones held (`_solve_local`), kept while the
            estimate's χ² stays within the budget; False: every such estimate a full solve.
    """

    def __init__(
        self,
        arrivals: Arrivals,
        max_extra: int,
        lag_tolerance: float,
        correction_max: int,
        reweight_max_extra: int,
        joint_headings: bool = True,
        joint_growth: float = JOINT_GROWTH,
        defer_tolerance: float = DEFER_TOLERANCE,
        solve_tolerance: float = SOLVE_TOLERANCE,
        local_solves: bool = True,
    ) -> None:
        self.joint_headings = joint_headings
        self.local_solves = local_solves
        self._chi2_e = Rows()  # per constraint: its χ² at the estimate (when defer > 0)
        self._since_edges = 0  # constraints at the last solve, full or local
        self._since_nodes = 0  # keyframes at the last solve, full or local
        self._local_index = np.zeros(0, dtype=np.intp)  # see `_window_index`
        self._incidence = Incidence()  # the constraints touching a local solve's region
        self.solve_tolerance = solve_tolerance
        self.defer_tolerance = defer_tolerance
        self._solved_chi2 = 0.0  # χ² of the last solve's estimate on the constraints it had
        self._deferred_chi2 = 0.0  # χ² at the estimate of the constraints since that solve
        self._changed_from = 0  # first keyframe whose pose changed since `changes` was called
        self._chi2_edges = 0  # constraints `_solved_chi2` is over
        self._joint_fresh = False  # the last solve recomputed the joint correction
        self._joint_chi2: float | None = None  # χ² per constraint right after that solve
        self.joint_growth = joint_growth
        self._correction = Rows()  # per keyframe: corrected minus least-squares heading
        self._joint_edges = 0  # constraints the last correction saw
        self.lag_tolerance = lag_tolerance
        self.correction_max = correction_max
        self.reweight_max_extra = reweight_max_extra
        self.stats = OnlineStats()
        self._arrivals = arrivals
        # The shared buffers, under the names the solver code reads them by.
        self._ei, self._ek, self._T = arrivals.ei, arrivals.ek, arrivals.T
        self._chain_edge = arrivals.chain_edge
        # Keyframes.
        self._theta = Rows()  # continuous headings of the current estimate
        self._xy = Rows((2,))
        self._b_theta = Rows()  # heading right-hand side, kept up to date
        # Constraints.
        self._w_theta = Rows()  # heading precision 1/Σθθ
        self._lam = Rows((2, 2))  # translation information inv(Σ_tt)
        self._turns = Rows()
        # Solvers.
        self._isotropic = True
        self._ratio: float | None = 0.0  # position/heading weight ratio while it is one number
        self._t_c = Rows(dtype=np.complex128)  # translations as complex numbers
        self._measured = Rows((4,))  # R_ikᵀ t_ik and cos, sin θ_ik, for `_total_chi2`
        self._headings = GrowingLaplacian(1, "online heading", max_extra)
        self._positions = GrowingLaplacian(1, "online position", max_extra)
        self._max_extra = max_extra
        self._solved_edges = 0  # constraints included in the current estimate
        self._solved_nodes = 0  # keyframes at the last solve
        self._dirty = False  # a constraint beyond the chain is not in the estimate yet
        self._positions_stale = False  # the position factor needs rebuilding
        self._exact = True  # the estimate is the least-squares solution to round-off
        # Anisotropic translation weights as (μ, z), see `add_weights`: μ never changes.
        self._mu = Rows()
        self._kappa = Rows(dtype=np.complex128)
        self._z_lag = Rows(dtype=np.complex128)  # the weight the solver uses
        self._z_base = Rows(dtype=np.complex128)  # the weight inside M (if it is there)
        self._in_factor = Rows(dtype=bool)  # in M (factor or pendant chain), not a term
        self._term = Rows(dtype=np.intp)  # its low-rank term (or correction), else -1
        self._poses = np.zeros((64, 3))  # the last estimate, wrapped, first rows valid
        self._poses_valid = 0

    def gps_weights(self) -> tuple[NDArray, NDArray, NDArray]:
        """Heading precisions and translation information `(μ, κ)` of every constraint, for
        the GPS stages (`linslam.online.gps`)."""
        return self._w_theta.view, self._mu.view, self._kappa.view

    # --- arrivals --------------------------------------------------------------------------

    def add_first_keyframe(self) -> None:
        """Keyframe 0, at the origin (the anchor)."""
        self._theta.append(0.0)
        self._correction.append(0.0)
        self._xy.append((0.0, 0.0))
        self._b_theta.append(0.0)
        self._headings.add_node(np.ones((1, 1)))
        self._positions.add_node(np.eye(self._positions.d))

    def turns_of(self, i: int, k: int, T) -> float:
        """The unwrapping integer of a new constraint, read off the current headings."""
        theta = self._theta.data
        return float(round((theta[k] - theta[i] - T[2]) / TWO_PI))

    def add_weights(self, e: int, T, cov: NDArray, turns: float) -> None:
        """The weights of constraint `e`, which just arrived, from its covariance (scalar
        arithmetic on Python floats: one constraint's handful of numbers costs less so than
        as arrays)."""
        (a, b, _), (_, d, _), (_, _, var_theta) = cov.tolist()
        tx, ty, tt = T.tolist() if isinstance(T, np.ndarray) else (T[0], T[1], T[2])
        self._w_theta.append(1.0 / var_theta)
        det = a * d - b * b
        l00, l01, l11 = d / det, -b / det, a / det
        self._lam.append(((l00, l01), (l01, l11)))
        # R(φ) Λ R(φ)ᵀ = μ I + [[Re z, Im z], [Im z, -Re z]] with z = e^{2iφ}(α + iβ): with
        # φ = θ_i + θ_ik, z = e^{2iθ_i} κ (module docstring, "complex weights").
        self._mu.append(0.5 * (l00 + l11))
        self._kappa.append(
            complex(0.5 * (l00 - l11), l01) * complex(math.cos(2 * tt), math.sin(2 * tt))
        )
        self._turns.append(turns)
        self._chi2_e.append(0.0)  # an odometry constraint is met exactly by composition
        self._t_c.append(complex(tx, ty))
        cm, sm = math.cos(tt), math.sin(tt)
        self._measured.append((cm * tx + sm * ty, cm * ty - sm * tx, cm, sm))
        if self._ratio is not None:
            ratio = l00 * var_theta  # position weight / heading weight
            if self._ratio == 0.0:
                self._ratio = ratio
            elif abs(ratio - self._ratio) > 1e-12 * self._ratio:
                self._ratio = None
                self._positions_stale = True  # its own factor from now on
        if self._isotropic and (abs(l00 - l11) > 1e-12 * l00 or abs(l01) > 1e-12 * l00):
            self._isotropic = False
            self._positions_stale = True  # switch to 2x2 blocks and PCG

    def add_keyframe(self, e: int, T_prev_new) -> None:
        """A keyframe attached by its odometry constraint `e`: its pose follows its
        predecessor's by composition (exact while it hangs off the factor as a pendant)."""
        prev = self._theta.n - 1
        theta_prev = float(self._theta.data[prev])
        c, s = math.cos(theta_prev), math.sin(theta_prev)
        x_prev, y_prev = self._xy.data[prev]
        tx, ty = float(T_prev_new[0]), float(T_prev_new[1])
        self._theta.append(theta_prev + T_prev_new[2])
        self._correction.append(self._correction.data[prev])  # a pendant: δ_k = δ_i
        self._xy.append((x_prev + c * tx - s * ty, y_prev + s * tx + c * ty))
        self._b_theta.append(0.0)
        self._add_heading_rows(e)
        self._headings.add_node(1.0 / self._w_theta.data[e])
        self._positions.add_node(self._position_winv(e, in_factor=True))

    def add_constraint(self, e: int, i: int, k: int) -> None:
        """Constraint `e` between known keyframes: a low-rank term in both stages."""
        value = self._edge_chi2(e, i, k)
        self._chi2_e.data[e] = value
        self._deferred_chi2 += value
        self._add_heading_rows(e)
        self._headings.add_extra(i, k, 1.0 / self._w_theta.data[e])
        term = self._positions.add_extra(i, k, self._position_winv(e, in_factor=False), e)
        self._term.data[e] = term
        self._dirty = True

    def _edge_chi2(self, e: int, i: int, k: int) -> float:
        """g2o χ² of constraint `e` at the current estimate, by scalar arithmetic:
        `R_ikᵀ (R_iᵀ (p_k - p_i) - t_ik)` and `θ_k - θ_i - θ_ik`, weighted by its information."""
        theta, xy = self._theta.data, self._xy.data
        c, s = math.cos(theta[i]), math.sin(theta[i])
        dx, dy = float(xy[k, 0] - xy[i, 0]), float(xy[k, 1] - xy[i, 1])
        tx, ty, tt = self._T.data[e].tolist()
        ux, uy = c * dx + s * dy - tx, -s * dx + c * dy - ty
        cm, sm = math.cos(tt), math.sin(tt)
        err = (cm * ux + sm * uy, -sm * ux + cm * uy, wrap_angle(float(theta[k] - theta[i] - tt)))
        info = self._arrivals.info.data[e]
        return float(sum(err[a] * info[a, b] * err[b] for a in range(3) for b in range(3)))

    def _add_heading_rows(self, e: int) -> None:
        i, k = self._ei.data[e], self._ek.data[e]
        value = self._w_theta.data[e] * (self._T.data[e, 2] + TWO_PI * self._turns.data[e])
        self._b_theta.data[k] += value
        self._b_theta.data[i] -= value

    def _position_winv(self, e: int, in_factor: bool) -> NDArray:
        """Inverse weight of constraint `e` for the position solver (records the lagged W).

        `in_factor`: the weight enters `M` (an odometry edge of the pendant chain), not a
        low-rank term of its own.
        """
        theta_i = self._theta.data[self._ei.data[e]]
        z = complex(math.cos(2 * theta_i), math.sin(2 * theta_i)) * self._kappa.data[e]
        self._in_factor.append(in_factor)
        self._term.append(-1)
        self._z_lag.append(z)
        self._z_base.append(z)
        mu = float(self._mu.data[e])
        if self._isotropic or self._positions.d == 1:
            return 1.0 / mu  # z = 0 (reset by the d = 2 rebuild if that comes)
        return _inverse_weight_block(mu, z)

    # --- the estimate ----------------------------------------------------------------------

    def estimate(self, exact: bool = False) -> NDArray[np.float64]:
        """`(N, 3)` poses of every keyframe so far (`OnlineBackEnd.estimate`, no GPS)."""
        n = self._update(exact)
        return self._poses[:n].copy()

    def changes(self, exact: bool = False) -> tuple[int, NDArray[np.float64]]:
        """`(first, poses)`: the estimate of keyframes `first..N-1`, those whose pose changed
        since the last call (every keyframe after a solve, else the new ones); O(changes)."""
        n = self._update(exact)
        first, self._changed_from = self._changed_from, n
        return first, self._poses[first:n].copy()

    def waiting(self) -> NDArray[np.intp]:
        """The constraints not in the current estimate (closures waiting for the next solve,
        `DEFER_TOLERANCE`): arrival numbers, ascending."""
        if not self._dirty:
            return np.zeros(0, dtype=np.intp)
        m, n = self._arrivals.num_constraints, self._arrivals.num_keyframes
        since = np.arange(self._since_edges, m)
        chain = self._chain_edge.data[self._since_nodes : n]  # in it by propagation
        return since[~np.isin(since, chain)]

    def _deferrable(self) -> bool:
        """Whether the closures since the last solve may wait (`DEFER_TOLERANCE`)."""
        if self.defer_tolerance == 0.0 or self._positions_stale or not self._dirty:
            return False
        return self._deferred_chi2 <= self.defer_tolerance * self._solved_chi2

    def _local_due(self) -> bool:
        """Whether a local solve may stand in for the full one that is due: closures wait
        beyond the budget, and the last full solve set a χ² to measure against."""
        return (
            self.local_solves and self._dirty and self.defer_tolerance > 0.0
            and not self._positions_stale and self._solved_chi2 > 0.0
        )  # fmt: skip

    def _solve_local(self) -> bool:
        """Solve the newest keyframes and the places their closures return to, every other
        keyframe held (`linslam.online.window`); True when that estimate is kept.

        The region: the keyframes since the last solve (full or local) and from the newer
        end of every closure since, twice that many back along the chain, and as many
        around each older end of the closures that touch it. Both stages (headings, then
        positions with the current weights, the carried joint correction added) are solved
        on it. The estimate is kept when its χ² on the whole graph exceeds the last full
        solve's by at most `LOCAL_SHARE` of the `defer_tolerance` budget (the χ² of every
        constraint touching the region is recomputed; the others' is unchanged): the same
        bound as a waiting estimate's, `χ² ≤ (1 + defer_tolerance) χ²_solved`. Else the
        region is doubled while all the regions' constraints together stay under half the
        graph's and the last doubling lowered the excess by at least the gap left (counts
        and χ², not a clock: the same stream gives the same estimates on any machine), then
        the full solve is left to do.
        """
        n, m = self._arrivals.num_keyframes, self._arrivals.num_constraints
        ei, ek = self._ei.view, self._ek.view
        start = self._since_nodes
        if m > self._since_edges:
            start = min(
                start, int(np.maximum(ei[self._since_edges :], ek[self._since_edges :]).min())
            )
        reach = n - start
        budget = LOCAL_SHARE * self.defer_tolerance * self._solved_chi2
        spent = 0  # constraints assembled by the tries so far
        previous = math.inf  # the last try's excess (none yet: the first doubling is tried)
        while True:
            # Everything here is of the region's size (`Incidence`), not the graph's.
            lo = max(1, n - 2 * reach)
            touching = self._incidence.touching(ei, ek, n, np.arange(lo, n))
            # The places the region's closures return to, `reach` keyframes either side.
            old = np.concatenate([ei[touching], ek[touching]])
            old = old[(old < lo) & (old > 0)]
            nodes = union_of_ranges(
                np.concatenate([[lo], np.maximum(old - reach, 1)]),
                np.concatenate([[n], np.minimum(old + reach + 1, n)]),
            )
            edges = self._incidence.touching(ei, ek, n, nodes)
            excess = self._window_estimate(nodes, n, edges, budget)
            spent += len(edges)
            self.stats.local_windows += 1
            self.stats.local_keyframes += len(nodes)
            if excess <= budget:
                self._since_edges, self._since_nodes = m, n
                first = int(nodes[0])
                self._poses_valid = min(self._poses_valid, first)
                self._changed_from = min(self._changed_from, first)
                return True
            # Twice the reach costs about twice as much (4x the window's keyframes at most);
            # tried while all the tries together assemble under half the graph's constraints
            # (a window's solve costs about its constraints' share of a full one), and while
            # the last doubling lowered the excess by at least the gap left: the next one,
            # over twice the region, is then expected to close it. A doubling that gains
            # less meets the floor of the constraints' own noise since the full solve,
            # which no region removes (measured: docs/decisions.md).
            gain, gap = previous - excess, excess - budget
            previous = excess
            reach *= 2
            if lo == 1 or spent + 2 * len(edges) > 0.5 * m or gain < gap:
                self.stats.local_failures += 1
                return False

    def _window_estimate(self, nodes: NDArray, n: int, edges: NDArray, budget: float) -> float:
        """Both stages on the keyframes `nodes` (`_solve_local`); returns the estimate's χ²
        excess over the last full solve (inf: an integer to re-unwrap), and writes the
        estimate if that stays within `budget`. Only the constraints touching the window
        are read (their ends' values gathered)."""
        ei, ek = self._ei.data[edges], self._ek.data[edges]
        local = self._window_index(n)
        local[nodes] = np.arange(len(nodes))
        a, b = local[ei], local[ek]
        local[nodes] = -1  # left all -1 for the next window
        free_a, free_b = a >= 0, b >= 0
        theta, correction = self._theta.data, self._correction.data
        # Headings: the least-squares part (the estimate minus the carried correction).
        w = self._w_theta.data[edges]
        d_theta = self._T.data[edges, 2] + TWO_PI * self._turns.data[edges]
        ls_i, ls_k = theta[ei] - correction[ei], theta[ek] - correction[ek]
        headings = WindowSystem(len(nodes), a, b, w[:, None, None], "online heading (window)")
        new_ls = headings.solve(d_theta[:, None, None], ls_i[:, None, None], ls_k[:, None, None])[
            :, 0, 0
        ]
        ls_i = np.where(free_a, new_ls[a], ls_i)
        ls_k = np.where(free_b, new_ls[b], ls_k)
        if np.abs(ls_k - ls_i - d_theta).max() > math.pi:
            return math.inf  # an integer to re-unwrap: the full solve does it
        new_theta = new_ls + correction[nodes]
        theta_i = np.where(free_a, new_theta[a], theta[ei])
        theta_k = np.where(free_b, new_theta[b], theta[ek])
        # Positions given those headings, with the current weights.
        rotation = np.exp(1j * theta_i)
        d_xy = rotation * self._t_c.data[edges]
        xy = self._xy.data
        target = np.stack([d_xy.real, d_xy.imag], -1)
        shape = (-1, 1, 2)  # isotropic: one scalar Laplacian, x and y as two right-hand sides
        if self._isotropic and self._ratio is not None:
            # Position weights a multiple of the heading weights: the same minimiser, so
            # the heading factor serves the positions too (as in `_solve`).
            positions = headings
        elif self._isotropic:
            W = self._lam.data[edges, 0, 0][:, None, None]
            positions = WindowSystem(len(nodes), a, b, W, "online position (window)")
        else:
            W = _weight_blocks(self._mu.data[edges], rotation * rotation * self._kappa.data[edges])
            positions = WindowSystem(len(nodes), a, b, W, "online position (window)")
            shape = (-1, 2, 1)
        new_xy = positions.solve(
            target.reshape(shape), xy[ei].reshape(shape), xy[ek].reshape(shape)
        ).reshape(-1, 2)
        p_i = np.where(free_a[:, None], new_xy[a], xy[ei])
        p_k = np.where(free_b[:, None], new_xy[b], xy[ek])
        chi2_new = self._chi2_of(
            edges, theta_i, theta_k, p_k[:, 0] - p_i[:, 0], p_k[:, 1] - p_i[:, 1]
        )
        excess = self._deferred_chi2 - float(self._chi2_e.data[edges].sum()) + float(chi2_new.sum())
        if excess > budget:
            return excess
        self._chi2_e.data[edges] = chi2_new
        self._deferred_chi2 = excess
        self._theta.data[nodes] = new_theta
        self._xy.data[nodes] = new_xy
        self._exact = False
        return excess

    def _window_index(self, n: int) -> NDArray:
        """A keyframe -> window index map of at least `n` entries, all -1 (kept between
        windows, so a window costs nothing of the graph's size to index)."""
        if len(self._local_index) < n:
            self._local_index = np.full(2 * n, -1, dtype=np.intp)
        return self._local_index

    def _update(self, exact: bool) -> int:
        """Bring `_poses` to the current estimate (a solve only when one is due); returns N."""
        n = self._arrivals.num_keyframes
        solved = False
        if not exact and self._deferrable():
            self.stats.deferred += 1
            self.stats.propagations += 1
            ratio = self._deferred_chi2 / self._solved_chi2 if self._solved_chi2 > 0 else 0.0
            self.stats.max_defer_bound = max(self.stats.max_defer_bound, ratio)
        elif not exact and self._local_due() and self._solve_local():
            self.stats.local_solves += 1
            ratio = self._deferred_chi2 / self._solved_chi2
            self.stats.max_defer_bound = max(self.stats.max_defer_bound, ratio)
        elif self._dirty or self._positions_stale or (exact and not self._exact):
            self._solve(exact)
            self._poses_valid = 0
            self._changed_from = 0
            solved = True
        else:
            self.stats.propagations += 1
        # Rows of unchanged keyframes are kept: after a propagation only the new one is new.
        poses, first = self._poses, self._poses_valid
        if len(poses) < n:
            poses = np.zeros((2 * n, 3))
            poses[:first] = self._poses[:first]
            self._poses = poses
        poses[first:n, :2] = self._xy.data[first:n]
        if first == n - 1:  # a propagation: one heading, scalar arithmetic
            poses[first, 2] = wrap_angle(float(self._theta.data[first]))
        else:
            poses[first:n, 2] = wrap_angle(self._theta.data[first:n])
        self._poses_valid = n
        if solved:  # the χ² that closures waiting for the next solve are measured against
            self._solved_chi2 = self._total_chi2(poses[:n])
            self._chi2_edges = self._arrivals.num_constraints
            self._deferred_chi2 = 0.0
            if self._joint_fresh:
                self._joint_chi2 = self._solved_chi2 / max(self._chi2_edges, 1)
                self._joint_fresh = False
        return n

    def _total_chi2(self, poses: NDArray) -> float:
        """g2o χ² of `poses` on every constraint so far (O(M), once per solve), each
        constraint's kept in `_chi2_e` (local solves update them)."""
        if self.defer_tolerance == 0.0:
            return 0.0  # nothing waits: not needed
        m = self._ei.n
        theta = poses[:, 2]
        ei, ek = self._ei.view, self._ek.view
        per_edge = self._chi2_of(
            slice(0, m), theta[ei], theta[ek], poses[ek, 0] - poses[ei, 0],
            poses[ek, 1] - poses[ei, 1],
        )  # fmt: skip
        self._chi2_e.data[:m] = per_edge
        return float(per_edge.sum())

    def _chi2_of(self, edges, theta_i, theta_k, dx, dy) -> NDArray:
        """g2o χ² of the constraints `edges` (a slice or indices) given their ends' headings
        and position differences: the error `R(θ_i + θ_ik)ᵀ (p_k - p_i) - R_ikᵀ t_ik` and
        `wrap(θ_k - θ_i - θ_ik)`, with `R_ikᵀ t_ik` and `cos, sin θ_ik` kept per constraint
        since its arrival."""
        ax, ay, cm, sm = self._measured.data[edges].T
        ci, si = np.cos(theta_i), np.sin(theta_i)
        cf, sf = ci * cm - si * sm, si * cm + ci * sm
        err = np.empty((3, len(ax)))
        err[0] = cf * dx + sf * dy - ax
        err[1] = cf * dy - sf * dx - ay
        err[2] = wrap_angle(theta_k - theta_i - self._T.data[edges, 2])
        # Σ eᵀ Ω e by elementwise products (no BLAS: multithreaded dot products stall on a
        # shared machine, see linslam.online.growing).
        info = self._arrivals.info.data[edges].reshape(-1, 9)
        weighted = info[:, 0:3] * err[0][:, None] + info[:, 3:6] * err[1][:, None]
        weighted += info[:, 6:9] * err[2][:, None]
        return (weighted * err.T).sum(axis=1)

    def _solve(self, exact: bool = False) -> None:
        n, m = self._arrivals.num_keyframes, self._arrivals.num_constraints
        self.stats.solves += 1
        ei, ek = self._ei.view, self._ek.view
        chain = self._chain_edge.data[1:n]
        # With many closures pending, an intermediate estimate is solved by conjugate
        # gradients to a certified bound (`SOLVE_TOLERANCE`), not exactly.
        bounded = (
            not exact and self.solve_tolerance > 0.0 and self._isotropic
            and not self._positions_stale and self._headings.pending > FOLD_MAX
        )  # fmt: skip
        theta = None
        if bounded:
            theta_ls = self._theta.data[:n] - self._correction.data[:n]  # the last solve's
            w = self._w_theta.data[:m]
            d = (self._T.data[:m, 2] + TWO_PI * self._turns.data[:m])[:, None]
            theta = self._bounded(self._headings, w, d, self._b_theta.data[:n, None], theta_ls)
            bounded = theta is not None
            theta = None if theta is None else theta[:, 0]
        if theta is None:
            if self._headings.needs_rebuild():
                self._rebuild_headings()
            theta = self._solve_headings(n)
        # Unwrapping check of the constraints that just entered (the rest were checked before).
        T, turns = self._T.data, self._turns.data
        for _ in range(3):
            bad = [
                e
                for e in range(self._solved_edges, m)  # a few: plain Python is quicker here
                if abs(theta[ek[e]] - theta[ei[e]] - T[e, 2] - TWO_PI * turns[e]) > math.pi
            ]
            if not bad:
                break
            self.stats.rewraps += len(bad)
            for e in bad:
                self._add_heading_rows_delta(e, -1.0)
                r = theta[ek[e]] - theta[ei[e]] - self._T.data[e, 2]
                self._turns.data[e] = round(r / TWO_PI)
                self._add_heading_rows_delta(e, 1.0)
            theta = self._solve_headings(n)
        carried = False
        if self.joint_headings and n > 1:
            if exact or self._joint_due(m):
                corrected = self._joint_headings(n, theta)
                self._correction.data[:n] = corrected - theta
                self._joint_edges = m
                self._joint_fresh = True
                theta = corrected
            else:  # the last correction carried (JOINT_GROWTH)
                theta = theta + self._correction.data[:n]
                carried = True
        self._theta.data[:n] = theta

        # Positions given the headings: expected offsets R(θ_i) t_ik, one rotation per keyframe.
        # e^{iθ} per keyframe, from cos and sin (1.5x faster than the complex exponential).
        rotation = np.empty(n, dtype=np.complex128)
        rotation.real, rotation.imag = np.cos(theta), np.sin(theta)
        d_complex = rotation[ei] * self._t_c.view
        if self._isotropic and self._ratio is not None:
            # Position weights proportional to heading weights (city10000: Σθθ = Σxx / 2):
            # the same Laplacian up to the ratio, so the heading factor serves both.
            s = self._lam.data[:m, 0, 0]
            g = _scatter_complex(ei, ek, s * d_complex, n) / self._ratio
            xy = None
            if bounded:
                w = s / self._ratio
                xy = self._bounded(self._headings, w, _columns(d_complex), g, self._xy.data[:n])
            if xy is None:
                bounded = False
                if self._headings.needs_rebuild():
                    self._rebuild_headings()
                xy = self._headings.solve(g.reshape(n, 1, 2))[:, 0, :]
        elif self._isotropic:
            s = self._lam.data[:m, 0, 0]
            g = _scatter_complex(ei, ek, s * d_complex, n)
            xy = None
            if bounded and self._positions.pending > FOLD_MAX:
                xy = self._bounded(self._positions, s, _columns(d_complex), g, self._xy.data[:n])
            if xy is None:
                bounded = False
                if self._positions_stale or self._positions.needs_rebuild():
                    self._rebuild_positions(chain)
                xy = self._positions.solve(g.reshape(n, 1, 2))[:, 0, :]
        else:
            xy = self._lagged_positions(n, chain, rotation, d_complex, exact)
        self._exact = (self._isotropic or exact) and not carried and not bounded
        self._xy.data[:n] = xy
        self._solved_edges = self._since_edges = m
        self._solved_nodes = self._since_nodes = n
        self._dirty = False

    def _bounded(self, laplacian, w, d, b, x0) -> NDArray | None:
        """Minimise `F(x) = Σ_e w_e |x_k - x_i - d_e|²` (node 0 at 0; `d`, `b` and `x0` with
        one column per coordinate) by conjugate gradients from `x0`, preconditioned by the
        grown factor without its pending closures (`GrowingLaplacian.solve(fold=False)`,
        `A₀ ⪯ A`), until `F(x)` is certified within `solve_tolerance` of its minimum:
        `F(x) - min F = rᵀ A⁻¹ r ≤ rᵀ A₀⁻¹ r`, which conjugate gradients computes anyway.
        Returns None when `BOUNDED_MAX_ITERATIONS` do not certify it (the factor is stale:
        the caller folds the closures in or rebuilds)."""
        n, c = len(b), d.shape[1]
        ei, ek = self._ei.view, self._ek.view
        c0 = float((w[:, None] * d * d).sum())
        b = np.array(b, dtype=np.float64).reshape(n, c)
        b[0] = 0.0

        def apply(x: NDArray) -> NDArray:
            diff = w[:, None] * (x[ek] - x[ei])
            out = np.empty((n, c))
            for j in range(c):
                out[:, j] = np.bincount(ek, diff[:, j], n) - np.bincount(ei, diff[:, j], n)
            out[0] = 0.0
            return out

        def precondition(r: NDArray) -> NDArray:
            return laplacian.solve(r.reshape(n, 1, c), fold=False)[:, 0, :]

        x = np.array(x0, dtype=np.float64).reshape(n, c)
        x[0] = 0.0
        r = b - apply(x)
        z = precondition(r)
        rz = float((r * z).sum())
        p = z
        limit = self.solve_tolerance / (1.0 + self.solve_tolerance)
        for iteration in range(BOUNDED_MAX_ITERATIONS + 1):
            F = c0 - float((b * x).sum()) - float((r * x).sum())
            if rz <= limit * F:
                self.stats.bounded_solves += 1
                self.stats.bounded_iterations += iteration
                bound = rz / (F - rz) if rz < F else 0.0
                self.stats.max_solve_bound = max(self.stats.max_solve_bound, bound)
                return x
            if iteration == BOUNDED_MAX_ITERATIONS:
                break
            Ap = apply(p)
            alpha = rz / float((p * Ap).sum())
            x = x + alpha * p
            r = r - alpha * Ap
            z = precondition(r)
            rz_new = float((r * z).sum())
            p = z + (rz_new / rz) * p
            rz = rz_new
        self.stats.bounded_failures += 1
        return None

    def _joint_due(self, m: int) -> bool:
        """Whether the joint correction is recomputed at this solve: once the constraints
        since the last one reach `joint_growth` of those it saw and, when estimates may lag
        (`defer_tolerance` > 0), only if the last solve's χ² per constraint rose by more than
        that tolerance above the one right after the last correction (a correction that still
        fits the graph as well is carried on: the χ² per constraint of an optimum stays about
        the graph's degrees of freedom per constraint, whatever its size)."""
        if m - self._joint_edges < self.joint_growth * self._joint_edges:
            return False
        if self.defer_tolerance == 0.0 or self.joint_growth == 0.0 or self._joint_chi2 is None:
            return True
        now = self._solved_chi2 / max(self._chi2_edges, 1)
        return now > (1.0 + self.defer_tolerance) * self._joint_chi2

    def _lagged_positions(
        self, n: int, chain: NDArray, rotation: NDArray, d: NDArray, exact: bool
    ) -> NDArray:
        """Positions with anisotropic information: solved with the lagged weights, whose
        effect on the objective is then bounded and, past `lag_tolerance`, corrected.

        With `r_e` the residuals at the lagged solution `x̃`, `W_e` the current weights and
        `ΔW_e = W_e - W̃_e` their lag, the objectives differ by at most
        `δ(x) = Σ |r_eᵀ ΔW_e r_e|`, so `f(x̃) - min f ≤ δ(x̃) + δ(x*) ≈ 2 δ(x̃)`. While
        `2 δ(x̃)` exceeds `lag_tolerance · f(x̃)`, the constraints contributing most to `δ`
        are corrected (at most `correction_max` low-rank corrections, twice at most, else
        every weight is refreshed, which leaves no lag) until `δ` is under a quarter of the
        tolerance, re-solving after each step.
        """
        ei, ek = self._ei.view, self._ek.view
        mu = self._mu.view
        z = self._current_z(rotation)  # the headings are fixed from here on
        if self._positions_stale or self._positions.needs_rebuild():
            self._rebuild_positions(chain, z)
        else:
            self._refresh_new_weights(z)
        corrections = 0
        while True:
            z_lag = self._z_lag.view
            g = _scatter_complex(ei, ek, mu * d + z_lag * np.conj(d), n)
            xy = np.ascontiguousarray(self._positions.solve(g.reshape(n, 2, 1))[:, :, 0])
            x = xy.view(np.complex128)[:, 0]
            r = x[ek] - x[ei] - d
            r2 = r * r
            lag = np.abs((np.conj(z - z_lag) * r2).real)
            f = float(np.dot(mu, r.real**2 + r.imag**2) + np.vdot(z, r2).real)
            bound = float(lag.sum())
            self.stats.last_lag_bound = 2.0 * bound / f if f > 0.0 else 0.0
            if 2.0 * bound <= self.lag_tolerance * f + LAG_FLOOR:
                break
            # The fewest constraints whose correction leaves δ under a quarter of the budget.
            order = np.argsort(-lag, kind="stable")
            remaining = bound - np.cumsum(lag[order])
            count = int(np.searchsorted(-remaining, -0.125 * self.lag_tolerance * f)) + 1
            room = self._positions.num_extra + count <= self._max_extra
            if corrections < 2 and count <= self.correction_max and room:
                corrections += 1
                self._correct_positions(order[:count], z[order[:count]])
            elif self._positions.num_extra <= self.reweight_max_extra:  # no lag left after this
                self._reweight_positions(chain, z)
            else:
                self._rebuild_positions(chain, z)
        self.stats.max_lag_bound = max(self.stats.max_lag_bound, self.stats.last_lag_bound)
        if exact:
            g = _scatter_complex(ei, ek, mu * d + z * np.conj(d), n)
            xy = self._pcg_positions(n, z, g, xy, EXACT_TOLERANCE)
        return xy

    def _joint_headings(self, n: int, theta: NDArray) -> NDArray:
        """The headings corrected by the translations (the batch's `linear_stage`, LAGO's
        second phase): one solve of the joint system of the graph so far, linearised about
        the heading least squares `theta`. Keyframes attached since by odometry alone hang
        off it as a pendant chain (zero residual, `δ_k = δ_i`), so composing them along the
        chain stays exact until the next solve. As the batch, the corrected headings then
        propose integers of their own (the repair), kept when they lower χ²."""
        self.stats.joint_corrections += 1
        graph = self._arrivals.graph()
        pattern = PosePattern(graph, 0)
        corrected = joint_heading_correction(graph, theta, 0, pattern)
        m = self._arrivals.num_constraints
        turns = turns_from(graph, corrected)
        if np.array_equal(turns, self._turns.data[:m]):
            return corrected
        # Rare (the corrected headings disagree with an integer): the batch's comparison.
        old_turns = self._turns.data[:m].copy()
        self._set_turns(turns)
        repaired = joint_heading_correction(graph, self._solve_headings(n), 0, pattern)
        positions = PositionPattern(graph, 0)

        def score(headings: NDArray) -> float:
            return chi2(
                graph, poses_from(headings, linear_positions(graph, headings, 0, pattern=positions))
            )

        if score(repaired) < score(corrected):
            self.stats.joint_repairs += 1
            return repaired
        self._set_turns(old_turns)
        return corrected

    def _set_turns(self, turns: NDArray) -> None:
        """New unwrapping integers for every constraint, the heading right-hand side with them."""
        n, m = self._arrivals.num_keyframes, self._arrivals.num_constraints
        self._turns.data[:m] = turns
        ei, ek = self._ei.view, self._ek.view
        value = self._w_theta.data[:m] * (self._T.data[:m, 2] + TWO_PI * turns)
        self._b_theta.data[:n] = np.bincount(ek, value, n) - np.bincount(ei, value, n)

    def _add_heading_rows_delta(self, e: int, sign: float) -> None:
        i, k = self._ei.data[e], self._ek.data[e]
        value = sign * self._w_theta.data[e] * (self._T.data[e, 2] + TWO_PI * self._turns.data[e])
        self._b_theta.data[k] += value
        self._b_theta.data[i] -= value

    def _solve_headings(self, n: int) -> NDArray:
        b = self._b_theta.data[:n].reshape(n, 1, 1)
        return self._headings.solve(b)[:, 0, 0]

    def _rebuild_headings(self) -> None:
        n, m = self._arrivals.num_keyframes, self._arrivals.num_constraints
        self.stats.heading_rebuilds += 1
        w = self._w_theta.data[:m]
        chain = self._chain_edge.data[1:n]
        self._headings.rebuild(
            n,
            self._ei.view,
            self._ek.view,
            w.reshape(m, 1, 1),
            np.concatenate([[[[1.0]]], (1.0 / w[chain]).reshape(-1, 1, 1)]),
        )

    def _current_z(self, rotation: NDArray) -> NDArray:
        """`z` of every constraint's translation information rotated into the global frame
        (g2o's error lives in the frame rotated by θ_i + θ_ik), from `rotation = e^{iθ}`."""
        return (rotation * rotation)[self._ei.view] * self._kappa.view

    def _rebuild_positions(self, chain: NDArray, z: NDArray | None = None) -> None:
        n, m = self._arrivals.num_keyframes, self._arrivals.num_constraints
        self.stats.position_rebuilds += 1
        d = 1 if self._isotropic else 2
        if self._positions.d != d:
            self._positions = GrowingLaplacian(d, "online position", self._max_extra)
        if d == 1:
            s = self._lam.data[:m, 0, 0]
            weights = s.reshape(m, 1, 1)
            winv = np.concatenate([[[[1.0]]], (1.0 / s[chain]).reshape(-1, 1, 1)])
        else:
            mu = self._mu.view
            weights = _weight_blocks(mu, z)
            winv = np.concatenate([np.eye(2)[None], inverse_weight_blocks(mu[chain], z[chain])])
            self._z_lag.data[:m] = self._z_base.data[:m] = z
        self._in_factor.data[:m] = True
        self._term.data[:m] = -1
        self._positions.rebuild(n, self._ei.view, self._ek.view, weights, winv)
        self._positions_stale = False

    def _reweight_positions(self, chain: NDArray, z: NDArray) -> None:
        """Anisotropic weights rotated to the current headings, same symbolic analysis."""
        m = self._arrivals.num_constraints
        self.stats.position_reweights += 1
        W, W_inv = _weight_blocks(self._mu.view, z), inverse_weight_blocks(self._mu.view, z)
        chain_winv = np.concatenate([np.eye(2)[None], W_inv[chain]])
        self._positions.reweight(W, chain_winv, W_inv)  # drops the corrections
        self._z_lag.data[:m] = self._z_base.data[:m] = z
        self._term.data[:m] = -1
        self._term.data[np.asarray(self._positions.extra_edge, dtype=np.intp)] = np.arange(
            self._positions.num_extra
        )

    def _refresh_new_weights(self, z: NDArray) -> None:
        """Constraints that arrived since the last solve take the current headings' weights,
        for free: no low-rank column has been computed with them yet (a new keyframe's
        odometry weight only enters columns computed from now on, and a new low-rank
        constraint's weight only the small Woodbury matrix)."""
        positions = self._positions
        for e in range(self._solved_edges, len(z)):  # a few: plain Python is quicker here
            if self._in_factor.data[e]:
                node = max(int(self._ei.data[e]), int(self._ek.data[e]))
                if node < positions.n0 or node < self._solved_nodes:
                    continue  # in the factor, or columns were computed through it
                positions.chain_winv.data[node] = _inverse_weight_block(self._mu.data[e], z[e])
                self._z_base.data[e] = z[e]
            else:
                inverse = _inverse_weight_block(self._mu.data[e], z[e])
                positions.set_winv(int(self._term.data[e]), inverse)
            self._z_lag.data[e] = z[e]

    def _correct_positions(self, edges: NDArray, z: NDArray) -> None:
        """The weights of the few constraints that lag most, brought to the current headings
        without touching the factor: a low-rank term's own `C` changes; a constraint inside
        `M` gets (or updates) a correction term `ΔW = W_now - W_in_M` (Woodbury, no new
        factorisation; a new term costs one solve for its columns)."""
        self.stats.position_corrections += len(edges)
        mu = self._mu.data[edges]
        W_inv = inverse_weight_blocks(mu, z)
        # ΔW = [[Re Δz, Im Δz], [Im Δz, -Re Δz]] (μ cancels), whose inverse is ΔW / |Δz|².
        # |Δz| is tiny only if the constraint came back to where M has it; its correction
        # is then switched off (C⁻¹ huge).
        dz = z - self._z_base.data[edges]
        tiny = np.abs(dz) <= 1e-9 * mu
        dz_inv = np.where(tiny, 0.0, dz / np.where(tiny, 1.0, np.abs(dz) ** 2))
        delta_inv = _weight_blocks(np.where(tiny, 1e12 / mu, 0.0), dz_inv)
        for j, e in enumerate(edges):
            term = int(self._term.data[e])
            if not self._in_factor.data[e]:
                self._positions.set_winv(term, W_inv[j])
            elif tiny[j] and term < 0:
                pass  # M already has this weight
            elif term >= 0:
                self._positions.set_winv(term, delta_inv[j])
            else:
                i, k = int(self._ei.data[e]), int(self._ek.data[e])
                self._term.data[e] = self._positions.add_extra(
                    i, k, delta_inv[j], int(e), correction=True
                )
            self._z_lag.data[e] = z[j]

    def _pcg_positions(
        self, n: int, z_now: NDArray, g: NDArray, x: NDArray, tolerance: float
    ) -> NDArray:
        """Conjugate gradients on the position system with the current headings' weights
        (`z_now`), warm-started at `x` (the lagged-weight solution), preconditioned by the
        grown factor."""
        ei, ek = self._ei.view, self._ek.view
        x = x.copy()
        x[0] = 0.0

        mu = self._mu.view

        def apply(v: NDArray) -> NDArray:
            c = v[:, 0] + 1j * v[:, 1]
            diff = c[ek] - c[ei]
            out = _scatter_complex(ei, ek, mu * diff + z_now * np.conj(diff), n)
            out[0] = 0.0
            return out

        def precondition(r: NDArray) -> NDArray:
            return self._positions.solve(r.reshape(n, 2, 1))[:, :, 0]

        g = g.copy()
        g[0] = 0.0
        # Stop when the preconditioned residual is tiny against the solution's energy x·g.
        x, _, iterations = preconditioned_cg(
            apply, precondition, g, x, tolerance, EXACT_MAX_ITERATIONS
        )
        self.stats.pcg_iterations += iterations
        return x


def _weight_blocks(mu, z) -> NDArray:
    """`(..., 2, 2)` blocks `μ I + [[Re z, Im z], [Im z, -Re z]]`."""
    mu, z = np.asarray(mu, dtype=np.float64), np.asarray(z, dtype=np.complex128)
    W = np.empty((*np.broadcast_shapes(mu.shape, z.shape), 2, 2))
    W[..., 0, 0] = mu + z.real
    W[..., 1, 1] = mu - z.real
    W[..., 0, 1] = W[..., 1, 0] = z.imag
    return W


def inverse_weight_blocks(mu, z) -> NDArray:
    """Inverses of `_weight_blocks(μ, z)`: `(μ I - Z) / (μ² - |z|²)`."""
    mu = np.asarray(mu, dtype=np.float64)
    return _weight_blocks(mu, -np.asarray(z)) / (mu * mu - np.abs(z) ** 2)[..., None, None]


def _inverse_weight_block(mu: float, z: complex) -> NDArray:
    """`inverse_weight_blocks` of one constraint, by scalar arithmetic (no array overhead)."""
    zr, zi = z.real, z.imag
    det = mu * mu - zr * zr - zi * zi
    return np.array([[(mu - zr) / det, -zi / det], [-zi / det, (mu + zr) / det]])


def _columns(v: NDArray) -> NDArray:
    """Complex `x + iy` as `(.., 2)` real columns."""
    return np.stack([v.real, v.imag], axis=-1)


def _scatter_complex(ei: NDArray, ek: NDArray, v: NDArray, n: int) -> NDArray:
    """`Σ_e B_eᵀ v_e` for complex `v` (x + iy), as `(n, 2)` real."""
    out = np.empty((n, 2))
    for c, part in enumerate((v.real, v.imag)):
        out[:, c] = np.bincount(ek, part, n) - np.bincount(ei, part, n)
    return out
