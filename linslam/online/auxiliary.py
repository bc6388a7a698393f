"""The online back-end with an auxiliary pose per keyframe (`linslam.auxiliary`'s model).

A scan-to-map odometry errs per step by `a_k - a_{k-1} + w_k` (registration error plus the
map's drift); as a pose graph that is exact with one more pose per keyframe: the odometry
between auxiliary poses `y` with the drift's covariance `Σ_w`, a tie from each keyframe `x_k`
to `y_k` with the registration error's `Σ_a`. `AuxiliaryOnlineBackEnd` streams that graph
through an `OnlineBackEnd`, keeping the caller in keyframe indices: the keyframes, the
closures, the GPS fixes and the estimate are those of `x`.

The inner back-end places every new node by one odometry constraint to the node before it
(its pendant chains), but the model is a comb (`y_k` hangs off `y_{k-1}`, `x_k` off `y_k`).
Internal order: `x_0 = y_0` at 0, then `y_k` at `2k - 1` and `x_k` at `2k`. `x_k` arrives
tied to `y_k` (the node before it: a chain link); `y_k` arrives linked to `x_{k-1}` by a
*placeholder* whose information is `PLACEHOLDER_SHARE` of the step's, placing `y_k` at
`y_{k-1} ⊕ step` of the last estimate, and the drift constraint `y_{k-1} → y_k` follows as a
constraint (a low-rank term). At the placement every one of these links has residual 0,
so adding them leaves the estimate where it is: the drift constraints wait in this layer and
enter just before the next closure, fix or exact estimate, and a keyframe that brings
neither costs what it costs the chain (a composition, no solve). The placeholder changes
the graph's information by its share, so the estimate differs from the comb's by that order
(tests: 1e-6 relative).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linslam.errors import InputError
from linslam.gps import GpsMeasurements
from linslam.graph import EdgeKind, PoseGraph, check_spd_3x3
from linslam.online.backend import OnlineBackEnd
from linslam.se2 import SE2, between_batch, check_pose, compose_batch
from linslam.structure import ReducedGraph, grow_spanning_tree, merge_coincident

#: The placeholder link's information as a share of the step's: small enough that the
#: estimate is the comb's to this order, large enough to keep every factor positive
#: definite in double precision (1e-6 of an information of at most ~1e10 is far above
#: round-off of the sums it enters).
PLACEHOLDER_SHARE = 1e-6

ODOMETRY_MODELS = ("chain", "auxiliary")


def keyframe_node(k: int) -> int:
    """The inner back-end's node of keyframe `x_k`."""
    return 2 * k


def auxiliary_node(k: int) -> int:
    """The inner back-end's node of auxiliary pose `y_k` (keyframe 0 is its own)."""
    return max(2 * k - 1, 0)


