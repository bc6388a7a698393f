"""The online back-end: keyframes, constraints and GPS fixes arrive one at a time (§2.3).

`OnlineBackEnd` runs the seed's Processes 1 and 2 as data arrive: every keyframe's
predecessor is the previous keyframe (the chain); on arrival a keyframe closer than `ε` to
its predecessor joins the predecessor's coincident set and adds no position unknown (and no
virtual node); otherwise it opens a set whose virtual node is defined there and then by its
odometry constraint. Every constraint appends its two similar-triangle rows (one at each
end's set, DESIGN.md's Process 1 reading) to growable buffers. Nothing proportional to the
graph is rebuilt per call.

**The estimate (`refine="linear"`, the default, incremental).** The batch's linear stages
(DESIGN.md, "Beyond the seed") are two sparse least-squares problems on graph Laplacians:
headings `θ_k - θ_i = θ_ik + 2π n_ik`, then positions `p_k - p_i = R(θ_i) t_ik`. They depend
on the seed only through the unwrapping integers `n_ik`. Online, `n_ik` is read off the
current estimate when the constraint arrives and checked after the solve that includes it
(a residual beyond π is re-unwrapped and solved again); on intel, manhattan, city10000 and
kitti_00 the final estimate equals the batch's (tests/test_online.py).

Each Laplacian is solved on a factor that is *grown*, never rebuilt per keyframe
(`linslam.online.growing`): a keyframe attached only by its odometry hangs off the factor as a
pendant chain, which leaves every earlier solution exact, so its pose follows by
propagation in O(1) without any solve; every other constraint is a low-rank (Woodbury)
term; after `max_extra` of them the factor is rebuilt (amortised).

This is exact for the heading system and, when every translation information is isotropic
(city10000), for the positions too; when, as on city10000, the position weights are one
multiple of the heading weights, the two Laplacians are proportional and the heading factor
serves both. With anisotropic translation information (manhattan, intel, kitti_00) the
position weights `W_e = R Λ_e Rᵀ` rotate with the headings (R by θ_i + θ_ik, where g2o's
error lives). *Complex weights*: `W_e = μ_e I + [[Re z_e, Im z_e], [Im z_e, -Re z_e]]` with
`μ_e` fixed and `z_e = e^{2iθ_i} κ_e`, so rotating every weight is one complex product.

The solver keeps *lagged* weights `W̃_e` (those at arrival, at the last refresh, or as last
corrected), for which the grown factor is exact. At the lagged solution `x̃`, with
residuals `r_e`, the position objective `f` exceeds its exact minimum by at most
`δ(x̃) + δ(x*) ≈ 2 δ(x̃)`, `δ(x) = Σ_e |r_eᵀ (W_e - W̃_e) r_e|` (the two objectives differ by
at most δ). This bound is computed at every solve (O(m)); when it exceeds
`lag_tolerance · f`, the constraints contributing most are brought to the current weights
(at most `correction_max` low-rank corrections on the kept factor, else every weight is
refreshed) and the positions re-solved. So every intermediate estimate's position stage is
within `lag_tolerance` of the exact least-squares solution of the graph so far (iSAM2's
relinearisation threshold plays the same part there, without a bound). `estimate(exact=True)`
(and the last estimate of `stream_graph`) polishes with conjugate gradients on the current
weights, preconditioned by the grown factor, to round-off.

**Decisions (measured; the machine was shared, so times are noisy: `python -m
benchmarks.online_stream` interleaves repeated passes and reports medians).**

- Woodbury on a grown factor, not PCG on a stale one. On city10000's heading system a
  simplicial CHOLMOD solve costs 0.46 ms (the supernodal one 1.7 ms: `simplicial=True`), a
  numeric refactorisation 7 ms, symbolic analysis + numeric 25-50 ms. PCG preconditioned by
  a stale factor needs up to `r + 1` solves after `r` new constraints; Woodbury needs one
  solve (new columns beside the right-hand side) whatever `r`. On manhattan, PCG with a
  stale 2x2-block factor took 13 iterations per update on average (the information is
  anisotropic up to 2·10⁴:1, so a small heading change rotates it a lot): 30-40 s for the
  stream, against 9.5 s for lagged weights.
- The lag bound, not a threshold on the weights' rotation (the code this replaced; figures
  from one session, stream checkpointed against the exact linear solve of each graph so
  far). With a rotation threshold (every weight refreshed once any constraint had turned
  by more than it), manhattan's
  worst intermediate χ² over the exact linear solve was 1.042 at 0.05 rad (2.8 s) and
  1.0072 at 0.02 rad (4.2 s); with the bound, 1.003 at `lag_tolerance` 0.05 and 1.010 at
  0.2 (3.4 / 2.9 s; best of two, checkpoints every 250 keyframes). The bound is close: at a
  dozen solves sampled on manhattan the true excess was 0.43-0.72 of it.
- `lag_tolerance` = 0.2 (default). manhattan, every 250 keyframes, worst χ² of the whole
  estimate over the optimum of the graph so far (median stream time, fraction of iSAM2's
  in the same run, 2026-12-14): 0.1: 1.013 (2.01 s, 0.335); 0.2: 1.025 (1.94 s, 0.324);
  0.5: 1.039 (1.95 s, 0.325); the exact linear solve of each graph so far: 1.011; iSAM2:
  1.305 (final 1.151). Since the solves became cheaper (below) the tolerance hardly moves
  the time.
- `correction_max` = 8, `reweight_max_extra` = 3. A new correction costs two solve
  columns; a refresh with at most `reweight_max_extra` low-rank terms keeps the symbolic
  analysis but recomputes every term's columns; with more, a rebuild (fresh analysis,
  terms absorbed). manhattan, median of 3 interleaved passes (`--no-isam2 --checkpoints 0
  --correction-max 0 8 --reweight-max-extra 3 16`): (0, 3) 2.46 s, (0, 16) 2.19, (8, 3)
  2.30, (8, 16) 2.28: flat within the machine's drift (passes spanned 0.2-0.3 s).
- `max_extra` (low-rank budget between rebuilds) = 48. `--max-extra 32 48 96`: 2.13 /
  2.14 / 2.29 s.
- Column-major buffers solved in place, and the Woodbury product by cvxopt's BLAS
  (`linslam.online.growing`). CHOLMOD reads column-major data: converting C-ordered `(size, k)`
  arrays cost 72 µs against 29 µs for 3 columns of 7000 rows, each way. cvxopt's gemv on
  `Z` (single-threaded) takes 224 µs against numpy einsum's 357 µs for 96 columns of 7000
  rows; multithreaded OpenBLAS had been 15x slower under contention on this 2-core
  machine, and scipy's OpenBLAS, used for the small Woodbury matrix, spun a second core for
  the whole stream (CPU time 2x wall), so that goes through cvxopt's LAPACK too. Keeping
  only `Uᵀ M⁻¹ U` and correcting by a second solve instead of the product: 109 µs against
  144 µs at 84 position columns, but 55 µs against 13 µs at 39 heading columns (there `Z`
  fits in cache): no net gain.
- Small costs that add up, each measured by an in-process A/B of the manhattan stream
  against the commit before it (a throwaway script; median pass ratio over 8 interleaved
  passes): plain loops where arrays hold one to three elements (pending columns, the
  unwrapping check, new weights), with the finiteness check once per solve, 0.92 against
  979d65d; the pending columns and the right-hand side in one CHOLMOD call, with the
  faster `wrap_angle`, 0.967 against ee6c980; scalar paths for the one new keyframe of a
  propagation (its heading's wrap, cmath, Python floats): 0.78 on the odometry-only
  stream (0.110 s against 0.142 s), within the noise on the full one. All of this
  session's changes together against commit 39b52fa: 0.83-0.86 (four runs of 6-8 passes;
  1.81 s against 2.12 s in one).
- The anisotropic position stage is much of manhattan's time: with every translation
  information made isotropic (`--isotropic`, same run as iSAM2 on that graph) the stream
  takes 1.13 s (0.19 of iSAM2's 5.85 s), against 1.94 s anisotropic. Its 2x2 blocks double
  the factor and quadruple the Woodbury product, on top of the lag's refreshes.
- Unwrapping on arrival agreed with the batch's seed-based unwrapping on all four data
  sets (no re-unwrapping was needed; `stats.rewraps` counts them).

Figures: `benchmarks/online_stream.py`.

**With GPS** (fixes at two or more keyframes) the estimate is in ENU: the batch's linear
GPS stages and gate, incrementally (`linslam.online.gps`).

`refine="none"` (the seed) and `"gauss-newton"` are computed from the accumulated buffers
when `estimate()` is called, with the batch stages (not incrementally).
"""

