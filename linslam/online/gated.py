"""The gated online back-end: the §5 outlier filter deciding what enters the solver.

    backend = GatedBackEnd()                          # OutlierOptions() by default
    backend.add_keyframe(SE2(), np.eye(3))            # keyframe 0: the origin
    k = backend.add_keyframe(T_prev_new, covariance)  # odometry: trusted, always in
    c = backend.add_constraint(i, k, T_ik, covariance)  # a loop closure: tested (§5)
    poses = backend.estimate()                        # (N, 3), what the solver admitted
    backend.remove_constraint(c)                      # the front-end takes it back
    backend.finish()                                  # after the last keyframe

One API with `OnlineBackEnd` (whose `BackEnd` protocol the front-ends drive): keyframes
are numbered `0..N-1` as `add_keyframe` returns them, a constraint is the pose of `k` in
`i`'s frame with its 3x3 covariance over `(x, y, θ)`, and a constraint's id is its arrival
number, odometry included (the edge index in `graph()`; the `OnlineOutlierFilter`'s edge
number). A closure is in the solver exactly while its latest verdict is ADMITTED (every
closure with the gate off) and it has not been removed; flagged ones are kept, with their
reason, in `closures` and `graph()`.

`OnlineBackEnd` cannot take a constraint out, so when a closure leaves the solver (a
verdict revised to REJECTED, or `remove_constraint`) the solver is rebuilt from the
keyframes and the closures still in (O(graph), counted in `rebuilds`): its estimate is
then the one of a back-end that never had the closure.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph, check_spd_3x3
from linslam.online.auxiliary import ODOMETRY_MODELS, AuxiliaryOnlineBackEnd
from linslam.online.backend import OnlineBackEnd
from linslam.outliers.online import OnlineOutlierFilter
from linslam.outliers.options import OutlierOptions, Verdict
from linslam.se2 import SE2, check_pose

#: The gate's settings unless told otherwise.
DEFAULT_OUTLIERS = OutlierOptions()


@dataclass
class Closure:
    """A constraint beyond the odometry chain, and what the gate made of it."""

    id: int
    i: int
    k: int
    T_ik: SE2
    covariance: NDArray[np.float64]
    kind: EdgeKind
    verdict: Verdict = Verdict.ADMITTED
    reason: str = "outlier module off"
    in_solver: bool = False
    removed: bool = False


@dataclass
class BackEndTimings:
    """Seconds spent in the solver and in the outlier filter."""

    solver_s: float = 0.0
    outliers_s: float = 0.0


class GatedBackEnd:
    """`OnlineBackEnd` behind the §5 outlier filter (module docstring).

    Args:
        refine: the solver's stage ("linear", "none", "gauss-newton").
        outliers: the filter's settings; None: no gate (every closure enters).
        odometry_model: "chain" (default): each step an independent constraint;
            "auxiliary": an auxiliary pose per keyframe (`linslam.online.auxiliary`), the
            steps' splits given to `add_keyframe`.
        backend_options: further `OnlineBackEnd` arguments (eps, lag_tolerance, GPS origin).
    """

    #: `add_keyframe` takes the step's drift / registration split (front-ends pass it).
    takes_odometry_split = True

    def __init__(
        self,
        refine: str = "linear",
        outliers: OutlierOptions | None = DEFAULT_OUTLIERS,
        odometry_model: str = "chain",
        **backend_options,
    ) -> None:
        if odometry_model not in ODOMETRY_MODELS:
            raise InputError(
                f"odometry_model must be one of {', '.join(ODOMETRY_MODELS)}, "
                f"not {odometry_model!r}"
            )
        self.refine = refine
        self.odometry_model = odometry_model
        self._backend_options = backend_options
        self.solver = self._new_solver()
        self.filter = OnlineOutlierFilter(outliers) if outliers is not None else None
        self.odometry: list[tuple[SE2, NDArray[np.float64]]] = []
        self._splits: list[tuple[NDArray | None, NDArray | None]] = []  # per keyframe
        self._odometry_ids: list[int] = []  # per keyframe > 0: its odometry's constraint id
        self.closures: list[Closure] = []
        self.gps: list[tuple[int, float, float, float]] = []  # keyframe, lat, lon, sigma
        self.rebuilds = 0
        self.timings = BackEndTimings()
        self._closure_of: dict[int, int] = {}  # constraint id -> index in `closures`
        self._finished = False  # `finish` was called: estimates are exact

    @property
    def num_keyframes(self) -> int:
        return len(self.odometry)

    @property
    def num_constraints(self) -> int:
        """Constraints received, odometry included (the next id)."""
        return max(len(self.odometry) - 1, 0) + len(self.closures)

    # -- arrivals --

    def _new_solver(self) -> OnlineBackEnd | AuxiliaryOnlineBackEnd:
        if self.odometry_model == "auxiliary":
            return AuxiliaryOnlineBackEnd(refine=self.refine, **self._backend_options)
        return OnlineBackEnd(refine=self.refine, **self._backend_options)

    def _solver_keyframe(self, solver, T, covariance, split) -> int:
        if self.odometry_model == "auxiliary":
            return solver.add_keyframe(T, covariance, *split)
        return solver.add_keyframe(T, covariance)

    def add_keyframe(
        self,
        T_prev_new: SE2,
        covariance: np.ndarray,
        drift_covariance: np.ndarray | None = None,
        registration_covariance: np.ndarray | None = None,
    ) -> int:
        """A keyframe with its pose in the previous keyframe's frame (odometry: trusted);
        returns its index. The first call's pose and covariance are ignored. The split of
        the step's covariance into the map's drift and the new keyframe's registration
        error is used by `odometry_model="auxiliary"` only (None: all drift)."""
        if not isinstance(T_prev_new, SE2):
            T_prev_new = SE2.from_array(check_pose(T_prev_new, f"keyframe {self.num_keyframes}"))
        split = (drift_covariance, registration_covariance)
        start = time.perf_counter()
        k = self._solver_keyframe(self.solver, T_prev_new, covariance, split)
        self._splits.append(split)
        self.timings.solver_s += time.perf_counter() - start
        if k > 0:
            self._odometry_ids.append(self.num_constraints)
        self.odometry.append((T_prev_new, np.asarray(covariance, dtype=np.float64)))
        if self.filter is not None:
            start = time.perf_counter()
            if k == 0:
                self.filter.add_keyframe(0)
            else:
                self.filter.add_odometry(k - 1, k, T_prev_new.as_array(), np.linalg.inv(covariance))
            self.timings.outliers_s += time.perf_counter() - start
        return k

    def add_constraint(
        self, i: int, k: int, T_ik: SE2, covariance: np.ndarray, kind: EdgeKind = EdgeKind.LOOP
    ) -> int:
        """A constraint between known keyframes: tested by the gate, in the solver while
        admitted. Returns its id."""
        where = f"constraint {i} -> {k}"
        n = self.num_keyframes
        if not (0 <= int(i) < n and 0 <= int(k) < n):
            raise InputError(f"{where}: both keyframes must exist (there are {n}); add them first")
        if int(i) == int(k):
            raise InputError(f"{where} joins a keyframe to itself; remove it")
        T = T_ik if isinstance(T_ik, SE2) else SE2.from_array(check_pose(T_ik, where))
        cov = check_spd_3x3(covariance, "covariance", where)
        closure = Closure(self.num_constraints, int(i), int(k), T, cov, EdgeKind(int(kind)))
        self._closure_of[closure.id] = len(self.closures)
        self.closures.append(closure)
        if self.filter is None:
            self._enter(closure)
            return closure.id
        start = time.perf_counter()
        edge = self.filter.add_constraint(i, k, T.as_array(), np.linalg.inv(cov), kind)
        assert edge == closure.id  # one numbering: arrival order, odometry included
        closure.verdict, closure.reason = Verdict.PENDING, "not examined yet"
        self.timings.outliers_s += time.perf_counter() - start
        self._apply_changes()
        return closure.id

    def remove_constraint(self, constraint: int) -> None:
        """Take a closure out for good (the front-end withdrew it): it leaves the solver
        and, with the gate on, no longer supports or is re-examined by the filter."""
        index = self._closure_of.get(int(constraint))
        if index is None:
            what = (
                "odometry: the chain cannot lose a link"
                if 0 <= constraint < self.num_constraints
                else f"not one of the {self.num_constraints} constraints received"
            )
            raise InputError(f"constraint {constraint} cannot be removed: it is {what}")
        closure = self.closures[index]
        if closure.removed:
            return
        closure.removed = True
        closure.reason = f"removed by the caller (was: {closure.reason})"
        if self.filter is not None:
            self.filter.withdraw(closure.id)
        if closure.in_solver:
            closure.in_solver = False
            self._rebuild()

    def add_gps(self, keyframe: int, lat_deg: float, lon_deg: float, sigma_m: float) -> None:
        """A GPS fix of a keyframe (`OnlineBackEnd.add_gps`)."""
        self.solver.add_gps(keyframe, lat_deg, lon_deg, sigma_m)
        self.gps.append((keyframe, lat_deg, lon_deg, sigma_m))

    # -- results --

    def estimate(self, exact: bool = False) -> np.ndarray:
        """`(N, 3)` poses from the keyframes and the closures in the solver; after `finish`
        always `exact` (the final estimate equals the batch solve of the graph)."""
        start = time.perf_counter()
        poses = self.solver.estimate(exact=exact or self._finished)
        self.timings.solver_s += time.perf_counter() - start
        return poses

    def verdict(self, constraint: int) -> Verdict:
        """The gate's latest verdict on a constraint (odometry: ADMITTED)."""
        index = self._closure_of.get(int(constraint))
        return Verdict.ADMITTED if index is None else self.closures[index].verdict

    def graph(self) -> PoseGraph:
        """Every constraint received (flagged and removed ones too), edge index = its id."""
        if not self.odometry:
            raise InputError("the gated back-end has no keyframes yet")
        m = self.num_constraints
        ends = np.zeros((m, 2), dtype=np.int64)
        T, info = np.zeros((m, 3)), np.zeros((m, 3, 3))
        kind = np.zeros(m, dtype=np.int8)
        for k, e in enumerate(self._odometry_ids, start=1):
            T_prev_new, cov = self.odometry[k]
            ends[e], T[e], info[e] = (k - 1, k), T_prev_new.as_array(), np.linalg.inv(cov)
            kind[e] = EdgeKind.ODOMETRY
        for c in self.closures:
            ends[c.id], T[c.id], info[c.id] = (
                (c.i, c.k),
                c.T_ik.as_array(),
                np.linalg.inv(c.covariance),
            )
            kind[c.id] = c.kind
        return PoseGraph.from_edges(
            np.arange(self.num_keyframes), ends[:, 0], ends[:, 1], T, information=info, kind=kind
        )

    def finish(self) -> None:
        """After the last keyframe: the extended search for closures still pending (§5);
        estimates from now on are `exact`."""
        self._finished = True
        if self.filter is not None:
            start = time.perf_counter()
            self.filter.resolve_pending()
            self.timings.outliers_s += time.perf_counter() - start
            self._apply_changes()

    # -- the gate --

    def _enter(self, closure: Closure) -> None:
        start = time.perf_counter()
        self.solver.add_constraint(
            closure.i, closure.k, closure.T_ik, closure.covariance, closure.kind
        )
        closure.in_solver = True
        self.timings.solver_s += time.perf_counter() - start

    def _apply_changes(self) -> None:
        assert self.filter is not None
        removed = False
        for change in self.filter.take_changes():
            index = self._closure_of.get(change.edge)
            if index is None:
                continue  # the trusted odometry chain
            closure = self.closures[index]
            if closure.removed:
                continue
            closure.verdict, closure.reason = change.new, change.reason
            if change.new == Verdict.ADMITTED and not closure.in_solver:
                self._enter(closure)
            elif change.new != Verdict.ADMITTED and closure.in_solver:
                closure.in_solver = False
                removed = True
        if removed:
            self._rebuild()

    def _rebuild(self) -> None:
        """Replay the keyframes, the closures still in the solver and the GPS fixes into a
        new back-end (the online back-end cannot take a constraint out)."""
        start = time.perf_counter()
        self.rebuilds += 1
        solver = self._new_solver()
        closures_at: dict[int, list[Closure]] = {}
        for closure in self.closures:
            if closure.in_solver:
                closures_at.setdefault(max(closure.i, closure.k), []).append(closure)
        for k, (T, covariance) in enumerate(self.odometry):
            self._solver_keyframe(solver, T, covariance, self._splits[k])
            for closure in closures_at.get(k, []):
                solver.add_constraint(
                    closure.i, closure.k, closure.T_ik, closure.covariance, closure.kind
                )
        for keyframe, lat, lon, sigma in self.gps:
            solver.add_gps(keyframe, lat, lon, sigma)
        self.solver = solver
        self.timings.solver_s += time.perf_counter() - start
