"""Baselines run on the same pose graph as linslam: chained odometry and GTSAM (LM, LAGO, iSAM2).

Every baseline takes a `linslam.graph.PoseGraph` and returns `(N, 3)` poses in keyframe order,
expressed in the frame of the first keyframe (identity there), with its timing. With GPS,
`gtsam_lm_gps` and `gtsam_isam2_stream(..., gps=...)` add one translation prior per fix
(`PoseTranslationPrior2D`: the keyframe's position in ENU, isotropic with the fix's σ, the
prior linslam's refinement stages use) and answer in ENU, without a prior on keyframe 0.

GTSAM conventions used here (checked against GTSAM's source and by `tests/test_baselines.py`):

- Keys are keyframe *indices* `0 … N-1`, so LAGO's "odometric path" (consecutive keys) is the
  odometry chain.
- A constraint becomes `BetweenFactorPose2(i, k, T_ik)`, whose error is
  `Log(T_ik⁻¹ · T_i⁻¹ · T_k)`. Pose2's tangent is ordered `(x, y, θ)` (`Pose2::Logmap` returns
  `(v_x, v_y, ω)`), the same order as g2o's information matrix, so the FULL information
  matrix goes into `noiseModel.Gaussian.Information` unchanged.
- GTSAM's own error (`NonlinearFactorGraph.error`) is `½ Σ ‖Log(…)‖²_Ω`: half a sum, and over
  the Pose2 logarithm rather than g2o's `(x, y, θ)` coordinates. It is therefore NOT g2o's χ²,
  not even doubled, away from zero residuals (DESIGN.md, "Cost definition"). We report both.
- The gauge is fixed by a tight prior on keyframe 0 at identity (σ = 1e-6 m, rad); the prior is
  left out of the reported GTSAM error (it is ~0 at any optimum anyway).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from linslam.cost import chi2
from linslam.errors import GraphError, format_node_list
from linslam.gps import GpsMeasurements, align_to_fixes
from linslam.graph import PoseGraph
from linslam.online import StreamResult
from linslam.se2 import SE2, align_batch, compose_batch, inverse_batch, rotate_batch, wrap_angle
from linslam.structure import grow_spanning_tree

logger = logging.getLogger(__name__)

Factorization = Literal["cholesky", "qr", "auto"]

#: σ of the prior that fixes keyframe 0 at identity (m and rad). Tight enough to act as a hard
#: gauge constraint, loose enough (information 1e12) to keep the normal equations well scaled.
PRIOR_SIGMA = 1e-6

#: Levenberg-Marquardt stopping rule. The defaults of GTSAM (relative 1e-5, absolute 1e-5) stop
#: one iteration earlier on city10000 with the same χ² to 9 digits (511.98516); we use tight
#: tolerances so that "LM's optimum" really is converged, at the cost of that one iteration
#: (measured: 6 → 7 iterations, 1.15 s → 1.35 s on city10000). See `benchmarks/solve_speed.py`.
LM_RELATIVE_ERROR_TOL = 1e-10
LM_ABSOLUTE_ERROR_TOL = 1e-9
LM_MAX_ITERATIONS = 200

#: g2o χ² at g2o's own optimum for the shared data sets (DESIGN.md: polished to convergence from
#: several starts), keyed by file stem. GTSAM's optimum scores a little above these (its cost is
#: the Pose2 logarithm, not g2o's coordinates).
REFERENCE_CHI2_OPTIMA: dict[str, float] = {
    "intel": 45.0047,
    "manhattan": 3549.04,
    "city10000": 511.985,
    "kitti_00": 98.322,
}


# --- results ------------------------------------------------------------------------------


@dataclass(frozen=True)
class BaselineResult:
    """Poses from one baseline and what it cost.

    Attributes:
        name: the method, e.g. "gtsam-lm".
        poses: `(N, 3)` poses in keyframe order, first keyframe at identity.
        seconds: the method's own work (for GTSAM: optimisation only, not graph building).
        build_seconds: building GTSAM's factor graph and initial values (0 for numpy methods).
        iterations: optimiser iterations, where the method iterates.
        gtsam_error: GTSAM's own error `½ Σ ‖Log‖²_Ω` at `poses` (between factors only), where
            GTSAM produced the result; see `costs_of` for any poses.
    """

    name: str
    poses: NDArray[np.float64]
    seconds: float
    build_seconds: float = 0.0
    iterations: int | None = None
    gtsam_error: float | None = None


@dataclass(frozen=True, kw_only=True)
class Isam2StreamResult(StreamResult):
    """iSAM2 fed keyframe by keyframe: `StreamResult` (`update_ms`: each keyframe's `update`
    plus the read-back; `seconds`: factor building, updates and the final estimate), and

    Attributes:
        newest_poses: `(N, 3)` the newest keyframe's estimate read back right after its update
            (what an online system would have used at that moment).
        factorization: the one that produced the result ("cholesky" or "qr").
        restarted: True when Cholesky failed and the stream was rerun with QR.
    """

    newest_poses: NDArray[np.float64]
    factorization: str
    restarted: bool = False
    gtsam_error: float | None = None
    name: str = "gtsam-isam2"


@dataclass(frozen=True)
class Costs:
    """Both costs of one set of poses: g2o's χ² (what everyone is scored on) and GTSAM's error."""

    chi2: float
    gtsam_error: float


# --- helpers ------------------------------------------------------------------------------


def _in_first_frame(poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """Re-express poses so that the first one is exactly the identity."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    return align_batch(poses, SE2.from_array(poses[0]).inverse())