from __future__ import annotations

import cmath
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from linslam.cost import chi2
from linslam.errors import GraphError, InputError
from linslam.gps import GeodeticOrigin, GpsMeasurements, GpsOptions
from linslam.graph import EdgeKind, PoseGraph
from linslam.online.gps import OnlineGps
from linslam.online.growing import GrowingLaplacian, Rows
from linslam.se2 import SE2, inverse_batch, wrap_angle
from linslam.structure import EPS_FLOOR_M, EPS_SIGMAS, ReducedGraph, SpanningTree

logger = logging.getLogger(__name__)

ONLINE_REFINE_CHOICES = ("none", "linear", "gauss-newton")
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
TWO_PI = 2.0 * math.pi


def _check_covariance(covariance, where: str) -> NDArray[np.float64]:
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        raise InputError(f"{where}: the covariance must be a finite 3x3 matrix, got {cov!r}")
    if np.abs(cov - cov.T).max() > 1e-9 * max(np.abs(cov).max(), 1e-300):
        raise InputError(f"{where}: the covariance is not symmetric")
    if np.linalg.eigvalsh(cov)[0] <= 0.0:
        raise InputError(f"{where}: the covariance is not positive definite; give full rank")
    return cov


def _pose_array(T, where: str) -> NDArray[np.float64]:
    arr = T.as_array() if isinstance(T, SE2) else np.asarray(T, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: the relative pose must be a finite SE2 (x, y, θ)")
    return arr


@dataclass(frozen=True)
class GpsFix:
    """A GPS fix as it arrived (wired into the equations by linslam.gps, §4.2)."""

    keyframe: int
    lat_deg: float
    lon_deg: float
    sigma_m: float


class UpdateTimes:
    """Median, p99 and max of a stream's per-keyframe `update_ms` (shared by every stream
    result, linslam's and iSAM2's)."""

    update_ms: NDArray[np.float64]

    @property
    def median_ms(self) -> float:
        return float(np.median(self.update_ms))

    @property
    def p99_ms(self) -> float:
        return float(np.percentile(self.update_ms, 99))

    @property
    def max_ms(self) -> float:
        return float(np.max(self.update_ms))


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
    #: The lag's bound on the position objective's excess (fraction): last solve, and worst.
    last_lag_bound: float = 0.0
    max_lag_bound: float = 0.0


class OnlineBackEnd:
    """Incremental linear back-end (module docstring).

    Args:
        refine: "linear" (incremental, default), "none" (the seed) or "gauss-newton".
        eps: coincidence threshold in metres; None: 3σ of each odometry constraint's
            translation (floor 1e-9 m), as the batch.
        max_extra: constraints beyond the chain kept as a low-rank term before the factors
            are rebuilt.
        lag_tolerance: anisotropic translation information only: the lagged weights may
            raise the position stage's objective by at most this fraction over its exact
            minimum (a first-order bound checked at every solve; module docstring). The final
            `exact` estimate is exact regardless.
        correction_max: anisotropic information: at most this many lagging constraints are
            corrected by low-rank terms in one step; with more, every weight is refreshed.
        reweight_max_extra: a refresh of every weight with at most this many low-rank terms
            refactorises on the kept symbolic analysis; with more, the factor is rebuilt.
        gps_origin: origin of the local ENU frame of GPS fixes; None: the first fix.
        gps_options: settings of the GPS triangles and gate (`linslam.gps.GpsOptions`).
    """

    def __init__(
        self,
        refine: str = "linear",
        eps: float | None = None,
        max_extra: int = 48,
        lag_tolerance: float = 0.2,
        correction_max: int = CORRECTION_MAX,
        reweight_max_extra: int = REWEIGHT_MAX_EXTRA,
        gps_origin: GeodeticOrigin | None = None,
        gps_options: GpsOptions | None = None,
    ) -> None:
        if refine not in ONLINE_REFINE_CHOICES:
            raise InputError(
                f"refine must be one of {', '.join(ONLINE_REFINE_CHOICES)}, not {refine!r}"
            )
        if eps is not None and not (np.isfinite(eps) and eps >= 0.0):
            raise InputError(f"eps must be a non-negative number of metres, not {eps!r}")
        self.refine = refine
        self.eps = eps
        if not (np.isfinite(lag_tolerance) and lag_tolerance >= 0.0):
            raise InputError(f"lag_tolerance must be a fraction >= 0, not {lag_tolerance!r}")
        self.lag_tolerance = lag_tolerance
        counts = {"max_extra": max_extra, "correction_max": correction_max,
                  "reweight_max_extra": reweight_max_extra}  # fmt: skip
        for name, value in counts.items():
            least = 1 if name == "max_extra" else 0
            if not (isinstance(value, (int, np.integer)) and value >= least):
                raise InputError(f"{name} must be an integer >= {least}, not {value!r}")
        self.correction_max = int(correction_max)
        self.reweight_max_extra = int(reweight_max_extra)
        self.stats = OnlineStats()
        self.gps_fixes: list[GpsFix] = []
        self.gps_origin = gps_origin
        self.gps_options = gps_options
        self._gps_estimate: tuple[tuple[int, int, int], NDArray] | None = None
        self._online_gps = OnlineGps(gps_options)
        #: The fixes (`gps_measurements()` order) the GPS gate left out of the last estimate.
        self.gps_rejected: NDArray[np.bool_] | None = None
        self.gps_stats = self._online_gps.stats  # work of the incremental GPS stages
        # Keyframes.
        self._theta = Rows()  # continuous headings of the current estimate
        self._xy = Rows((2,))
        self._chain_edge = Rows(dtype=np.intp)  # edge to the predecessor (-1 at keyframe 0)
        self._group = Rows(dtype=np.intp)  # coincident set (§2.3)
        self._T_first = Rows((3,))  # pose in the set's reference frame
        self._var_first = Rows()
        self._b_theta = Rows()  # heading right-hand side, kept up to date
        # Constraints.
        self._ei = Rows(dtype=np.intp)
        self._ek = Rows(dtype=np.intp)
        self._T = Rows((3,))
        self._info = Rows((3, 3))
        self._kind = Rows(dtype=np.int8)
        self._w_theta = Rows()  # heading precision 1/Σθθ
        self._lam = Rows((2, 2))  # translation information inv(Σ_tt)
        self._var = Rows()  # the seed's single variance (§4.3)
        self._turns = Rows()
        # Coincident sets and the similarity rows (Processes 1 and 2).
        self._first_member = Rows(dtype=np.intp)
        self._set_parent_edge = Rows(dtype=np.intp)
        self._u = Rows(dtype=np.complex128)  # virtual-node direction in the set's frame
        self._var_v = Rows()
        self._ea = Rows(dtype=np.intp)
        self._eb = Rows(dtype=np.intp)
        self._T_ab = Rows((3,))
        self._var_ab = Rows()
        self._row_cols = Rows((3,), dtype=np.intp)
        self._row_vals = Rows((3,), dtype=np.complex128)
        self._row_w = Rows()
        # Solvers.
        self._isotropic = True
        self._ratio: float | None = 0.0  # position/heading weight ratio while it is one number
        self._t_c = Rows(dtype=np.complex128)  # translations as complex numbers
        self._headings = GrowingLaplacian(1, "online heading", max_extra)
        self._positions = GrowingLaplacian(1, "online position", max_extra)
        self._max_extra = max_extra
        self._solved_edges = 0  # constraints included in the current estimate
        self._solved_nodes = 0  # keyframes at the last solve
        self._dirty = False  # a constraint beyond the chain is not in the estimate yet
        self._positions_stale = False  # the position factor needs rebuilding
        self._exact = True  # the estimate is the least-squares solution to round-off
        # Anisotropic translation weights as (μ, z), see `_append_edge`: μ never changes.
        self._mu = Rows()
        self._kappa = Rows(dtype=np.complex128)
        self._z_lag = Rows(dtype=np.complex128)  # the weight the solver uses
        self._z_base = Rows(dtype=np.complex128)  # the weight inside M (if it is there)
        self._in_factor = Rows(dtype=bool)  # in M (factor or pendant chain), not a term
        self._term = Rows(dtype=np.intp)  # its low-rank term (or correction), else -1
        self._poses = np.zeros((64, 3))  # the last estimate, wrapped, first rows valid
        self._poses_valid = 0
        self._graph: PoseGraph | None = None
        self._other_estimate: tuple[int, int, NDArray] | None = None

    # --- sizes -----------------------------------------------------------------------------

    @property
    def num_keyframes(self) -> int:
        return self._theta.n

    @property
    def num_constraints(self) -> int:
        return self._ei.n

    @property
    def num_sets(self) -> int:
        return self._first_member.n

    # --- Process 1: a keyframe -------------------------------------------------------------

    def add_keyframe(self, T_prev_new: SE2, covariance: np.ndarray) -> int:
        """Add a keyframe with its pose in the previous keyframe's frame; returns its index.

        The first call's pose and covariance are ignored: keyframe 0 is the origin.
        """
        n = self.num_keyframes
        if n == 0:
            self._theta.append(0.0)
            self._xy.append((0.0, 0.0))
            self._chain_edge.append(-1)
            self._group.append(0)
            self._T_first.append((0.0, 0.0, 0.0))
            self._var_first.append(0.0)
            self._b_theta.append(0.0)
            self._first_member.append(0)
            self._set_parent_edge.append(-1)
            self._u.append(1.0)
            self._var_v.append(0.0)
            self._headings.add_node(np.ones((1, 1)))
            self._positions.add_node(np.eye(self._positions.d))
            return 0
        where = f"keyframe {n}"
        T = _pose_array(T_prev_new, where)
        cov = _check_covariance(covariance, where)
        self._append_keyframe(n - 1, n, T, np.linalg.inv(cov), cov, T)
        return n

    def _append_keyframe(self, i, k, T_ik, info, cov, T_prev_new) -> None:
        """Keyframe `n`, its odometry constraint stored as `(i, k, T_ik)`, {i, k} = {n-1, n}."""
        n = self.num_keyframes
        prev = n - 1
        e = self._append_edge(i, k, T_ik, info, cov, EdgeKind.ODOMETRY, turns=0.0)
        # The new keyframe's pose follows its predecessor's (exact for a pendant keyframe).
        theta_prev = float(self._theta.data[prev])
        c, s = math.cos(theta_prev), math.sin(theta_prev)
        x_prev, y_prev = self._xy.data[prev]
        tx, ty = float(T_prev_new[0]), float(T_prev_new[1])
        self._theta.append(theta_prev + T_prev_new[2])
        self._xy.append((x_prev + c * tx - s * ty, y_prev + s * tx + c * ty))
        self._chain_edge.append(e)
        self._b_theta.append(0.0)
        self._add_heading_rows(e)
        self._headings.add_node(1.0 / self._w_theta.data[e])
        self._positions.add_node(self._position_winv(e, in_factor=True))

        # Process 1 (§2.3): join the predecessor's coincident set, or open a new set.
        # ε: EPS_SIGMAS σ of the translation, σ² the largest eigenvalue of its 2x2 covariance.
        a, b, d = cov[0, 0], cov[0, 1], cov[1, 1]
        sigma = math.sqrt(0.5 * (a + d) + math.hypot(0.5 * (a - d), b))
        eps = max(EPS_SIGMAS * sigma, EPS_FLOOR_M) if self.eps is None else self.eps
        var_e = self._var.data[e]
        if math.hypot(tx, ty) < eps:
            g = int(self._group.data[prev])
            self._group.append(g)
            self._T_first.append(_compose(self._T_first.data[prev], T_prev_new))
            self._var_first.append(self._var_first.data[prev] + var_e)
        else:
            g = self._first_member.n
            self._group.append(g)
            self._T_first.append((0.0, 0.0, 0.0))
            self._var_first.append(0.0)
            self._first_member.append(n)
            self._set_parent_edge.append(e)
            self._u.append(1.0)
            self._var_v.append(0.0)
            if g == 1:
                self._set_parent_edge.data[0] = e
        self._reduce_edge(e)
        if self._group.data[n] != self._group.data[prev]:
            # The virtual nodes this edge defines exist now; their rows were waiting for them.
            g = int(self._group.data[n])
            self._define_virtual(g, e)
            if g == 1:
                self._define_virtual(0, e)
            self._similarity_rows(e)

    def _define_virtual(self, g: int, e: int) -> None:
        """Direction of set `g`'s virtual node in its frame, from its defining edge `e` (§2.2)."""
        x, y, theta = self._T_ab.data[e].tolist()  # Python floats: scalar arithmetic is faster
        t_ab = complex(x, y)
        t = -t_ab * cmath.exp(-1j * theta) if self._eb.data[e] == g else t_ab
        if abs(t) == 0.0:
            raise GraphError(
                f"keyframe {self._first_member.data[g]} coincides exactly with its predecessor, "
                "so its virtual node is not localizable (seed §2.4); use a positive eps",
                np.array([self._first_member.data[g]]),
            )
        self._u.data[g] = t / abs(t)
        self._var_v.data[g] = self._var_ab.data[e]

    # --- Process 2: a constraint -----------------------------------------------------------

    def add_constraint(
        self, i: int, k: int, T_ik: SE2, covariance: np.ndarray, kind: EdgeKind = EdgeKind.LOOP
    ) -> None:
        """Add the pose of keyframe `k` in keyframe `i`'s frame, with its 3x3 covariance."""
        n = self.num_keyframes
        where = f"constraint {i} -> {k}"
        if not (0 <= int(i) < n and 0 <= int(k) < n):
            raise InputError(f"{where}: both keyframes must exist (there are {n}); add them first")
        if int(i) == int(k):
            raise InputError(f"{where} joins a keyframe to itself; remove it")
        T = _pose_array(T_ik, where)
        cov = _check_covariance(covariance, where)
        self._add_constraint(int(i), int(k), T, np.linalg.inv(cov), cov, EdgeKind(int(kind)))

    def _add_constraint(self, i, k, T, info, cov, kind) -> None:
        theta = self._theta.data
        turns = round((theta[k] - theta[i] - T[2]) / TWO_PI)
        e = self._append_edge(i, k, T, info, cov, kind, turns=float(turns))
        self._add_heading_rows(e)
        self._headings.add_extra(i, k, 1.0 / self._w_theta.data[e])
        term = self._positions.add_extra(i, k, self._position_winv(e, in_factor=False), e)
        self._term.data[e] = term
        self._reduce_edge(e)
        self._similarity_rows(e)
        self._dirty = True

    def add_gps(self, keyframe: int, lat_deg: float, lon_deg: float, sigma_m: float) -> None:
        """A GPS fix of a keyframe (§4.2). Once two keyframes have fixes, estimates are in the
        local ENU frame about `gps_origin` (else the first fix)."""
        if not 0 <= int(keyframe) < self.num_keyframes:
            raise InputError(f"GPS fix for keyframe {keyframe}, which does not exist yet")
        if not (np.isfinite(lat_deg) and np.isfinite(lon_deg) and np.isfinite(sigma_m)):
            raise InputError(f"GPS fix of keyframe {keyframe} is not finite")
        if sigma_m <= 0.0:
            raise InputError(f"GPS fix of keyframe {keyframe}: sigma_m must be positive")
        self.gps_fixes.append(GpsFix(int(keyframe), float(lat_deg), float(lon_deg), float(sigma_m)))

    # --- buffers ---------------------------------------------------------------------------

    def _append_edge(self, i, k, T, info, cov, kind, turns) -> int:
        self._graph = None
        e = self._ei.append(i)
        self._ek.append(k)
        self._T.append(T)
        self._info.append(info)
        self._kind.append(int(kind))
        self._w_theta.append(1.0 / cov[2, 2])
        a, b, d = cov[0, 0], cov[0, 1], cov[1, 1]
        det = a * d - b * b
        lam = np.array([[d / det, -b / det], [-b / det, a / det]])
        self._lam.append(lam)
        # R(φ) Λ R(φ)ᵀ = μ I + [[Re z, Im z], [Im z, -Re z]] with z = e^{2iφ}(α + iβ): with
        # φ = θ_i + θ_ik, z = e^{2iθ_i} κ (module docstring, "complex weights").
        self._mu.append(0.5 * (lam[0, 0] + lam[1, 1]))
        self._kappa.append(
            complex(0.5 * (lam[0, 0] - lam[1, 1]), lam[0, 1]) * complex(math.cos(2 * T[2]),
            math.sin(2 * T[2]))
        )  # fmt: skip
        self._var.append(0.5 * (cov[0, 0] + cov[1, 1]))
        self._turns.append(turns)
        self._t_c.append(complex(T[0], T[1]))
        if self._ratio is not None:
            ratio = lam[0, 0] * cov[2, 2]  # position weight / heading weight
            if self._ratio == 0.0:
                self._ratio = ratio
            elif abs(ratio - self._ratio) > 1e-12 * self._ratio:
                self._ratio = None
                self._positions_stale = True  # its own factor from now on
        if self._isotropic and (
            abs(lam[0, 0] - lam[1, 1]) > 1e-12 * lam[0, 0] or abs(lam[0, 1]) > 1e-12 * lam[0, 0]
        ):
            self._isotropic = False
            self._positions_stale = True  # switch to 2x2 blocks and PCG
        return e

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

    def _reduce_edge(self, e: int) -> None:
        """Re-express constraint `e` between its ends' sets' reference frames (§2.3)."""
        i, k = self._ei.data[e], self._ek.data[e]
        a, b = self._group.data[i], self._group.data[k]
        self._ea.append(a)
        self._eb.append(b)
        T = self._T.data[e]
        if self._first_member.data[a] != i:
            T = _compose(self._T_first.data[i], T)
        if self._first_member.data[b] != k:
            T = _compose(T, _inverse(self._T_first.data[k]))
        self._T_ab.append(T)
        self._var_ab.append(self._var.data[e] + self._var_first.data[i] + self._var_first.data[k])

    def _similarity_rows(self, e: int) -> None:
        """The constraint's two rows `p_o - p_s - ω (v_s - p_s) = 0`, one at each end (§2.2)."""
        a, b = int(self._ea.data[e]), int(self._eb.data[e])
        if a == b:
            return  # inside a set: headings only (§6.2)
        x, y, theta = self._T_ab.data[e].tolist()  # Python floats: scalar arithmetic is faster
        t_ab = complex(x, y)
        t_ba = -t_ab * cmath.exp(-1j * theta)
        for s, o, t in ((a, b, t_ab), (b, a, t_ba)):
            omega = t / self._u.data[s]
            self._row_cols.append((2 * o, 2 * s, 2 * s + 1))
            self._row_vals.append((1.0, omega - 1.0, -omega))
            self._row_w.append(1.0 / (self._var_ab.data[e] + self._var_v.data[s]))

    # --- the estimate ----------------------------------------------------------------------

    def estimate(self, exact: bool = False) -> np.ndarray:
        """`(N, 3)` poses of every keyframe so far, keyframe order, keyframe 0 at identity.

        Headings, and positions with isotropic translation information, are always the exact
        least-squares solution of the graph so far. With anisotropic information the
        positions are exact for lagged weights whose effect on the objective is bounded by
        `lag_tolerance` (module docstring), and polished to round-off when `exact`.
        """
        n = self.num_keyframes
        if n == 0:
            return np.zeros((0, 3))
        if len({fix.keyframe for fix in self.gps_fixes}) >= 2:
            return self._estimate_with_gps()
        if self.refine != "linear":
            return self._batch_stage_estimate()
        if self._dirty or self._positions_stale or (exact and not self._exact):
            self._solve(exact)
            self._poses_valid = 0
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
        return poses[:n].copy()

    def _solve(self, exact: bool = False) -> None:
        n, m = self.num_keyframes, self.num_constraints
        self.stats.solves += 1
        ei, ek = self._ei.view, self._ek.view
        chain = self._chain_edge.data[1:n]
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
            xy = self._headings.solve(g.reshape(n, 1, 2))[:, 0, :]
        elif self._isotropic:
            if self._positions_stale or self._positions.needs_rebuild():
                self._rebuild_positions(chain)
            s = self._lam.data[:m, 0, 0]
            g = _scatter_complex(ei, ek, s * d_complex, n)
            xy = self._positions.solve(g.reshape(n, 1, 2))[:, 0, :]
        else:
            xy = self._lagged_positions(n, chain, rotation, d_complex, exact)
        self._exact = self._isotropic or exact
        self._xy.data[:n] = xy
        self._solved_edges = m
        self._solved_nodes = n
        self._dirty = False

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

    def _add_heading_rows_delta(self, e: int, sign: float) -> None:
        i, k = self._ei.data[e], self._ek.data[e]
        value = sign * self._w_theta.data[e] * (self._T.data[e, 2] + TWO_PI * self._turns.data[e])
        self._b_theta.data[k] += value
        self._b_theta.data[i] -= value

    def _solve_headings(self, n: int) -> NDArray:
        b = self._b_theta.data[:n].reshape(n, 1, 1)
        return self._headings.solve(b)[:, 0, 0]

    def _rebuild_headings(self) -> None:
        n, m = self.num_keyframes, self.num_constraints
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
        n, m = self.num_keyframes, self.num_constraints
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
            winv = np.concatenate([np.eye(2)[None], _inverse_weight_blocks(mu[chain], z[chain])])
            self._z_lag.data[:m] = self._z_base.data[:m] = z
        self._in_factor.data[:m] = True
        self._term.data[:m] = -1
        self._positions.rebuild(n, self._ei.view, self._ek.view, weights, winv)
        self._positions_stale = False

    def _reweight_positions(self, chain: NDArray, z: NDArray) -> None:
        """Anisotropic weights rotated to the current headings, same symbolic analysis."""
        m = self.num_constraints
        self.stats.position_reweights += 1
        W, W_inv = _weight_blocks(self._mu.view, z), _inverse_weight_blocks(self._mu.view, z)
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
        W_inv = _inverse_weight_blocks(mu, z)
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
        r = g - apply(x)
        z = precondition(r)
        rz = float(np.vdot(r, z))
        p = z
        iterations = 0
        # Stop when the preconditioned residual is tiny against the solution's energy x·g.
        while rz > tolerance**2 * abs(float(np.vdot(x, g))) and iterations < 200:
            Ap = apply(p)
            alpha = rz / float(np.vdot(p, Ap))
            x += alpha * p
            r -= alpha * Ap
            z = precondition(r)
            rz_new = float(np.vdot(r, z))
            p = z + (rz_new / rz) * p
            rz = rz_new
            iterations += 1
        self.stats.pcg_iterations += iterations
        return x

    def gps_measurements(self) -> GpsMeasurements | None:
        """The fixes so far in ENU (repeated fixes of a keyframe fused), or None."""
        if not self.gps_fixes:
            return None
        fixes = self.gps_fixes
        gps, origin = GpsMeasurements.from_geodetic(
            [f.keyframe for f in fixes],
            [f.lat_deg for f in fixes],
            [f.lon_deg for f in fixes],
            [f.sigma_m for f in fixes],
            origin=self.gps_origin,
        )
        self.gps_origin = origin  # the frame stays put once chosen
        return gps

    def _estimate_with_gps(self) -> NDArray:
        """With GPS the estimate is in ENU: the batch's linear GPS stages and gate (§4.2),
        incrementally (`linslam.online.gps`: warm-started PCG on factors refreshed only when
        it slows down). `refine="none"` and `"gauss-newton"` solve the graph so far in batch.
        Cached until something arrives."""
        key = (self.num_keyframes, self.num_constraints, len(self.gps_fixes))
        if self._gps_estimate is not None and self._gps_estimate[0] == key:
            return self._gps_estimate[1].copy()
        gps = self.gps_measurements()
        if self.refine == "linear":
            poses, self.gps_rejected = self._online_gps.estimate(
                self._ei.view, self._ek.view, self._T.view, 1.0 / self._var.view,
                self._w_theta.view, self._mu.view, self._kappa.view,
                self._chain_edge.view, gps,
            )  # fmt: skip
            poses[:, 2] = wrap_angle(poses[:, 2])
        else:
            from linslam.solver import solve

            solution = solve(
                self.graph(), refine=self.refine, eps=self.eps, gps=gps,
                gps_options=self.gps_options,
            )  # fmt: skip
            poses, self.gps_rejected = solution.poses, solution.gps_rejected
        self._gps_estimate = (key, poses)
        return poses.copy()

    def _batch_stage_estimate(self) -> NDArray:
        """`refine="none"` or `"gauss-newton"`: the batch stages on the accumulated buffers."""
        key = (self.num_keyframes, self.num_constraints)
        if self.num_constraints == 0:
            return np.zeros((1, 3))  # keyframe 0 alone, at the origin
        if self._other_estimate is not None and self._other_estimate[:2] == key:
            return self._other_estimate[2].copy()
        from linslam.refine import express_in_frame_of, gauss_newton
        from linslam.solver import refine_linear

        graph = self.graph()
        poses = self.seed_estimate()
        if self.refine == "gauss-newton":
            poses = express_in_frame_of(refine_linear(graph, poses), 0)
            poses, _ = gauss_newton(graph, poses, anchor=0)
            poses = express_in_frame_of(poses, 0)
        self._other_estimate = (*key, poses)
        return poses.copy()

    # --- the seed from the online buffers --------------------------------------------------

    def spanning_tree(self) -> SpanningTree:
        """The chain as the batch's `SpanningTree` (the predecessor is the previous keyframe)."""
        n = self.num_keyframes
        parent = np.arange(n) - 1
        edge = self._chain_edge.view.copy()
        T_parent = np.zeros((n, 3))
        if n > 1:
            e = edge[1:]
            T = self._T.data[e]
            flipped = self._ek.data[e] != np.arange(1, n)
            T[flipped] = inverse_batch(T[flipped])
            T_parent[1:] = T
        return SpanningTree(np.arange(n), parent, edge, T_parent)

    def reduced_graph(self) -> ReducedGraph:
        """The coincident sets and re-expressed constraints built on arrival (§2.3)."""
        return ReducedGraph(
            group=self._group.view.copy(),
            first_member=self._first_member.view.copy(),
            T_first_node=self._T_first.view.copy(),
            var_to_first=self._var_first.view.copy(),
            edge_a=self._ea.view.copy(),
            edge_b=self._eb.view.copy(),
            T_ab=self._T_ab.view.copy(),
            variance=self._var_ab.view.copy(),
            parent_edge=self._set_parent_edge.view.copy(),
        )

    def similarity_system(self):
        """`L p = 0` as appended by Processes 1 and 2 (rows in arrival order)."""
        import scipy.sparse as sp

        from linslam.similarity import SimilaritySystem

        R = self._row_w.n
        G = self.num_sets
        rows = np.repeat(np.arange(R), 3)
        L = sp.csr_matrix(
            (self._row_vals.view.ravel(), (rows, self._row_cols.view.ravel())), shape=(R, 2 * G)
        )
        return SimilaritySystem(L=L, weight=self._row_w.view.copy(), num_groups=G)

    def seed_estimate(self) -> NDArray[np.float64]:
        """The seed's poses (§2-§6) from the online buffers (solved afresh when called)."""
        from linslam.headings import seed_headings
        from linslam.refine import express_in_frame_of, poses_from
        from linslam.scale import quartic_coefficients, scale_from_quartic
        from linslam.similarity import solve_shape

        graph = self.graph()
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

    def graph(self) -> PoseGraph:
        """The pose graph so far (keyframe ids 0..N-1, constraints in arrival order)."""
        if self._graph is None:
            n = self.num_keyframes
            if n == 0:
                raise InputError("the online back-end has no keyframes yet")
            ids = np.arange(n)
            self._graph = PoseGraph.from_edges(
                ids,
                self._ei.view.copy(),
                self._ek.view.copy(),
                self._T.view.copy(),
                information=self._info.view.copy(),
                kind=self._kind.view.copy(),
            )
        return self._graph


def _weight_blocks(mu, z) -> NDArray:
    """`(..., 2, 2)` blocks `μ I + [[Re z, Im z], [Im z, -Re z]]`."""
    mu, z = np.asarray(mu, dtype=np.float64), np.asarray(z, dtype=np.complex128)
    W = np.empty((*np.broadcast_shapes(mu.shape, z.shape), 2, 2))
    W[..., 0, 0] = mu + z.real
    W[..., 1, 1] = mu - z.real
    W[..., 0, 1] = W[..., 1, 0] = z.imag
    return W


def _inverse_weight_blocks(mu, z) -> NDArray:
    """Inverses of `_weight_blocks(μ, z)`: `(μ I - Z) / (μ² - |z|²)`."""
    mu = np.asarray(mu, dtype=np.float64)
    return _weight_blocks(mu, -np.asarray(z)) / (mu * mu - np.abs(z) ** 2)[..., None, None]


def _inverse_weight_block(mu: float, z: complex) -> NDArray:
    """`_inverse_weight_blocks` of one constraint, by scalar arithmetic (no array overhead)."""
    zr, zi = z.real, z.imag
    det = mu * mu - zr * zr - zi * zi
    return np.array([[(mu - zr) / det, -zi / det], [-zi / det, (mu + zr) / det]])


def _scatter_complex(ei: NDArray, ek: NDArray, v: NDArray, n: int) -> NDArray:
    """`Σ_e B_eᵀ v_e` for complex `v` (x + iy), as `(n, 2)` real."""
    out = np.empty((n, 2))
    for c, part in enumerate((v.real, v.imag)):
        out[:, c] = np.bincount(ek, part, n) - np.bincount(ei, part, n)
    return out


def _wrap(theta: float) -> float:
    return (theta + math.pi) % TWO_PI - math.pi


def _compose(T_ab, T_bc) -> tuple[float, float, float]:
    """`T_ab @ T_bc` of two `(x, y, θ)` poses, scalar arithmetic (as `compose_batch`)."""
    c, s = math.cos(T_ab[2]), math.sin(T_ab[2])
    return (
        T_ab[0] + c * T_bc[0] - s * T_bc[1],
        T_ab[1] + s * T_bc[0] + c * T_bc[1],
        _wrap(T_ab[2] + T_bc[2]),
    )


def _inverse(T) -> tuple[float, float, float]:
    c, s = math.cos(T[2]), math.sin(T[2])
    return (-(c * T[0] + s * T[1]), s * T[0] - c * T[1], _wrap(-T[2]))


# --- streaming a whole graph ------------------------------------------------------------------


@dataclass(frozen=True)
class StreamResult(UpdateTimes):
    """A graph streamed keyframe by keyframe through `OnlineBackEnd`.

    Attributes:
        poses: `(N, 3)` final estimate, keyframe order, first keyframe at identity.
        update_ms: `(N,)` per keyframe: its `add_keyframe`, its constraints and `estimate()`.
        seconds: the whole stream.
        chi2: g2o χ² of the final estimate on the streamed graph.
    """

    poses: NDArray[np.float64]
    update_ms: NDArray[np.float64]
    seconds: float
    chi2: float
    stats: OnlineStats = field(default_factory=OnlineStats)


def stream_order(graph: PoseGraph) -> tuple[NDArray[np.intp], list[NDArray[np.intp]]]:
    """Per keyframe its odometry constraint (to the previous keyframe) and the others that
    become available with it (both ends exist), in file order.

    The odometry constraint is the most certain of the parallel ones, ties broken by the
    measurement, as the batch's spanning tree chooses it.

    Raises:
        GraphError: a keyframe has no constraint to the previous one (not a chain).
    """
    n = graph.num_nodes
    i, k = graph.edge_i, graph.edge_k
    lo, hi = np.minimum(i, k), np.maximum(i, k)
    consecutive = np.flatnonzero(hi - lo == 1)
    variance = graph.translation_variance()
    keys = (*graph.T_ik[consecutive].T[::-1], variance[consecutive], hi[consecutive])
    c = consecutive[np.lexsort(keys)]
    first = np.ones(len(c), dtype=bool)
    first[1:] = hi[c][1:] != hi[c][:-1]
    chosen = c[first]
    odometry = np.full(n, -1, dtype=np.intp)
    odometry[hi[chosen]] = chosen
    missing = np.flatnonzero(odometry[1:] < 0) + 1
    if len(missing):
        from linslam.errors import format_node_list

        raise GraphError(
            f"keyframes {format_node_list(graph.node_ids[missing])} have no constraint to the "
            "previous keyframe; the online back-end streams odometry chains only",
            graph.node_ids[missing],
        )
    is_odometry = np.zeros(graph.num_edges, dtype=bool)
    is_odometry[chosen] = True
    others = np.flatnonzero(~is_odometry)
    others = others[np.argsort(hi[others], kind="stable")]
    bounds = np.searchsorted(hi[others], np.arange(n + 1))
    return odometry, [others[bounds[j] : bounds[j + 1]] for j in range(n)]


def stream_graph(
    graph: PoseGraph,
    refine: str = "linear",
    eps: float | None = None,
    checkpoint: Callable[[int, NDArray[np.float64]], None] | None = None,
    checkpoint_every: int = 0,
    **options,
) -> StreamResult:
    """Stream a graph keyframe by keyframe (each constraint as soon as both ends exist),
    reading the whole estimate back after every keyframe; the last one is `exact`.

    With `checkpoint_every = K > 0`, `checkpoint(k, poses)` is called after every K-th
    keyframe `k` with that keyframe's estimate (its time is left out of `seconds`).
    `options` go to `OnlineBackEnd`.
    """
    odometry, arrivals = stream_order(graph)
    backend = OnlineBackEnd(refine=refine, eps=eps, **options)
    n = graph.num_nodes
    info = graph.information
    cov = graph.covariance()
    T_all = graph.T_ik
    T_inv = inverse_batch(T_all)
    kinds = graph.kind
    update_ms = np.zeros(n)
    paused = 0.0
    start = time.perf_counter()
    for j in range(n):
        tic = time.perf_counter()
        if j == 0:
            backend.add_keyframe(SE2(), np.eye(3))
        else:
            e = odometry[j]
            T_prev_new = T_all[e] if graph.edge_k[e] == j else T_inv[e]
            backend._append_keyframe(
                int(graph.edge_i[e]), int(graph.edge_k[e]), T_all[e], info[e], cov[e], T_prev_new
            )
        for e in arrivals[j]:
            backend._add_constraint(
                int(graph.edge_i[e]), int(graph.edge_k[e]), T_all[e], info[e], cov[e],
                EdgeKind(int(kinds[e])),
            )  # fmt: skip
        poses = backend.estimate(exact=j == n - 1)
        update_ms[j] = 1e3 * (time.perf_counter() - tic)
        if checkpoint is not None and checkpoint_every > 0 and (j + 1) % checkpoint_every == 0:
            tic = time.perf_counter()
            checkpoint(j, poses)
            paused += time.perf_counter() - tic
    poses = backend.estimate(exact=True)
    seconds = time.perf_counter() - start - paused
    return StreamResult(poses, update_ms, seconds, chi2(graph, poses), backend.stats)
