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
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from linslam.cost import chi2
from linslam.errors import InputError
from linslam.graph import PoseGraph
from linslam.headings import seed_headings
from linslam.refine import (
    express_in_frame_of,
    gauss_newton,
    linear_headings,
    linear_positions,
    poses_from,
)
from linslam.scale import quartic_coefficients, scale_from_quartic
from linslam.se2 import SE2, align_batch
from linslam.similarity import Triangles, build_similarity_system, solve_shape
from linslam.structure import ReducedGraph, SpanningTree, grow_spanning_tree, merge_coincident

Refine = Literal["none", "linear", "gauss-newton"]
REFINE_CHOICES: tuple[str, ...] = get_args(Refine)


@dataclass(frozen=True)
class Stage:
    """One stage of a solve: its name, wall time in seconds and the χ² of its poses."""

    name: str
    seconds: float
    chi2: float


@dataclass(frozen=True)
class Solution:
    """The answer of `solve`.

    Attributes:
        poses: `(N, 3)` poses in keyframe order, in the frame of the first keyframe (identity
            there) or of the caller's prior.
        stages: the stages run, in order ("seed", then "linear", then "gauss-newton").
        coincident_sets: keyframe indices of every coincident set of 2+ members (§2.3).
        scale: the scale `x` chosen by the quartic (§3).
    """

    poses: NDArray[np.float64]
    stages: tuple[Stage, ...]
    coincident_sets: tuple[NDArray[np.intp], ...]
    scale: float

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


def solve_seed(
    graph: PoseGraph,
    eps_m: float | None = None,
    lambda_ratio: float = 0.0,
    triangles: Triangles | None = None,
) -> SeedResult:
    """The seed's method alone (§2-§6): poses without any initial guess or iteration."""
    tree = grow_spanning_tree(graph)
    reduced = merge_coincident(graph, tree, eps_m)
    system = build_similarity_system(reduced, graph.node_ids, triangles)
    phi = solve_shape(system)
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


def refine_linear(graph: PoseGraph, poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """The two linear stages: headings unwrapped by `poses`, then positions (keyframe 0 fixed)."""
    theta = linear_headings(graph, poses[:, 2], anchor=0)
    xy = linear_positions(graph, theta, anchor=0, anchor_xy=poses[0, :2])
    return poses_from(theta, xy)


def solve(
    graph: PoseGraph,
    refine: Refine = "linear",
    eps: float | None = None,
    lambda_ratio: float = 0.0,
    prior: SE2 | None = None,
    triangles: Triangles | None = None,
) -> Solution:
    """Solve a pose graph by the seed's linear method, then refine.

    Args:
        graph: the pose graph (validated by construction).
        refine: "none" (the seed alone), "linear" (default) or "gauss-newton".
        eps: coincidence threshold in metres; None derives it from each predecessor
            constraint's own uncertainty (3σ, DESIGN.md).
        lambda_ratio: λ of the optional ratio rows for coincident-set headings (§6.2).
        prior: pose of the first keyframe in the output frame (default: identity).
        triangles: extra similar-triangle rows (GPS, §4.2) among coincident sets.

    Raises:
        GraphError: not connected or not localizable (names the keyframes).
        SolverError: a numerical failure the checks did not foresee.
    """
    if refine not in REFINE_CHOICES:
        raise InputError(f"refine must be one of {', '.join(REFINE_CHOICES)}, not {refine!r}")
    if eps is not None and not (np.isfinite(eps) and eps >= 0.0):
        raise InputError(f"eps must be a non-negative number of metres, not {eps!r}")
    stages: list[Stage] = []

    start = time.perf_counter()
    seed = solve_seed(graph, eps, lambda_ratio, triangles)
    poses = seed.poses
    stages.append(Stage("seed", time.perf_counter() - start, chi2(graph, poses)))

    if refine in ("linear", "gauss-newton"):
        start = time.perf_counter()
        poses = express_in_frame_of(refine_linear(graph, poses), 0)
        stages.append(Stage("linear", time.perf_counter() - start, chi2(graph, poses)))
    if refine == "gauss-newton":
        start = time.perf_counter()
        poses, _ = gauss_newton(graph, poses, anchor=0)
        poses = express_in_frame_of(poses, 0)
        stages.append(Stage("gauss-newton", time.perf_counter() - start, chi2(graph, poses)))

    if prior is not None:
        poses = align_batch(poses, prior)
    return Solution(
        poses=poses,
        stages=tuple(stages),
        coincident_sets=tuple(seed.reduced.coincident_sets()),
        scale=seed.scale,
    )