def _between_factors(graph: PoseGraph):  # -> gtsam.NonlinearFactorGraph
    import gtsam

    factors = gtsam.NonlinearFactorGraph()
    edges = zip(graph.edge_i, graph.edge_k, graph.T_ik, graph.information, strict=True)
    for i, k, T, info in edges:
        noise = gtsam.noiseModel.Gaussian.Information(info)
        factors.add(gtsam.BetweenFactorPose2(int(i), int(k), gtsam.Pose2(*T), noise))
    return factors


def _prior_on_first():  # -> gtsam.PriorFactorPose2
    import gtsam

    noise = gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)
    return gtsam.PriorFactorPose2(0, gtsam.Pose2(0.0, 0.0, 0.0), noise)


def _values_of(poses: NDArray[np.float64]):  # -> gtsam.Values
    import gtsam

    values = gtsam.Values()
    for n, (x, y, theta) in enumerate(np.asarray(poses, dtype=np.float64)):
        values.insert(n, gtsam.Pose2(x, y, theta))
    return values


def _poses_of(values, num_nodes: int) -> NDArray[np.float64]:
    import gtsam

    keys = np.asarray(list(values.keys()))
    if len(keys) != num_nodes or np.any(keys != np.arange(num_nodes)):
        raise GraphError(f"GTSAM returned {len(keys)} poses for {num_nodes} keyframes")
    return np.asarray(gtsam.utilities.extractPose2(values), dtype=np.float64).reshape(-1, 3)


def gtsam_error(graph: PoseGraph, poses: NDArray[np.float64]) -> float:
    """GTSAM's own error `½ Σ ‖Log(T_ik⁻¹ T_i⁻¹ T_k)‖²_Ω` of `(N, 3)` poses (no prior)."""
    return float(_between_factors(graph).error(_values_of(poses)))


def costs_of(graph: PoseGraph, poses: NDArray[np.float64]) -> Costs:
    """g2o's χ² and GTSAM's own error of the same poses (they differ; DESIGN.md)."""
    return Costs(chi2=chi2(graph, poses), gtsam_error=gtsam_error(graph, poses))


# --- odometry -----------------------------------------------------------------------------


