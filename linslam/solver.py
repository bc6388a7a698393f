"""The batch solver: the seed's pipeline, then the selectable refinement stages.

    spanning tree -> coincident sets (§2.3) -> similarity system L p = 0 (§2.2, §4.3)
    -> anchors p_0 = 0, p_1 = x (§2.4) -> scale x from the quartic (§3)
    -> headings by registration and Process 5 (§6)            ==> stage "seed"
    -> unwrapping (seed's headings or rotation synchronisation)
       -> linear headings -> joint correction -> linear positions
       (correction and positions again, twice at most, while χ² fails its test) ==> "linear"
    -> Levenberg-Marquardt on g2o's χ², from the linear answer
       and from chained odometry, the better kept
       -> its answer certified, or polished again from the escape
          (linslam.certificate)                               ==> stage "gauss-newton"

No stage needs an initial guess; none is nonlinear except the optional polish.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from linslam.certificate import escape_start
from linslam.cost import chi2, chi2_consistency, edge_chi2
from linslam.errors import InputError, SolverError
from linslam.gps import (
    GpsMeasurements,
    GpsOptions,
    GpsTriangles,
    align_to_fixes,
    gate_fixes,
    gps_triangles,
)
from linslam.graph import PoseGraph
from linslam.headings import seed_headings
from linslam.levenberg_marquardt import LevenbergMarquardtReport as LMReport
from linslam.levenberg_marquardt import levenberg_marquardt
from linslam.pose_system import BlockLayout, PosePattern, PositionPattern, keyframe_order
from linslam.refine import (
    chordal_headings,
    express_in_frame_of,
    joint_heading_correction,
    linear_positions,
    poses_from,
    variable_projection,
)
from linslam.scale import quartic_coefficients, scale_from_quartic
from linslam.se2 import SE2, align_batch, compose_batch
from linslam.similarity import SimilaritySystem, Triangles, build_similarity_system, solve_shape
from linslam.structure import (
    Coincidence,
    ReducedGraph,
    SpanningTree,
    grow_spanning_tree,
    merge_coincident,
    tree_poses,
)
from linslam.unwrapping import TWO_PI, HeadingLaplacian, rotation_synchronisation, turns_from

Refine = Literal["none", "linear", "gauss-newton"]
ShapeSolver = Callable[[SimilaritySystem], NDArray[np.complex128]]
REFINE_CHOICES: tuple[str, ...] = get_args(Refine)


@dataclass(frozen=True)
class Stage:
    """One stage of a solve: its name, wall time in seconds, its poses and their χ².

    The poses are in the first keyframe's frame (ENU with GPS), before any caller's prior.
    `details` says how the stage got its answer (JSON-ready): for "linear", which
    unwrapping won and each candidate's scores; for "gauss-newton", which start won and, per
    start, the iterations, the stop reason and the χ² reached. `iterations` and
    `stop_reason` are those of the answer kept (None for stages that do not iterate).
    """

    name: str
    seconds: float
    chi2: float
    poses: NDArray[np.float64] | None = field(default=None, repr=False, compare=False)
    iterations: int | None = None
    stop_reason: str | None = None
    details: dict = field(default_factory=dict, compare=False)


@dataclass(frozen=True)
class Solution:
    """The answer of `solve`.

    Attributes:
        poses: `(N, 3)` poses in keyframe order, in the frame of the first keyframe (identity
            there) or of the caller's prior.
        stages: the stages run, in order ("seed", then "linear", then "gauss-newton").
        coincident_sets: keyframe indices of every coincident set of 2+ members (§2.3).
        scale: the scale `x` chosen by the quartic (§3).
        frame: "enu" when GPS fixed the frame, else "first-keyframe" (or "prior", or "fixed"
            when the graph holds a keyframe at its initial pose: g2o's FIX).
        gps_triangles: how many GPS triangles entered the similarity system (§4.2).
        gps_rejected: `(M,)` true for the fixes the GPS gate left out (multipath), or None.
        coincidence: why each keyframe did or did not join its predecessor's set (§2.3).
    """

    poses: NDArray[np.float64]
    stages: tuple[Stage, ...]
    coincident_sets: tuple[NDArray[np.intp], ...]
    scale: float
    frame: str = "first-keyframe"
    gps_triangles: int = 0
    gps_rejected: NDArray[np.bool_] | None = None
    coincidence: Coincidence | None = None

    @property
    def seconds(self) -> float:
        return sum(stage.seconds for stage in self.stages)

    @property
    def chi2(self) -> float:
        return self.stages[-1].chi2


@dataclass(frozen=True)
class SeedResult:
    """The seed's answer with the structures it was built on (for reuse and inspection)."""

    poses: NDArray[np.float64]  # frame of keyframe 0
    tree: SpanningTree
    reduced: ReducedGraph
    set_positions: NDArray[np.complex128]  # in the anchors' frame, scaled
    scale: float


def triangles_between_sets(triangles: GpsTriangles, reduced: ReducedGraph) -> Triangles:
    """GPS triangles over keyframes, re-indexed to coincident sets; degenerate ones dropped."""
    g = reduced.group
    i, j, k = g[triangles.i], g[triangles.j], g[triangles.k]
    ok = (i != j) & (i != k) & (j != k)
    return Triangles(i[ok], j[ok], k[ok], triangles.omega[ok], triangles.weight[ok])


def solve_seed(
    graph: PoseGraph,
    eps_m: float | None = None,
    lambda_ratio: float = 0.0,
    gps: GpsTriangles | None = None,
    shape_solver: ShapeSolver = solve_shape,
) -> SeedResult:
    """The seed's method alone (§2-§6): poses without any initial guess or iteration.

    `shape_solver` solves `L p = 0` with the anchors: the direct sparse solve by default, or
    e.g. `linslam.distributed.distributed_shape_solver("momentum")` (the appendix).
    """
    tree = grow_spanning_tree(graph)
    reduced = merge_coincident(graph, tree, eps_m)
    triangles = None if gps is None else triangles_between_sets(gps, reduced)
    system = build_similarity_system(reduced, graph.node_ids, triangles)
    phi = shape_solver(system)
    inter = reduced.inter
    if reduced.num_groups > 1:
        a = phi[reduced.edge_a[inter]] - phi[reduced.edge_b[inter]]
        rho = np.hypot(reduced.T_ab[inter, 0], reduced.T_ab[inter, 1])
        x = scale_from_quartic(quartic_coefficients(a, np.zeros_like(a), rho))
    else:
        x = 1.0
    set_positions = x * phi
    theta, theta_first = seed_headings(graph, tree, reduced, set_positions, lambda_ratio)
    g = reduced.group
    t_first = reduced.T_first_node[:, 0] + 1j * reduced.T_first_node[:, 1]
    p = set_positions[g] + np.exp(1j * theta_first[g]) * t_first
    poses = express_in_frame_of(poses_from(theta, np.column_stack([p.real, p.imag])), 0)
    return SeedResult(poses, tree, reduced, set_positions, x)


def _same_headings(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Headings equal up to whole turns per keyframe (the same integers, up to a gauge).

    Solves on one factor with equivalent integers agree to round-off (~1e-12 rad); one
    different integer moves a loop's headings by 2π over its length, ≫ 1e-6 rad for any
    loop shorter than millions of edges.
    """
    d = a - b
    return bool(np.max(np.abs(d - TWO_PI * np.round(d / TWO_PI)), initial=0.0) < 1e-6)


#: The most linearisations of the joint heading correction `linear_stage` may take when
#: asked for more than one (`linearisations`). The default is one: the stage is then
#: strictly linear (a fixed set of linear solves, no step depends on a previous correction),
#: which is the method this tool measures. More are a capped Gauss-Newton on the headings,
#: taken only while the answer fails `chi2_consistency`; on the street grid with heading
#: σ 0.3 rad three took the stage from 1.44-1.70x to 1.01-1.03x the optimum
#: (docs/decisions.md), which is what a nonlinear step buys, not the linear method.
CORRECTION_LINEARISATIONS = 3


@dataclass(frozen=True)
class LinearResult:
    """The linear stage's answer, how it was chosen, and the candidates it beat."""

    poses: NDArray[np.float64]
    details: dict
    alternatives: dict[str, NDArray[np.float64]]
    chi2: float


def linear_stage(
    graph: PoseGraph,
    seed_poses: NDArray[np.float64],
    joint: bool = True,
    pattern: PosePattern | None = None,
    linearisations: int = 1,
) -> LinearResult:
    """The linear stage without GPS: poses in `seed_poses[0]`'s frame, and how they were got.

    Unwrapping candidates (`linslam.unwrapping`): the seed's headings and rotation
    synchronisation; each gives integers and headings by least squares on one factor.
    With `joint` (the default) every distinct candidate is corrected by the translations
    (`joint_heading_correction`) and positioned, and the least χ² wins; the winner's corrected
    headings then propose integers of their own (the repair: they saw the translations), kept
    when they lower χ² further. With `linearisations` > 1, while the answer fails the χ²
    test of the graph's noise model, the correction is linearised again about its own
    headings (at most `linearisations` in all, each kept only if χ² falls: no longer a
    linear method, see `CORRECTION_LINEARISATIONS`). Without `joint`, the
    least heading objective wins and the positions follow its headings (the decoupled
    stages the online back-end runs).
    """
    if not 1 <= linearisations <= CORRECTION_LINEARISATIONS:
        raise InputError(
            f"linearisations must be 1 to {CORRECTION_LINEARISATIONS}, not {linearisations}"
        )
    anchor_xy, anchor_theta = seed_poses[0, :2], float(seed_poses[0, 2])
    # One fill-reducing order of the keyframes serves every system below (same pattern).
    order = pattern.keyframe_order if pattern is not None else keyframe_order(graph, 0)
    # ... and one layout of the keyframe graph's Laplacian serves the three N-1 systems.
    laplacian = BlockLayout(graph, 0, 1, None if pattern is None else pattern.blocks)
    system = HeadingLaplacian(graph, 0, order, laplacian)
    seed_theta = system.solve(turns_from(graph, seed_poses[:, 2]), anchor_theta)
    guesses = {
        "seed": seed_theta,
        "rotation-synchronisation": rotation_synchronisation(graph, 0, order, laplacian),
    }
    candidates: dict[str, NDArray[np.float64]] = {}
    details: dict = {"joint_correction": joint, "heading_objective": {}, "same_as": {}}
    for name, guess in guesses.items():
        turns = turns_from(graph, guess)
        theta = seed_theta if name == "seed" else system.solve(turns, anchor_theta)
        details["heading_objective"][name] = system.objective(theta, turns)
        twin = next((c for c, other in candidates.items() if _same_headings(theta, other)), None)
        if twin is not None:
            details["same_as"][name] = twin
            continue
        candidates[name] = theta
    objective = details["heading_objective"]

    # Where translation and heading information are in one ratio on every constraint, the
    # isotropic position Laplacian is the heading one scaled: solved on the heading factor.
    shared = None if system.factor is None else (system.weight, system.factor)
    positions = PositionPattern(graph, 0, order, laplacian, shared)

    def positioned(theta: NDArray[np.float64]) -> NDArray[np.float64]:
        xy = linear_positions(graph, theta, 0, anchor_xy, pattern=positions)
        return poses_from(theta, xy)

    if not joint:
        best = min(candidates, key=objective.get)
        details["unwrapping"] = best
        poses = positioned(candidates[best])
        return LinearResult(poses, details, {}, chi2(graph, poses))
    pattern = pattern or PosePattern(graph, 0, order)
    scored: dict[str, tuple[float, NDArray, NDArray]] = {}
    per_edge: dict[str, NDArray] = {}

    def score(name: str, corrected: NDArray[np.float64]) -> None:
        poses = positioned(corrected)
        per_edge[name] = edge_chi2(graph, poses)
        scored[name] = (float(per_edge[name].sum()), poses, corrected)

    for name, theta in candidates.items():
        score(name, joint_heading_correction(graph, theta, 0, pattern))
    best = min(scored, key=lambda name: scored[name][0])
    # The repair: integers read off the corrected headings, which saw the translations.
    turns = turns_from(graph, scored[best][2])
    theta = system.solve(turns, anchor_theta)
    if not _same_headings(theta, candidates[best]):
        objective["repaired"] = system.objective(theta, turns)
        score("repaired", joint_heading_correction(graph, theta, 0, pattern))
        if scored["repaired"][0] < scored[best][0]:
            best = "repaired"
    # Re-linearised corrections, only while the answer fails the noise model's χ² test.
    value, poses, corrected = scored[best]
    check = chi2_consistency(graph, poses, per_edge[best])
    passes = 1
    while not check.consistent and passes < linearisations:
        again = joint_heading_correction(graph, corrected, 0, pattern)
        moved = positioned(again)
        moved_per_edge = edge_chi2(graph, moved)
        if moved_per_edge.sum() >= value:
            break
        poses, corrected, passes = moved, again, passes + 1
        value = float(moved_per_edge.sum())
        check = chi2_consistency(graph, poses, moved_per_edge)
    details["correction_linearisations"] = passes
    details["consistent"] = check.consistent
    details["candidate_chi2"] = {name: entry[0] for name, entry in scored.items()}
    details["unwrapping"] = best
    alternatives = {name: entry[1] for name, entry in scored.items() if name != best}
    return LinearResult(poses, details, alternatives, value)


def refine_linear(
    graph: PoseGraph,
    poses: NDArray[np.float64],
    gps: GpsMeasurements | None = None,
    joint: bool = True,
) -> NDArray[np.float64]:
    """The linear stage from the seed's `poses` (`linear_stage`; with GPS, see below).

    Without GPS keyframe 0 keeps its pose from `poses`. With GPS the headings come from the
    chordal relaxation, which sees the fixes, and the positions take the fixes as priors
    (the output frame is ENU).
    """
    if gps is None:
        return linear_stage(graph, poses, joint).poses
    theta = chordal_headings(graph, gps)
    theta = theta + 2.0 * np.pi * np.round((poses[:, 2] - theta) / (2.0 * np.pi))
    if joint:
        theta = joint_heading_correction(graph, theta, None, gps=gps)
    xy = linear_positions(graph, theta, anchor=None, gps=gps)
    return poses_from(theta, xy)


def polish(
    graph: PoseGraph,
    start_poses: NDArray[np.float64],
    tree: SpanningTree,
    gps: GpsMeasurements | None = None,
    other_starts: bool | None = None,
    alternatives: dict[str, NDArray[np.float64]] | None = None,
    pattern: PosePattern | None = None,
) -> tuple[NDArray[np.float64], dict]:
    """The "gauss-newton" stage: Levenberg-Marquardt from the linear answer, and when needed
    from the other linear candidates and from chained odometry; the least χ² wins. Without
    GPS each start first takes the passes of `variable_projection` that lower χ².

    Which starts run: `other_starts=True` all, False only the linear answer, None (default)
    the others only when the first answer fails the χ² test of the graph's own noise model
    (`chi2_consistency`): a local minimum usually does, and chained odometry polished (what
    GTSAM LM from odometry does) escapes some that a start elsewhere falls into.
    Without GPS the best answer is then checked by the relaxation's certificate
    (`linslam.certificate.escape_start`); a minimum that passes the χ² test can still be
    local, and when the certificate fails the polish runs once more from the escape.

    Returns the winner's poses and what each start did (JSON-ready).
    """
    anchor = None if gps is not None else 0
    pattern = pattern or PosePattern(graph, anchor)
    positions = PositionPattern(graph, 0, pattern.keyframe_order) if gps is None else None
    passes: dict[str, int] = {}

    def run(poses: NDArray[np.float64], name: str) -> tuple[float, NDArray, LMReport]:
        if gps is None:  # the positions separate: cross the curved valleys first
            poses, passes[name] = variable_projection(
                graph, poses, pattern=pattern, positions=positions
            )
        polished, report = levenberg_marquardt(graph, poses, anchor, gps=gps, pattern=pattern)
        return report.chi2_end, polished, report

    results = {"linear": run(start_poses, "linear")}
    check = chi2_consistency(graph, results["linear"][1])
    details: dict = {
        "consistency": {
            "chi2": check.chi2, "dof": check.dof, "chi2_bound": check.chi2_bound,
            "max_edge_chi2": check.max_edge_chi2, "edge_bound": check.edge_bound,
            "consistent": check.consistent,
        },
    }  # fmt: skip
    if other_starts or (other_starts is None and not check.consistent):
        starts = dict(alternatives or {})
        chained = tree_poses(tree)
        if gps is not None:  # the output frame is ENU: rigid alignment to the fixes
            theta, t = align_to_fixes(chained[:, :2], gps)
            chained = align_batch(chained, SE2.from_xy_theta(t[0], t[1], theta))
        else:
            chained = compose_batch(start_poses[0], chained)  # the linear answer's frame
        starts["odometry"] = chained
        for name, poses in starts.items():
            results[name] = run(poses, name)
    best = min(results, key=lambda name: results[name][0])
    if gps is None:  # a minimum that passes the χ² test may still be local: certify it
        escape, certificate = escape_start(graph, results[best][1])
        details["certificate"] = certificate.as_dict()
        if escape is not None:
            results["escape"] = run(escape, "escape")
            best = min(results, key=lambda name: results[name][0])
    details["start"] = best
    details["starts"] = {
        name: {
            "chi2": value[0],
            "iterations": value[2].iterations,
            "stop_reason": value[2].stop_reason,
            "converged": value[2].converged,
            "variable_projection_passes": passes.get(name, 0),
        }
        for name, value in results.items()
    }
    return results[best][1], details


def solve(
    graph: PoseGraph,
    refine: Refine = "linear",
    eps: float | NDArray[np.float64] | None = None,
    lambda_ratio: float = 0.0,
    prior: SE2 | None = None,
    gps: GpsMeasurements | None = None,
    gps_options: GpsOptions | None = None,
    shape_solver: ShapeSolver = solve_shape,
    joint_headings: bool = True,
    other_starts: bool | None = None,
    linearisations: int = 1,
) -> Solution:
    """Solve a pose graph by the seed's linear method, then refine.

    Args:
        graph: the pose graph (validated by construction).
        refine: "none" (the seed alone), "linear" (default) or "gauss-newton".
        eps: coincidence threshold in metres, one for all or `(N,)` per keyframe (e.g. to
            merge what an online back-end merged); None: the significance test on each
            step's own covariance, with a cap tied to the motion (`linslam.structure`).
        lambda_ratio: λ of the optional ratio rows for coincident-set headings (§6.2).
        prior: pose of the first keyframe in the output frame (default: identity).
        gps: GPS positions of keyframes in a local ENU frame (§4.2); the output is then in
            that frame. At least two fixed keyframes are needed to fix it.
        gps_options: settings of the GPS triangles.
        shape_solver: how the seed's system is solved (direct by default; see `solve_seed`).
        joint_headings: the linear stage corrects its headings by the translations
            (`linear_stage`); False: the decoupled stages, as the online back-end computes.
        other_starts: the polish also starts from the other linear candidates and from
            chained odometry: True always, False never, None (default) when its first
            answer fails the χ² test of the graph's noise model (`polish`).
        linearisations: linearisations of the joint heading correction, 1 (default: the
            linear method) to `CORRECTION_LINEARISATIONS` (more, while the χ² test fails:
            a capped nonlinear step on the headings).

    Raises:
        GraphError: not connected or not localizable (names the keyframes).
        SolverError: a numerical failure the checks did not foresee.
    """
    if refine not in REFINE_CHOICES:
        raise InputError(f"refine must be one of {', '.join(REFINE_CHOICES)}, not {refine!r}")
    if eps is not None:
        eps_m = np.asarray(eps, dtype=np.float64)
        if eps_m.ndim > 1 or (eps_m.ndim == 1 and len(eps_m) != graph.num_nodes):
            raise InputError(f"eps is one number or one per keyframe ({graph.num_nodes})")
        if not (np.all(np.isfinite(eps_m)) and np.all(eps_m >= 0.0)):
            raise InputError(f"eps must be non-negative numbers of metres, not {eps!r}")
    _check_representable(graph)
    if graph.fixed_keyframe is not None and (gps is not None or prior is not None):
        raise InputError(
            f"keyframe {graph.node_ids[graph.fixed_keyframe]} is held fixed (g2o FIX) and "
            f"{'GPS' if gps is not None else 'a prior'} fixes the frame too; drop one of them"
        )
    if gps is not None:
        if prior is not None:
            raise InputError("give either a prior for the first keyframe or GPS, not both")
        if len(gps) < 2:
            raise InputError(
                f"GPS needs fixes at two or more keyframes to fix a frame, got {len(gps)}"
            )
        _check_gps_keyframes(gps, graph)
    options = gps_options or GpsOptions()
    stages: list[Stage] = []
    pattern = PosePattern(graph, 0) if gps is None and refine != "none" else None
    linear_details: dict = {}
    alternatives: dict[str, NDArray[np.float64]] = {}
    linear_chi2: float | None = None

    def in_output_frame(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return p if gps is not None else express_in_frame_of(p, 0)

    seed_seconds = linear_seconds = 0.0
    seed = seed_poses = triangles = None
    used = None

    def seed_and_linear(fixes: GpsMeasurements | None) -> NDArray[np.float64]:
        """The seed and the linear stage with the GPS fixes `fixes` (or without GPS)."""
        nonlocal seed_seconds, linear_seconds, seed, seed_poses, triangles, used
        nonlocal linear_details, alternatives, linear_chi2
        used = fixes
        start = time.perf_counter()
        triangles = None if fixes is None else gps_triangles(fixes, options)
        seed = solve_seed(graph, eps, lambda_ratio, triangles, shape_solver)
        seed_poses = seed.poses
        if fixes is not None:  # the output frame is ENU: rigid alignment to the fixes
            theta, t = align_to_fixes(seed_poses[:, :2], fixes)
            seed_poses = align_batch(seed_poses, SE2.from_xy_theta(t[0], t[1], theta))
        seed_seconds += time.perf_counter() - start
        if refine == "none":
            return seed_poses
        start = time.perf_counter()
        if fixes is None:
            result = linear_stage(graph, seed_poses, joint_headings, pattern, linearisations)
            poses, linear_details, alternatives = result.poses, result.details, result.alternatives
            linear_chi2 = result.chi2  # a rigid motion to the output frame keeps it
        else:
            poses = refine_linear(graph, seed_poses, fixes, joint_headings)
            linear_chi2 = None
        poses = in_output_frame(poses)
        linear_seconds += time.perf_counter() - start
        return poses

    if gps is None:
        poses, used_rejected = seed_and_linear(None), None
    else:
        # With GPS, seed and linear stage repeat while the gate changes its mind about a fix.
        gate = options.gate_chi2 if refine != "none" else None
        poses, used_rejected = gate_fixes(gps, gate, options.gate_rounds, seed_and_linear)
    stages.append(
        Stage("seed", seed_seconds, _check_finite("seed", chi2(graph, seed_poses)), seed_poses)
    )
    if refine in ("linear", "gauss-newton"):
        value = _check_finite("linear", chi2(graph, poses) if linear_chi2 is None else linear_chi2)
        stages.append(Stage("linear", linear_seconds, value, poses, details=linear_details))
    if refine == "gauss-newton":
        start = time.perf_counter()
        poses, details = polish(graph, poses, seed.tree, used, other_starts, alternatives, pattern)
        poses = in_output_frame(poses)
        seconds = time.perf_counter() - start
        kept = details["starts"][details["start"]]
        value = _check_finite("gauss-newton", chi2(graph, poses))
        stages.append(
            Stage("gauss-newton", seconds, value, poses, kept["iterations"],
                  kept["stop_reason"], details)
        )  # fmt: skip

    frame = "enu" if gps is not None else "first-keyframe"
    if prior is not None:
        poses = align_batch(poses, prior)
        frame = "prior"
    elif graph.fixed_keyframe is not None:  # g2o's FIX: the frame that holds it in place
        poses = graph.held_at_fixed(poses)
        frame = "fixed"
    return Solution(
        poses=poses,
        stages=tuple(stages),
        coincident_sets=tuple(seed.reduced.coincident_sets()),
        scale=seed.scale,
        frame=frame,
        gps_triangles=0 if triangles is None else len(triangles),
        gps_rejected=used_rejected,
        coincidence=seed.reduced.coincidence,
    )


#: χ² squares errors as large as the map (at most the sum of all translations) weighted by
#: the information; beyond this product the squares, summed over the edges, leave double
#: precision (≈ 1.8e308) and nothing downstream is a number any more.
_LARGEST_WEIGHTED_EXTENT = 1e150


def _check_representable(graph: PoseGraph) -> None:
    """One clear error for graphs whose χ² cannot be computed in double precision."""
    if graph.num_edges == 0:
        return
    lengths = np.hypot(graph.T_ik[:, 0], graph.T_ik[:, 1])
    with np.errstate(over="ignore"):
        extent = float(np.sum(lengths))
    largest_information = float(np.abs(graph.information).max())
    weighted = extent * math.sqrt(largest_information * graph.num_edges)
    if not math.isfinite(weighted) or weighted > _LARGEST_WEIGHTED_EXTENT:
        e = int(np.argmax(lengths))
        raise InputError(
            f"the constraints' translations (up to {lengths[e]:.3g} m, constraint "
            f"{graph.node_ids[graph.edge_i[e]]} -> {graph.node_ids[graph.edge_k[e]]}) with "
            f"information up to {largest_information:.3g} make χ² overflow double precision; "
            "express the graph in sensible units (metres) or drop the broken constraints",
            graph.source,
            None if graph.edge_lines is None else int(graph.edge_lines[e]),
        )


def _check_finite(stage: str, value: float) -> float:
    if not math.isfinite(value):
        raise SolverError(
            f"the {stage} stage gave a non-finite χ² ({value}); the graph's measurements or "
            "information are too large or degenerate to solve in double precision"
        )
    return value


def _check_gps_keyframes(gps: GpsMeasurements, graph: PoseGraph) -> None:
    """One clear error for GPS fixes attached to keyframes the graph does not have."""
    bad = np.flatnonzero((gps.keyframe < 0) | (gps.keyframe >= graph.num_nodes))
    if len(bad):
        index = int(gps.keyframe[bad[0]])
        raise InputError(
            f"GPS fix {int(bad[0])} refers to keyframe index {index}, beyond the graph (indices "
            f"0..{graph.num_nodes - 1}, in keyframe order, not ids; {len(bad)} fixes out of "
            "range): attach fixes by graph.index_of(id)"
        )
