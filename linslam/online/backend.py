"""The online back-end: keyframes, constraints and GPS fixes arrive one at a time (§2.3).

`OnlineBackEnd` wires three stages over one record of what arrived (`arrivals.Arrivals`):

- the seed's Processes 1 and 2 (`seed.SeedSystem`): coincident sets and the rows of
  `L p = 0`, grown over the arrivals in their order, so that the seed's estimate never
  needs a rebuild; run when the seed is first asked for (its estimate, sets, rows or GPS
  variances) over what arrived since, since `refine="linear"` never reads it;
- the incremental linear estimate (`linear.IncrementalLinear`, `refine="linear"`, the
  default): headings, their joint correction by the translations, then positions, on grown
  factors, equal to the batch's linear stage (tests/test_online.py);
- with GPS fixes at two or more keyframes, the estimate in ENU: the batch's linear GPS
  stages and gate, incrementally (`gps.OnlineGps`).

`refine="none"` (the seed) is solved incrementally too (`seed.SeedSystem.estimate`: the
similarity system on a kept factor, new sets placed along the chain); `"gauss-newton"` is
the batch polish of the graph so far, computed when `estimate()` is called. Keyframes are numbered
`0..N-1` in arrival order (what `add_keyframe` returns); constraints are given with their
3x3 covariance over `(x, y, θ)`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.errors import InputError
from linslam.gps import GeodeticOrigin, GpsMeasurements, GpsOptions, geodetic_to_enu
from linslam.graph import EdgeKind, PoseGraph, check_spd_3x3
from linslam.online.arrivals import Arrivals
from linslam.online.gps import OnlineGps
from linslam.online.linear import (
    CORRECTION_MAX,
    DEFER_TOLERANCE,
    JOINT_GROWTH,
    REWEIGHT_MAX_EXTRA,
    SOLVE_TOLERANCE,
    IncrementalLinear,
    OnlineStats,
)
from linslam.online.seed import SeedSystem
from linslam.rows import Rows
from linslam.se2 import SE2, check_pose, wrap_angle
from linslam.structure import ReducedGraph, SpanningTree

logger = logging.getLogger(__name__)

ONLINE_REFINE_CHOICES = ("none", "linear", "gauss-newton")


@dataclass(frozen=True)
class GpsFix:
    """A GPS fix as it arrived (wired into the equations by linslam.gps, §4.2)."""

    keyframe: int
    lat_deg: float
    lon_deg: float
    sigma_m: float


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
            minimum (a first-order bound checked at every solve; `linslam.online.linear`).
            The final `exact` estimate is exact regardless.
        correction_max: anisotropic information: at most this many lagging constraints are
            corrected by low-rank terms in one step; with more, every weight is refreshed.
        reweight_max_extra: a refresh of every weight with at most this many low-rank terms
            refactorises on the kept symbolic analysis; with more, the factor is rebuilt.
        gps_origin: origin of the local ENU frame of GPS fixes; None: the first fix.
        gps_options: settings of the GPS triangles and gate (`linslam.gps.GpsOptions`).
        joint_headings: `refine="linear"` corrects its headings by the translations, as the
            batch's linear stage (`solve(graph)`); False: the decoupled stages
            (`solve(graph, joint_headings=False)`).
        joint_growth: how often the joint correction is recomputed
            (`linslam.online.linear.JOINT_GROWTH`); 0: at every solve.
        defer_tolerance: `refine="linear"` without GPS: loop closures wait for a later solve
            while the χ² they add at the estimate is at most this fraction of the estimate's
            χ² on the graph it solved (`linslam.online.linear.DEFER_TOLERANCE`), so an
            estimate scores at most `1 + defer_tolerance` times its score on that graph; 0:
            every estimate includes every constraint. `exact` estimates always do.
        solve_tolerance: `refine="linear"`, isotropic translation information: a solve with
            many closures pending may stop once the heading and position least squares are
            each certified within this fraction of their minimum
            (`linslam.online.linear.SOLVE_TOLERANCE`); 0 (default): every solve exact.
        local_solves: `refine="linear"` without GPS, `defer_tolerance` > 0: when the closures
            waiting exceed their budget, first solve only the newest keyframes with the
            older ones held (`linslam.online.window`), kept while the estimate's χ² stays
            within `1 + defer_tolerance` times the last full solve's; False: a full solve.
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
        joint_headings: bool = True,
        joint_growth: float = JOINT_GROWTH,
        defer_tolerance: float = DEFER_TOLERANCE,
        solve_tolerance: float = SOLVE_TOLERANCE,
        local_solves: bool = True,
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
        if not (np.isfinite(joint_growth) and joint_growth >= 0.0):
            raise InputError(f"joint_growth must be a fraction >= 0, not {joint_growth!r}")
        for name, value in (("defer_tolerance", defer_tolerance),
                            ("solve_tolerance", solve_tolerance)):  # fmt: skip
            if not (np.isfinite(value) and value >= 0.0):
                raise InputError(f"{name} must be a fraction >= 0, not {value!r}")
        counts = {"max_extra": max_extra, "correction_max": correction_max,
                  "reweight_max_extra": reweight_max_extra}  # fmt: skip
        for name, value in counts.items():
            least = 1 if name == "max_extra" else 0
            if not (isinstance(value, (int, np.integer)) and value >= least):
                raise InputError(f"{name} must be an integer >= {least}, not {value!r}")
        self.correction_max = int(correction_max)
        self.reweight_max_extra = int(reweight_max_extra)
        self._arrivals = Arrivals()
        self._seed_system = SeedSystem(self._arrivals, eps)
        # Per constraint, what Processes 1-2 read of it, until they have run over it
        # (`_seed`): the keyframe it attached (-1: a closure), that keyframe's step, its
        # covariance. Recording them costs three appends; the processes, most of what the
        # arrival work cost before (docs/decisions.md, "the arrival work ... cut").
        self._seed_done = 0
        self._seed_keyframe = Rows(dtype=np.intp)
        self._seed_step = Rows((3,))
        self._seed_cov = Rows((3, 3))
        self._seed_error: Exception | None = None
        self._linear = IncrementalLinear(
            self._arrivals, max_extra, lag_tolerance, self.correction_max,
            self.reweight_max_extra, joint_headings, joint_growth, defer_tolerance,
            solve_tolerance, bool(local_solves),
        )  # fmt: skip
        self.stats: OnlineStats = self._linear.stats
        self.gps_fixes: list[GpsFix] = []
        # Every fix as it arrived, in ENU: keyframe, east/north, σ.
        self._gps_keyframe = Rows(dtype=np.intp)
        self._gps_enu = Rows((2,))
        self._gps_sigma = Rows()
        self._gps_keyframes: set[int] = set()
        self._gps_cache: tuple[int, GpsMeasurements] | None = None
        self.gps_origin = gps_origin
        self.gps_options = gps_options
        self._gps_estimate: tuple[tuple[int, int, int, bool], NDArray] | None = None
        self._online_gps = OnlineGps(gps_options, joint_headings, joint_growth)
        #: The fixes (`gps_measurements()` order) the GPS gate left out of the last estimate.
        self.gps_rejected: NDArray[np.bool_] | None = None
        self.gps_stats = self._online_gps.stats  # work of the incremental GPS stages
        self._other_estimate: tuple[int, int, NDArray] | None = None

    # --- sizes -----------------------------------------------------------------------------

    @property
    def num_keyframes(self) -> int:
        return self._arrivals.num_keyframes

    @property
    def num_constraints(self) -> int:
        return self._arrivals.num_constraints

    @property
    def num_sets(self) -> int:
        return self._seed.num_sets

    @property
    def _seed(self) -> SeedSystem:
        """The seed's system with Processes 1-2 run over every arrival (in arrival order)."""
        seed = self._seed_system
        if self._seed_error is not None:
            raise self._seed_error
        m = self._arrivals.num_constraints
        keyframe, step, cov = self._seed_keyframe.data, self._seed_step.data, self._seed_cov.data
        try:
            for e in range(self._seed_done, m):
                seed.add_variance(cov[e])
                if keyframe[e] >= 0:
                    seed.add_keyframe(int(keyframe[e]), e, step[e], cov[e])
                else:
                    seed.add_constraint(e)
                self._seed_done = e + 1
        except Exception as error:  # the seed's buffers are partly written: keep refusing
            self._seed_error = error
            raise
        return seed

    # --- arrivals --------------------------------------------------------------------------

    def add_keyframe(self, T_prev_new: SE2, covariance: np.ndarray) -> int:
        """Add a keyframe with its pose in the previous keyframe's frame; returns its index.

        The first call's pose and covariance are ignored: keyframe 0 is the origin.
        """
        n = self.num_keyframes
        if n == 0:
            self._linear.add_first_keyframe()
            self._arrivals.add_keyframe(-1)
            self._seed_system.add_first_keyframe()
            return 0
        where = f"keyframe {n}"
        T = check_pose(T_prev_new, where)
        cov = check_spd_3x3(covariance, "covariance", where)
        self._append_keyframe(n - 1, n, T, np.linalg.inv(cov), cov, T)
        return n

    def _append_keyframe(self, i, k, T_ik, info, cov, T_prev_new) -> None:
        """Keyframe `n`, its odometry constraint stored as `(i, k, T_ik)`, {i, k} = {n-1, n}
        (inputs checked by the caller)."""
        n = self.num_keyframes
        e = self._arrivals.add_constraint(i, k, T_ik, info, EdgeKind.ODOMETRY)
        self._linear.add_weights(e, T_ik, cov, turns=0.0)
        self._linear.add_keyframe(e, T_prev_new)
        self._arrivals.add_keyframe(e)
        self._seed_keyframe.append(n)
        self._seed_step.append(T_prev_new)
        self._seed_cov.append(cov)

    def add_constraint(
        self, i: int, k: int, T_ik: SE2, covariance: np.ndarray, kind: EdgeKind = EdgeKind.LOOP
    ) -> int:
        """Add the pose of keyframe `k` in keyframe `i`'s frame, with its 3x3 covariance;
        returns the constraint's number (arrival order, odometry included)."""
        n = self.num_keyframes
        where = f"constraint {i} -> {k}"
        if not (0 <= int(i) < n and 0 <= int(k) < n):
            raise InputError(f"{where}: both keyframes must exist (there are {n}); add them first")
        if int(i) == int(k):
            raise InputError(f"{where} joins a keyframe to itself; remove it")
        T = check_pose(T_ik, where)
        cov = check_spd_3x3(covariance, "covariance", where)
        return self._add_constraint(int(i), int(k), T, np.linalg.inv(cov), cov, EdgeKind(int(kind)))

    def _add_constraint(self, i, k, T, info, cov, kind) -> int:
        """Process 2 for a constraint between known keyframes (inputs checked by the caller)."""
        turns = self._linear.turns_of(i, k, T)
        e = self._arrivals.add_constraint(i, k, T, info, kind)
        self._linear.add_weights(e, T, cov, turns)
        self._linear.add_constraint(e, i, k)
        self._seed_keyframe.append(-1)
        self._seed_step.append((0.0, 0.0, 0.0))
        self._seed_cov.append(cov)
        return e

    def add_gps(self, keyframe: int, lat_deg: float, lon_deg: float, sigma_m: float) -> None:
        """A GPS fix of a keyframe (§4.2). Once two keyframes have fixes, estimates are in the
        local ENU frame about `gps_origin` (else the first fix). A planar robot's fixes are
        taken at the origin's altitude."""
        self._check_fix(keyframe, (lat_deg, lon_deg), sigma_m)
        if self.gps_origin is None:
            self.gps_origin = GeodeticOrigin(float(lat_deg), float(lon_deg), 0.0)
        east_north = geodetic_to_enu(lat_deg, lon_deg, self.gps_origin.alt_m, self.gps_origin)
        self.gps_fixes.append(GpsFix(int(keyframe), float(lat_deg), float(lon_deg), float(sigma_m)))
        self._append_fix(int(keyframe), east_north[0], float(sigma_m))

    def add_gps_enu(self, keyframe: int, east_m: float, north_m: float, sigma_m: float) -> None:
        """A GPS fix already in the caller's local ENU frame (east, north in metres): for
        fixes that come without geodetic coordinates (a g2o graph with positions). Do not
        mix with `add_gps` unless `gps_origin` is that frame's origin."""
        self._check_fix(keyframe, (east_m, north_m), sigma_m)
        self._append_fix(int(keyframe), np.array([east_m, north_m], dtype=np.float64), sigma_m)

    def _check_fix(self, keyframe: int, where: tuple[float, float], sigma_m: float) -> None:
        if not 0 <= int(keyframe) < self.num_keyframes:
            raise InputError(f"GPS fix for keyframe {keyframe}, which does not exist yet")
        if not (np.all(np.isfinite(where)) and np.isfinite(sigma_m)):
            raise InputError(f"GPS fix of keyframe {keyframe} is not finite")
        if sigma_m <= 0.0:
            raise InputError(f"GPS fix of keyframe {keyframe}: sigma_m must be positive")

    def _append_fix(self, keyframe: int, east_north: NDArray, sigma_m: float) -> None:
        self._gps_keyframe.append(keyframe)
        self._gps_enu.append(east_north)
        self._gps_sigma.append(float(sigma_m))
        self._gps_keyframes.add(keyframe)

    # --- the estimate ----------------------------------------------------------------------

    def estimate(self, exact: bool = False) -> np.ndarray:
        """`(N, 3)` poses of every keyframe so far, keyframe order, keyframe 0 at identity.

        Headings, and positions with isotropic translation information, are always the exact
        least-squares solution of the graph so far. With anisotropic information the
        positions are exact for lagged weights whose effect on the objective is bounded by
        `lag_tolerance` (`linslam.online.linear`), and polished to round-off when `exact`.
        """
        if self.num_keyframes == 0:
            return np.zeros((0, 3))
        if len(self._gps_keyframes) >= 2:
            return self._estimate_with_gps(exact)
        if self.refine != "linear":
            return self._batch_stage_estimate()
        return self._linear.estimate(exact)

    def estimate_changes(self, exact: bool = False) -> tuple[int, np.ndarray]:
        """`(first, poses)`: the estimate of keyframes `first..N-1`, those whose pose may have
        changed since the last call; keyframes before `first` keep the poses it returned.

        The lazy read-back of a trajectory: after a keyframe that brought no solve only the
        new keyframes are read (O(1)), after a solve all of them. With GPS or another
        `refine` every call returns every keyframe (`first = 0`).
        """
        if self.num_keyframes == 0:
            return 0, np.zeros((0, 3))
        if len(self._gps_keyframes) >= 2 or self.refine != "linear":
            return 0, self.estimate(exact)
        return self._linear.changes(exact)

    def waiting_constraints(self) -> NDArray[np.intp]:
        """Arrival numbers of the loop closures the last estimate left for a later solve
        (`defer_tolerance`; `refine="linear"` without GPS, else none): that estimate is the
        one of the graph without them."""
        if len(self._gps_keyframes) >= 2 or self.refine != "linear":
            return np.zeros(0, dtype=np.intp)
        return self._linear.waiting()

    def gps_measurements(self) -> GpsMeasurements | None:
        """The fixes so far in ENU (repeated fixes of a keyframe fused), or None; kept until
        another fix arrives (each fix was converted to ENU once, on arrival)."""
        count = self._gps_keyframe.n
        if count == 0:
            return None
        if self._gps_cache is None or self._gps_cache[0] != count:
            gps = GpsMeasurements.from_fixes(
                self._gps_keyframe.view, self._gps_enu.view, self._gps_sigma.view
            )
            self._gps_cache = (count, gps)
        return self._gps_cache[1]

    def _estimate_with_gps(self, exact: bool = False) -> NDArray:
        """With GPS the estimate is in ENU. `refine="linear"`: the batch's linear GPS stages
        and gate (§4.2), incrementally (`linslam.online.gps`); `"none"`: the seed with the
        §4.2 triangles, incrementally (`linslam.online.seed`), aligned to the fixes;
        `"gauss-newton"` solves the graph so far in batch. Cached until something arrives."""
        key = (self.num_keyframes, self.num_constraints, self._gps_keyframe.n, exact)
        if self._gps_estimate is not None and self._gps_estimate[0] == key:
            return self._gps_estimate[1].copy()
        gps = self.gps_measurements()
        if self.refine == "linear":
            a = self._arrivals
            w_theta, mu, kappa = self._linear.gps_weights()
            poses, self.gps_rejected = self._online_gps.estimate(
                a.ei.view, a.ek.view, a.T.view, 1.0 / self._seed.var.view, w_theta, mu, kappa,
                a.chain_edge.view, gps, self.graph, exact,
            )  # fmt: skip
            poses[:, 2] = wrap_angle(poses[:, 2])
        elif self.refine == "none":  # the seed has no gate: every fix
            poses = self._seed.estimate(gps, self.gps_options)
            self.gps_rejected = np.zeros(len(gps), dtype=bool)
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

        poses = self.seed_estimate()
        if self.refine == "gauss-newton":
            graph = self.graph()
            poses = express_in_frame_of(refine_linear(graph, poses), 0)
            poses, _ = gauss_newton(graph, poses, anchor=0)
            poses = express_in_frame_of(poses, 0)
        self._other_estimate = (*key, poses)
        return poses.copy()

    # --- the seed and the graph so far -----------------------------------------------------

    def spanning_tree(self) -> SpanningTree:
        """The chain as the batch's `SpanningTree` (the predecessor is the previous keyframe)."""
        return self._seed.spanning_tree()

    def reduced_graph(self) -> ReducedGraph:
        """The coincident sets and re-expressed constraints built on arrival (§2.3)."""
        return self._seed.reduced_graph()

    def similarity_system(self):
        """`L p = 0` as appended by Processes 1 and 2 (rows in arrival order)."""
        return self._seed.similarity_system()

    def seed_estimate(self) -> NDArray[np.float64]:
        """The seed's poses (§2-§6), keyframe 0 at identity, solved incrementally on the
        online buffers (`linslam.online.seed`)."""
        return self._seed.estimate()

    @property
    def seed_stats(self):
        """The work of the incremental seed solve (`linslam.online.chain.SolveStats`)."""
        return self._seed_system.stats

    def graph(self) -> PoseGraph:
        """The pose graph so far (keyframe ids 0..N-1, constraints in arrival order)."""
        return self._arrivals.graph()