def _spanning_tree(graph: PoseGraph) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Parent of every keyframe and the pose of each keyframe in its parent's frame: the
    predecessor tree of linslam's solver (`linslam.structure.grow_spanning_tree`), grown in
    keyframe order; when the odometry chain is complete this is exactly the chain `0-1-2-…`.

    Raises:
        GraphError: the graph is not connected (names the keyframes that cannot be reached).
    """
    try:
        tree = grow_spanning_tree(graph)
    except GraphError as error:
        missing = np.asarray(error.nodes, dtype=np.int64)
        raise GraphError(
            f"the graph is not connected: keyframes {format_node_list(missing)} cannot be "
            f"reached from keyframe {graph.node_ids[0]}; add constraints or solve the parts apart",
            missing,
        ) from None
    return tree.parent, tree.T_parent_node


def require_connected(graph: PoseGraph) -> None:
    """Raise `GraphError` naming the unreachable keyframes when the graph is not connected.

    GTSAM would otherwise fail deep inside (LAGO: `IndexError: map::at`; LM: an indeterminate
    linear system).
    """
    _spanning_tree(graph)


def odometry_poses(graph: PoseGraph) -> NDArray[np.float64]:
    """Chain the odometry constraints from identity at the first keyframe.

    Uses the constraints between consecutive keyframes (either direction); where that chain is
    broken, a spanning tree grown in keyframe order (`_spanning_tree`).

    Returns:
        `(N, 3)` poses in keyframe order, first keyframe at identity.

    Raises:
        GraphError: the graph is not connected.
    """
    parent, T_parent_child = _spanning_tree(graph)
    n = graph.num_nodes
    poses = np.zeros((n, 3))
    if n == 1:
        return poses
    if np.all(parent[1:] == np.arange(n - 1)):
        # A chain: headings are a cumulative sum (unwrapped, then wrapped), positions a
        # cumulative sum of the steps rotated by the heading of their start.
        step = T_parent_child[1:]
        heading = np.concatenate([[0.0], np.cumsum(step[:, 2])])
        offsets = rotate_batch(heading[:-1], step[:, :2])
        poses[1:, :2] = np.cumsum(offsets, axis=0)
        poses[:, 2] = wrap_angle(heading)
        return poses
    # A general tree: one batch per depth, parents always one level up.
    depth = np.zeros(n, dtype=np.intp)
    for child in _placement_order(parent):
        depth[child] = depth[parent[child]] + 1
    for level in range(1, int(depth.max()) + 1):
        nodes = np.flatnonzero(depth == level)
        poses[nodes] = compose_batch(poses[parent[nodes]], T_parent_child[nodes])
    return poses


def _placement_order(parent: NDArray[np.intp]) -> list[int]:
    """Non-root nodes ordered so that every parent comes before its children."""
    children: list[list[int]] = [[] for _ in range(len(parent))]
    for child in range(1, len(parent)):
        children[parent[child]].append(child)
    order, stack = [], [0]
    while stack:
        node = stack.pop()
        if node:
            order.append(node)
        stack.extend(children[node])
    return order


def odometry_baseline(graph: PoseGraph) -> BaselineResult:
    """`odometry_poses` as a timed result."""
    start = time.perf_counter()
    poses = odometry_poses(graph)
    return BaselineResult("odometry", poses, time.perf_counter() - start)


# --- GTSAM Levenberg-Marquardt ------------------------------------------------------------


def gtsam_levenberg_marquardt(
    graph: PoseGraph,
    initial_poses: NDArray[np.float64],
    *,
    name: str = "gtsam-lm",
    relative_error_tol: float = LM_RELATIVE_ERROR_TOL,
    absolute_error_tol: float = LM_ABSOLUTE_ERROR_TOL,
    max_iterations: int = LM_MAX_ITERATIONS,
) -> BaselineResult:
    """GTSAM Levenberg-Marquardt on the graph, started from `initial_poses`.

    Args:
        graph: the pose graph (full information matrices are used).
        initial_poses: `(N, 3)` start, keyframe order, any frame (re-expressed in the first
            keyframe's frame before the start, so the gauge prior holds from iteration 0).

    Returns:
        poses in the first keyframe's frame; `seconds` is `optimize()` alone, `build_seconds`
        the factor graph and initial values; `gtsam_error` GTSAM's error at the result.
    """
    import gtsam

    initial = np.asarray(initial_poses, dtype=np.float64).reshape(-1, 3)
    if initial.shape != (graph.num_nodes, 3):
        raise GraphError(f"{len(initial)} initial poses for {graph.num_nodes} keyframes")
    require_connected(graph)
    gauge = gtsam.NonlinearFactorGraph()
    gauge.add(_prior_on_first())
    tolerances = (relative_error_tol, absolute_error_tol, max_iterations)
    result = _levenberg_marquardt(graph, gauge, _in_first_frame(initial), name, *tolerances)
    return replace(result, poses=_in_first_frame(result.poses))


def _levenberg_marquardt(
    graph: PoseGraph,
    extra,  # gtsam.NonlinearFactorGraph: priors beside the between factors
    initial: NDArray[np.float64],
    name: str,
    relative_error_tol: float,
    absolute_error_tol: float,
    max_iterations: int,
) -> BaselineResult:
    """GTSAM LM on the between factors of `graph` and the factors `extra`, from `initial`;
    `gtsam_error` over the between factors alone."""
    import gtsam

    start = time.perf_counter()
    between = _between_factors(graph)
    factors = gtsam.NonlinearFactorGraph(between)
    factors.push_back(extra)
    values = _values_of(initial)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(relative_error_tol)
    params.setAbsoluteErrorTol(absolute_error_tol)
    params.setMaxIterations(max_iterations)
    optimizer = gtsam.LevenbergMarquardtOptimizer(factors, values, params)
    built = time.perf_counter()
    result = optimizer.optimize()
    done = time.perf_counter()
    logger.info("%s: %d iterations, %.3f s", name, optimizer.iterations(), done - built)
    return BaselineResult(
        name=name,
        poses=_poses_of(result, graph.num_nodes),
        seconds=done - built,
        build_seconds=built - start,
        iterations=int(optimizer.iterations()),
        gtsam_error=float(between.error(result)),
    )


def gtsam_lm_from_odometry(graph: PoseGraph, **lm_options) -> BaselineResult:
    """GTSAM LM started from chained odometry (`odometry_poses`)."""
    return gtsam_levenberg_marquardt(
        graph, odometry_poses(graph), name="gtsam-lm-odometry", **lm_options
    )


def _gps_priors(gps: GpsMeasurements, fixes: NDArray[np.intp] | None = None):
    """One `PoseTranslationPrior2D` per fix (those indexed by `fixes`, else all): the
    keyframe's ENU position, isotropic with the fix's σ. -> `gtsam.NonlinearFactorGraph`"""
    import gtsam

    factors = gtsam.NonlinearFactorGraph()
    for f in range(len(gps)) if fixes is None else fixes:
        noise = gtsam.noiseModel.Isotropic.Sigma(2, float(gps.sigma_m[f]))
        factors.add(gtsam.PoseTranslationPrior2D(int(gps.keyframe[f]), gps.enu_m[f], noise))
    return factors


def aligned_to_fixes(poses: NDArray[np.float64], gps: GpsMeasurements) -> NDArray[np.float64]:
    """`(N, 3)` poses moved by the rigid motion that best fits their keyframes to the fixes."""
    theta, t = align_to_fixes(poses[:, :2], gps)
    return align_batch(poses, SE2.from_xy_theta(float(t[0]), float(t[1]), theta))


def gtsam_lm_gps(
    graph: PoseGraph,
    gps: GpsMeasurements,
    *,
    relative_error_tol: float = LM_RELATIVE_ERROR_TOL,
    absolute_error_tol: float = LM_ABSOLUTE_ERROR_TOL,
    max_iterations: int = LM_MAX_ITERATIONS,
    initial_poses: NDArray[np.float64] | None = None,
) -> BaselineResult:
    """GTSAM LM on the graph plus a translation prior per GPS fix (`_gps_priors`), started
    from chained odometry (or `initial_poses`) moved rigidly onto the fixes; the fixes fix
    the frame (ENU), so keyframe 0 has no prior. `gtsam_error` is over the between factors
    only, as elsewhere.
    """

    if len(gps) < 2:
        raise GraphError(f"GTSAM LM with GPS needs fixes at two or more keyframes, not {len(gps)}")
    require_connected(graph)
    chained = odometry_poses(graph) if initial_poses is None else initial_poses
    start = aligned_to_fixes(chained, gps)
    tolerances = (relative_error_tol, absolute_error_tol, max_iterations)
    return _levenberg_marquardt(graph, _gps_priors(gps), start, "gtsam-lm-gps", *tolerances)


# --- GTSAM LAGO ---------------------------------------------------------------------------


def _diagonal_between_factors(graph: PoseGraph):  # -> gtsam.NonlinearFactorGraph
    """Between factors with the diagonal noise LAGO requires.

    σ = square root of the covariance's diagonal (the marginal standard deviations of x, y, θ,
    i.e. the information matrix inverted first, then its off-diagonal terms dropped). On files
    with diagonal information (city10000) this is the exact model.
    """
    import gtsam

    sigmas = np.sqrt(np.einsum("mii->mi", graph.covariance()))
    factors = gtsam.NonlinearFactorGraph()
    for i, k, T, sigma in zip(graph.edge_i, graph.edge_k, graph.T_ik, sigmas, strict=True):
        noise = gtsam.noiseModel.Diagonal.Sigmas(sigma)
        factors.add(gtsam.BetweenFactorPose2(int(i), int(k), gtsam.Pose2(*T), noise))
    return factors


def gtsam_lago(graph: PoseGraph) -> BaselineResult:
    """GTSAM's LAGO (linear approximation for graph optimisation, Carlone et al. 2014).

    Diagonal noise models from the covariance diagonal (`_diagonal_between_factors`); the
    odometric path (consecutive keys) as LAGO's spanning tree when the odometry chain is
    complete, else GTSAM's minimum spanning tree. `gtsam_error` is evaluated with the FULL
    noise models, like every other GTSAM result.
    """
    import gtsam

    require_connected(graph)
    start = time.perf_counter()
    factors = _diagonal_between_factors(graph)
    # LAGO anchors the smallest key to its internal root through a prior on that key.
    factors.add(_prior_on_first())  # isotropic, hence diagonal as LAGO requires
    chain = np.zeros(graph.num_nodes, dtype=bool)
    consecutive = np.abs(graph.edge_k - graph.edge_i) == 1
    chain[np.maximum(graph.edge_i, graph.edge_k)[consecutive]] = True
    use_odometric_path = bool(chain[1:].all())
    built = time.perf_counter()
    result = gtsam.lago.initialize(factors, use_odometric_path)
    done = time.perf_counter()
    poses = _in_first_frame(_poses_of(result, graph.num_nodes))
    return BaselineResult(
        name="gtsam-lago",
        poses=poses,
        seconds=done - built,
        build_seconds=built - start,
        gtsam_error=gtsam_error(graph, poses),
    )


# --- GTSAM iSAM2 stream -------------------------------------------------------------------


class _IndeterminateSystemError(Exception):
    pass


#: `checkpoint(k, poses)`: called after keyframe `k` with the `(k+1, 3)` whole estimate.
Checkpoint = Callable[[int, NDArray[np.float64]], None]


def gtsam_isam2_stream(
    graph: PoseGraph,
    *,
    factorization: Factorization = "auto",
    checkpoint: Checkpoint | None = None,
    checkpoint_every: int = 0,
    gps: GpsMeasurements | None = None,
) -> Isam2StreamResult:
    """Feed keyframes to GTSAM iSAM2 one by one, one `update` per keyframe.

    Each constraint enters with the later of its two keyframes. The new keyframe's initial
    guess is its earlier neighbour's current estimate composed with their constraint
    (the odometry one when it exists). After each update the newest pose is read back.

    With `gps`, each fix enters with its keyframe as a translation prior (`_gps_priors`).
    Until fixes at two keyframes fix the frame, keyframe 0 is held at identity; when the
    second arrives, iSAM2 starts afresh on everything so far, without that prior, from its
    estimate moved rigidly onto the fixes (a one-off batch, counted in that keyframe's
    update), and goes on in ENU: the final poses are in ENU.

    Args:
        factorization: "cholesky", "qr", or "auto": Cholesky, and when GTSAM reports an
            indeterminate linear system (manhattan does) the whole stream is rerun with QR
            (`restarted=True`; the failed attempt's time is not counted).
        checkpoint: with `checkpoint_every = K > 0`, called after every K-th keyframe with
            iSAM2's whole estimate so far (`calculateEstimate`, first keyframe at identity);
            the time this takes is left out of `seconds` and `update_ms`.

    Raises:
        GraphError: a keyframe has no constraint to any earlier keyframe (it could not be
            initialised when it arrives; this includes every disconnected graph).
    """
    if factorization not in ("cholesky", "qr", "auto"):
        raise ValueError(f"factorization must be cholesky, qr or auto, not {factorization!r}")
    checkpoints = (checkpoint, checkpoint_every, gps)
    if factorization != "auto":
        return _stream(graph, factorization, *checkpoints)
    try:
        return _stream(graph, "cholesky", *checkpoints)
    except _IndeterminateSystemError as error:
        logger.warning("iSAM2 with Cholesky failed (%s); rerunning the stream with QR", error)
        result = _stream(graph, "qr", *checkpoints)
        return replace(result, restarted=True)


@dataclass
class _Arrivals:
    """Constraints grouped by the keyframe at which they become available."""

    edges_at: list[list[int]] = field(default_factory=list)
    anchor_edge: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, dtype=np.intp))


def _arrivals(graph: PoseGraph) -> _Arrivals:
    n = graph.num_nodes
    later = np.maximum(graph.edge_i, graph.edge_k)
    earlier = np.minimum(graph.edge_i, graph.edge_k)
    edges_at: list[list[int]] = [[] for _ in range(n)]
    for e in np.argsort(later, kind="stable"):
        edges_at[later[e]].append(int(e))
    # The edge used to initialise each keyframe: to its predecessor if any, else the one to the
    # latest earlier keyframe.
    anchor = np.full(n, -1, dtype=np.intp)
    best = np.full(n, -1, dtype=np.intp)
    for e in range(graph.num_edges):
        k = later[e]
        if earlier[e] > best[k]:
            best[k], anchor[k] = earlier[e], e
    orphans = np.flatnonzero(anchor[1:] < 0) + 1
    if len(orphans):
        raise GraphError(
            f"keyframes {format_node_list(graph.node_ids[orphans])} have no constraint to an "
            "earlier keyframe, so a keyframe-by-keyframe stream cannot initialise them",
            graph.node_ids[orphans],
        )
    return _Arrivals(edges_at, anchor)


def _stream(
    graph: PoseGraph,
    factorization: str,
    checkpoint: Checkpoint | None,
    every: int,
    gps: GpsMeasurements | None = None,
) -> Isam2StreamResult:
    import gtsam

    n = graph.num_nodes
    fix_at = {} if gps is None else {int(k): f for f, k in enumerate(gps.keyframe)}
    in_enu = False  # the GPS fixes fix the frame (two or more keyframes with a fix so far)
    arrivals = _arrivals(graph)
    T_rev = inverse_batch(graph.T_ik)
    noises = [gtsam.noiseModel.Gaussian.Information(info) for info in graph.information]
    params = gtsam.ISAM2Params()
    params.setFactorization(factorization.upper())
    isam = gtsam.ISAM2(params)
    update_ms = np.zeros(n)
    newest = np.zeros((n, 3))
    estimate = np.zeros((n, 3))  # read-backs, for initial guesses
    paused = 0.0  # checkpoint time, not the stream's
    start = time.perf_counter()
    for k in range(n):
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if k == 0:
            factors.add(_prior_on_first())
            guess = np.zeros(3)
        else:
            e = arrivals.anchor_edge[k]
            earlier = int(min(graph.edge_i[e], graph.edge_k[e]))
            if earlier != k - 1:  # k-1 was just read back; an older keyframe may have moved
                pose = isam.calculateEstimatePose2(earlier)
                estimate[earlier] = (pose.x(), pose.y(), pose.theta())
            T = graph.T_ik[e] if graph.edge_k[e] == k else T_rev[e]
            guess = compose_batch(estimate[earlier], T)
        values.insert(k, gtsam.Pose2(*guess))
        for e in arrivals.edges_at[k]:
            i, j = int(graph.edge_i[e]), int(graph.edge_k[e])
            factors.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*graph.T_ik[e]), noises[e]))
        if in_enu and k in fix_at:
            factors.push_back(_gps_priors(gps, [fix_at[k]]))
        tic = time.perf_counter()
        try:
            isam.update(factors, values)
            if not in_enu and gps is not None and np.sum(gps.keyframe <= k) >= 2:
                isam, estimate[: k + 1] = _restart_in_enu(graph, gps, isam, params, k)
                in_enu = True
            pose = isam.calculateEstimatePose2(k)
        except RuntimeError as error:
            if "indetermin" in str(error).lower():  # 4.3: "Indeterminate", older: "Indeterminant"
                summary = str(error).strip().split("\n\n")[0].replace("\n", " ")
                raise _IndeterminateSystemError(
                    f"at keyframe {graph.node_ids[k]}: {summary}"
                ) from error
            raise
        update_ms[k] = 1e3 * (time.perf_counter() - tic)
        newest[k] = estimate[k] = (pose.x(), pose.y(), pose.theta())
        if checkpoint is not None and every > 0 and (k + 1) % every == 0:
            tic = time.perf_counter()
            whole = _poses_of(isam.calculateEstimate(), k + 1)
            checkpoint(k, whole if in_enu else _in_first_frame(whole))
            paused += time.perf_counter() - tic
    final = _poses_of(isam.calculateEstimate(), n)
    seconds = time.perf_counter() - start - paused
    poses = final if in_enu else _in_first_frame(final)
    return Isam2StreamResult(
        poses=poses,
        newest_poses=newest,
        update_ms=update_ms,
        seconds=seconds,
        chi2=chi2(graph, poses),
        factorization=factorization,
        gtsam_error=gtsam_error(graph, poses),
        name="gtsam-isam2" if gps is None else "gtsam-isam2-gps",
    )


def _restart_in_enu(graph: PoseGraph, gps: GpsMeasurements, isam, params, k: int):
    """A fresh iSAM2 on keyframes `0..k`: every between factor among them and the fixes so
    far, no prior on keyframe 0, started from `isam`'s estimate moved onto the fixes.
    Returns it and that start `(k+1, 3)`."""
    import gtsam

    so_far = gps.subset(gps.keyframe <= k)
    start = aligned_to_fixes(_poses_of(isam.calculateEstimate(), k + 1), so_far)
    among = graph.with_edges(np.maximum(graph.edge_i, graph.edge_k) <= k)
    factors = gtsam.NonlinearFactorGraph(_between_factors(among))
    factors.push_back(_gps_priors(so_far))
    fresh = gtsam.ISAM2(params)
    fresh.update(factors, _values_of(start))
    return fresh, start
