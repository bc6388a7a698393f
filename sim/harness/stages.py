"""linslam's stages solved in batch on a run's final graph, beside its online estimate.

`linslam` in a run is the online back-end's estimate with the configured refine. Every run
also reports each stage of `linslam.solve` as a method of its own, solved on the graph the
solver used, with the coincident sets the online back-end formed on arrival (§2.3) and the
same GPS fixes:

    linslam_seed          the seed's method alone (§2-§6; with GPS the §4.2 triangles and a
                          rigid alignment to the fixes), refine="none"
    linslam_linear        + the linear stage (with GPS: the chordal relaxation and the fixes
                          as position priors, multipath gated), refine="linear"
    linslam_gauss_newton  + the polish to the minimum of g2o's χ² (with GPS: plus the fixes'
                          χ²), refine="gauss-newton"

so that a run shows what each stage gives, and where one is worse than odometry.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from linslam.gps import GpsMeasurements
from linslam.graph import PoseGraph
from linslam.solver import solve
from linslam.structure import grow_spanning_tree

#: The stage methods, in pipeline order, and the `linslam.solve` stage each one is.
STAGE_METHODS: dict[str, str] = {
    "linslam_seed": "seed",
    "linslam_linear": "linear",
    "linslam_gauss_newton": "gauss-newton",
}


@dataclass
class StageEstimates:
    """Each stage's `(N, 3)` poses (ENU with GPS), its seconds, and what GPS did in it."""

    poses: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    #: method -> `(M,)` fixes the stage was solved without (the gate), None without GPS.
    gps_rejected: dict[str, NDArray[np.bool_] | None] = field(default_factory=dict)
    gps_triangles: int = 0


def coincidence_thresholds(graph: PoseGraph, group: NDArray[np.intp]) -> NDArray[np.float64]:
    """`(N,)` thresholds in metres that make the batch merge exactly the keyframes the online
    back-end merged (`group`: its set of every keyframe): a keyframe joins its predecessor's
    set iff its step is below the threshold, so a joined one gets its step plus a metre and
    every other one zero (no step is shorter)."""
    tree = grow_spanning_tree(graph)
    step = np.hypot(tree.T_parent_node[:, 0], tree.T_parent_node[:, 1])
    has_parent = tree.parent >= 0
    joined = np.zeros(graph.num_nodes, dtype=bool)
    joined[has_parent] = group[has_parent] == group[tree.parent[has_parent]]
    return np.where(joined, step + 1.0, 0.0)


def stage_estimates(
    graph: PoseGraph, group: NDArray[np.intp], gps: GpsMeasurements | None
) -> StageEstimates:
    """Every stage of `linslam.solve` on `graph` with the online coincident sets `group`.

    Two solves: refine="none" for the seed (with GPS: every fix, no gate, as the seed has
    it) and refine="gauss-newton", whose linear stage is the refine="linear" answer.
    """
    eps = coincidence_thresholds(graph, group)
    out = StageEstimates()
    start = time.perf_counter()
    seed = solve(graph, refine="none", eps=eps, gps=gps)
    out.seconds["linslam_seed"] = time.perf_counter() - start
    out.poses["linslam_seed"] = seed.poses
    out.gps_rejected["linslam_seed"] = seed.gps_rejected
    out.gps_triangles = seed.gps_triangles
    full = solve(graph, refine="gauss-newton", eps=eps, gps=gps)
    by_name = {stage.name: stage for stage in full.stages}
    out.seconds["linslam_linear"] = by_name["seed"].seconds + by_name["linear"].seconds
    out.seconds["linslam_gauss_newton"] = full.seconds
    for method in ("linslam_linear", "linslam_gauss_newton"):
        out.poses[method] = by_name[STAGE_METHODS[method]].poses  # first keyframe's or ENU
        out.gps_rejected[method] = full.gps_rejected
    return out
