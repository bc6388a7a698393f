"""The batch solver: the seed's pipeline, then the selectable refinement stages.

    spanning tree -> coincident sets (§2.3) -> similarity system L p = 0 (§2.2, §4.3)
    -> anchors p_0 = 0, p_1 = x (§2.4) -> scale x from the quartic (§3)
    -> headings by registration and Process 5 (§6)  ==> stage "seed"
    -> linear headings + linear positions          ==> stage "linear"
    -> damped Gauss-Newton on g2o's χ²              ==> stage "gauss-newton"

No stage needs an initial guess; none is nonlinear except the optional polish.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from linslam.cost import chi2
from linslam.errors import InputError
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
from linslam.refine import (
    chordal_headings,
    express_in_frame_of,
    gauss_newton,
    linear_headings,
    linear_positions,
    poses_from,
)
from linslam.scale import quartic_coefficients, scale_from_quartic
from linslam.se2 import SE2, align_batch
from linslam.similarity import SimilaritySystem, Triangles, build_similarity_system, solve_shape
from linslam.structure import ReducedGraph, SpanningTree, grow_spanning_tree, merge_coincident

Refine = Literal["none", "linear", "gauss-newton"]
ShapeSolver = Callable[[SimilaritySystem], NDArray[np.complex128]]
REFINE_CHOICES: tuple[str, ...] = get_args(Refine)


@dataclass(frozen=True)
class Stage:
    """One stage of a solve: its name, wall time in seconds, its poses and their χ².

    The poses are in the first keyframe's frame (ENU with GPS), before any caller's prior.
    """

    name: str
    seconds: float
    chi2: float
    poses: NDArray[np.float64] | None = field(default=None, repr=False, compare=False)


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
    """

    poses: NDArray[np.float64]
    stages: tuple[Stage, ...]
    coincident_sets: tuple[NDArray[np.intp], ...]
    scale: float
    frame: str = "first-keyframe"
    gps_triangles: int = 0
    gps_rejected: NDArray[np.bool_] | None = None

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


def refine_linear(
    graph: PoseGraph, poses: NDArray[np.float64], gps: GpsMeasurements | None = None
) -> NDArray[np.float64]:
    """The two linear stages: headings, then positions given the headings.

    Without GPS the headings are unwrapped by `poses` and keyframe 0 keeps its pose from
    `poses`. With GPS the headings come from the chordal relaxation, which sees the fixes,
    and the positions take the fixes as priors (the output frame is ENU).
    """
    if gps is None:
        theta = linear_headings(graph, poses[:, 2], anchor=0)
        xy = linear_positions(graph, theta, anchor=0, anchor_xy=poses[0, :2])
    else:
        theta = chordal_headings(graph, gps)
        theta = theta + 2.0 * np.pi * np.round((poses[:, 2] - theta) / (2.0 * np.pi))
        xy = linear_positions(graph, theta, anchor=None, gps=gps)
    return poses_from(theta, xy)


def solve(
    graph: PoseGraph,
    refine: Refine = "linear",
    eps: float | NDArray[np.float64] | None = None,
    lambda_ratio: float = 0.0,
    prior: SE2 | None = None,
    gps: GpsMeasurements | None = None,
    gps_options: GpsOptions | None = None,
    shape_solver: ShapeSolver = solve_shape,
) -> Solution:
    """Solve a pose graph by the seed's linear method, then refine.

    Args:
        graph: the pose graph (validated by construction).
        refine: "none" (the seed alone), "linear" (default) or "gauss-newton".
        eps: coincidence threshold in metres, one for all or `(N,)` per keyframe (e.g. to
            merge what an online back-end merged); None derives it from each predecessor
            constraint's own uncertainty (3σ, DESIGN.md).
        lambda_ratio: λ of the optional ratio rows for coincident-set headings (§6.2).
        prior: pose of the first keyframe in the output frame (default: identity).
        gps: GPS positions of keyframes in a local ENU frame (§4.2); the output is then in
            that frame. At least two fixed keyframes are needed to fix it.
        gps_options: settings of the GPS triangles.
        shape_solver: how the seed's system is solved (direct by default; see `solve_seed`).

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
        if gps.keyframe.max() >= graph.num_nodes:
            raise InputError(
                f"a GPS fix refers to keyframe index {gps.keyframe.max()}, beyond the graph"
            )
    options = gps_options or GpsOptions()
    stages: list[Stage] = []

    def in_output_frame(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return p if gps is not None else express_in_frame_of(p, 0)

    seed_seconds = linear_seconds = 0.0
    seed = seed_poses = triangles = None
    used = None

    def seed_and_linear(fixes: GpsMeasurements | None) -> NDArray[np.float64]:
        """The seed and the linear stage with the GPS fixes `fixes` (or without GPS)."""
        nonlocal seed_seconds, linear_seconds, seed, seed_poses, triangles, used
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
        poses = in_output_frame(refine_linear(graph, seed_poses, fixes))
        linear_seconds += time.perf_counter() - start
        return poses

    if gps is None:
        poses, used_rejected = seed_and_linear(None), None
    else:
        # With GPS, seed and linear stage repeat while the gate changes its mind about a fix.
        gate = options.gate_chi2 if refine != "none" else None
        poses, used_rejected = gate_fixes(gps, gate, options.gate_rounds, seed_and_linear)
    stages.append(Stage("seed", seed_seconds, chi2(graph, seed_poses), seed_poses))
    if refine in ("linear", "gauss-newton"):
        stages.append(Stage("linear", linear_seconds, chi2(graph, poses), poses))
    if refine == "gauss-newton":
        start = time.perf_counter()
        poses, _ = gauss_newton(graph, poses, anchor=None if gps is not None else 0, gps=used)
        poses = in_output_frame(poses)
        seconds = time.perf_counter() - start
        stages.append(Stage("gauss-newton", seconds, chi2(graph, poses), poses))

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
    )