class AuxiliaryOnlineBackEnd:
    """`OnlineBackEnd`'s interface over the auxiliary-pose graph (module docstring).

    `add_keyframe(T, covariance, drift_covariance, registration_covariance)`: the step's
    marginal covariance `V` and its split (`Σ_w`, and `Σ_a` of the new keyframe; the caller
    estimates them, e.g. `frontends.uncertainty.CausalOdometrySplit`). Without a split the
    step is all drift (the chain). Keyframe 0 has no registration error of its own: step 1's
    drift constraint carries keyframe 1's `Σ_a` once more in its place, so that every step
    still claims `V`. Only `refine="linear"` (the tie of a keyframe to its auxiliary pose
    would form coincident sets of the seed's, §2.3, that are not the keyframes').

    Args: those of `OnlineBackEnd`.
    """

    def __init__(self, refine: str = "linear", **options) -> None:
        if refine != "linear":
            raise InputError(
                f"the auxiliary odometry model runs with refine='linear' only, not {refine!r}: "
                "use odometry_model 'chain' for the seed or Gauss-Newton online"
            )
        self.refine = refine
        self._eps = options.get("eps")
        self.inner = OnlineBackEnd(refine=refine, **options)
        self._n = 0
        self._poses: NDArray[np.float64] | None = None  # the inner estimate last read
        # the keyframe graph as it arrived (for `reduced_graph`): ends, T, covariance, kind
        self._ends: list[tuple[int, int]] = []
        self._T: list[NDArray[np.float64]] = []
        self._cov: list[NDArray[np.float64]] = []
        self._kind: list[int] = []
        self._outer_of: dict[int, int] = {}  # inner constraint number -> keyframe graph's
        self._pending: list[tuple[int, int, SE2, NDArray[np.float64]]] = []  # drift links

    # --- sizes and the inner back-end's counters -------------------------------------------

    @property
    def num_keyframes(self) -> int:
        return self._n

    @property
    def num_constraints(self) -> int:
        return len(self._ends)

    @property
    def stats(self):
        return self.inner.stats

    @property
    def gps_stats(self):
        return self.inner.gps_stats

    @property
    def gps_origin(self):
        return self.inner.gps_origin

    @property
    def gps_rejected(self) -> NDArray[np.bool_] | None:
        """The fixes (`gps_measurements()` order) the GPS gate left out of the last estimate."""
        return self.inner.gps_rejected

    # --- arrivals --------------------------------------------------------------------------

    def add_keyframe(
        self,
        T_prev_new: SE2,
        covariance: np.ndarray,
        drift_covariance: np.ndarray | None = None,
        registration_covariance: np.ndarray | None = None,
    ) -> int:
        """Keyframe `k` with its step from `k - 1` (covariance `V`) and the split of `V`
        (class docstring); returns `k`. The first call's arguments are ignored."""
        k = self._n
        if k == 0:
            self.inner.add_keyframe(SE2(), np.eye(3))
            self._n = 1
            return 0
        where = f"keyframe {k}"
        T = SE2.from_array(check_pose(T_prev_new, where))
        V = check_spd_3x3(covariance, "covariance", where)
        if drift_covariance is None:
            drift, registration = V, None
        else:
            if registration_covariance is None:
                raise InputError(f"{where}: a drift covariance needs its registration covariance")
            drift = check_spd_3x3(drift_covariance, "drift covariance", where)
            registration = check_spd_3x3(registration_covariance, "registration covariance", where)
        if k == 1 and registration is not None:
            drift = drift + registration  # keyframe 0's Σ_a, which has no tie of its own
        step = T.as_array()
        if k == 1:
            self.inner.add_keyframe(T, drift)
        else:
            self.inner.add_keyframe(SE2.from_array(self._placeholder(k, step)),
                                    V / PLACEHOLDER_SHARE)  # fmt: skip
            self._pending.append((auxiliary_node(k - 1), auxiliary_node(k), T, drift))
        tie = registration if registration is not None else 1e-6 * np.trace(V) / 3 * np.eye(3)
        self.inner.add_keyframe(SE2(), tie)  # x_k at y_k: y_k⁻¹ x_k = identity
        self._record(k - 1, k, step, V, EdgeKind.ODOMETRY)
        self._n = k + 1
        return k

    def _placeholder(self, k: int, step: NDArray[np.float64]) -> NDArray[np.float64]:
        """`x_{k-1}⁻¹ y_k` with `y_k = y_{k-1} ⊕ step` in the last estimate read (its drift
        constraint then has χ² 0 where the inner back-end places `y_k`)."""
        x, y = keyframe_node(k - 1), auxiliary_node(k - 1)
        p = self._poses
        if p is None or len(p) <= x:
            return step
        return compose_batch(between_batch(p[x : x + 1], p[y : y + 1]), step[None])[0]

    def add_constraint(
        self, i: int, k: int, T_ik: SE2, covariance: np.ndarray, kind: EdgeKind = EdgeKind.LOOP
    ) -> int:
        """A constraint between keyframes `i` and `k`; returns its number in the keyframe
        graph (arrival order, odometry included)."""
        n = self._n
        where = f"constraint {i} -> {k}"
        if not (0 <= int(i) < n and 0 <= int(k) < n):
            raise InputError(f"{where}: both keyframes must exist (there are {n}); add them first")
        self._flush()
        e = self.inner.add_constraint(
            keyframe_node(int(i)), keyframe_node(int(k)), T_ik, covariance, kind
        )
        self._outer_of[e] = len(self._ends)
        T = check_pose(T_ik, where)
        return self._record(int(i), int(k), T, np.asarray(covariance, float), kind)

    def _flush(self) -> None:
        """The drift constraints held back since the last closure, fix or exact estimate."""
        for i, k, T, drift in self._pending:
            self.inner.add_constraint(i, k, T, drift, EdgeKind.ODOMETRY)
        self._pending.clear()

    def _record(self, i, k, T, cov, kind) -> int:
        self._ends.append((i, k))
        self._T.append(np.asarray(T, dtype=np.float64))
        self._cov.append(np.asarray(cov, dtype=np.float64))
        self._kind.append(int(kind))
        return len(self._ends) - 1

    def add_gps(self, keyframe: int, lat_deg: float, lon_deg: float, sigma_m: float) -> None:
        self._check_keyframe(keyframe)
        self._flush()
        self.inner.add_gps(keyframe_node(int(keyframe)), lat_deg, lon_deg, sigma_m)

    def add_gps_enu(self, keyframe: int, east_m: float, north_m: float, sigma_m: float) -> None:
        self._check_keyframe(keyframe)
        self._flush()
        self.inner.add_gps_enu(keyframe_node(int(keyframe)), east_m, north_m, sigma_m)

    def _check_keyframe(self, keyframe: int) -> None:
        if not 0 <= int(keyframe) < self._n:
            raise InputError(f"GPS fix for keyframe {keyframe}, which does not exist yet")

    # --- the estimate ----------------------------------------------------------------------

    def estimate(self, exact: bool = False) -> NDArray[np.float64]:
        """`(N, 3)` the keyframes' poses (`OnlineBackEnd.estimate` of the auxiliary graph)."""
        if self._n == 0:
            return np.zeros((0, 3))
        if exact:
            self._flush()
        self._poses = self.inner.estimate(exact)
        return self._poses[0::2].copy()

    def estimate_changes(self, exact: bool = False) -> tuple[int, NDArray[np.float64]]:
        """`(first, poses)` of the keyframes that may have changed since the last call
        (`OnlineBackEnd.estimate_changes`)."""
        if self._n == 0:
            return 0, np.zeros((0, 3))
        if exact:
            self._flush()
        first, changed = self.inner.estimate_changes(exact)
        if self._poses is None or first == 0:
            self._poses = changed.copy()
        else:
            self._poses = np.concatenate([self._poses[:first], changed])
        outer = (first + 1) // 2
        return outer, self._poses[2 * outer :: 2].copy()

    def waiting_constraints(self) -> NDArray[np.intp]:
        """Closures (keyframe graph numbers) the last estimate left for a later solve."""
        waiting = [
            self._outer_of[e] for e in self.inner.waiting_constraints() if e in self._outer_of
        ]
        return np.asarray(waiting, dtype=np.intp)

    def gps_measurements(self) -> GpsMeasurements | None:
        """The fixes so far in ENU, at keyframe indices."""
        gps = self.inner.gps_measurements()
        if gps is None:
            return None
        return GpsMeasurements(gps.keyframe // 2, gps.enu_m, gps.sigma_m)

    # --- the graphs ------------------------------------------------------------------------

    def graph(self) -> PoseGraph:
        """The keyframe graph so far (the steps with their marginal covariance `V`)."""
        if self._n == 0:
            raise InputError("the online back-end has no keyframes yet")
        ends = np.asarray(self._ends, dtype=np.intp).reshape(-1, 2)
        return PoseGraph.from_edges(
            np.arange(self._n), ends[:, 0], ends[:, 1],
            np.asarray(self._T).reshape(-1, 3),
            information=np.linalg.inv(np.asarray(self._cov).reshape(-1, 3, 3)),
            kind=np.asarray(self._kind, dtype=np.int8),
        )  # fmt: skip

    def auxiliary_graph(self) -> PoseGraph:
        """The graph the inner back-end solves (`2N - 1` nodes, placeholders included)."""
        self._flush()
        return self.inner.graph()

    def reduced_graph(self) -> ReducedGraph:
        """The keyframes' coincident sets (§2.3), as the batch forms them on `graph()`."""
        graph = self.graph()
        return merge_coincident(graph, grow_spanning_tree(graph), self._eps)
