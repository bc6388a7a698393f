"""What one run is and what it produced: `ExperimentConfig`, `RunData`, the method names.

A run drives either a simulated world or a recorded log (`ExperimentConfig.log`) through the
same pipeline; `RunData` says which by `world` (None for a log) and may lack a reference.

Data only, shared by the loop, the evaluation, the run folder, the report and the plots
(so that none of them imports another for a type).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from frontends.offline import LabelThresholds
from frontends.pipeline import FrontEnd
from linslam.errors import InputError
from linslam.gps import GpsMeasurements
from linslam.graph import PoseGraph
from linslam.online.gated import GatedBackEnd
from linslam.solver import REFINE_CHOICES
from sim.world.config import WorldConfig

#: Methods in `metrics.json`, in the order reports show them: `linslam` is the online
#: estimate (configured refine), `linslam_<stage>` each stage solved on the final graph,
#: `*_gps` GTSAM with a translation prior per GPS fix (runs with GPS only), `*_auxiliary` on
#: the graph with an auxiliary pose per keyframe (`linslam.auxiliary`).
METHODS = (
    "odometry", "linslam", "linslam_seed", "linslam_linear", "linslam_gauss_newton",
    "linslam_auxiliary", "gtsam_lm", "isam2", "lago", "gtsam_lm_gps", "isam2_gps",
    "gtsam_lm_auxiliary", "gtsam_lm_gps_auxiliary",
)  # fmt: skip


@dataclass(frozen=True)
class ExperimentConfig:
    """One run: a world (or a recorded log), a route, a seed and the switches the ablations
    turn.

    Attributes:
        world: path to a world YAML (ignored when `log` is given).
        route: a route of the world; None: its default (first) route.
        seed: seeds the simulator's noise and the false-closure injection.
        gps: GPS used by the back-end (only if the world has GPS).
        outliers: the §5 outlier module in front of the solver.
        false_loops: fraction of verified closures for which a false one is injected.
        refine: the back-end's stage: "none" (the seed), "linear" or "gauss-newton".
        baselines: also run odometry, GTSAM LM, iSAM2 and LAGO on the final graph.
        log: a recorded log instead of a world: a CARMEN .log/.log.gz or a log folder
            written by `linslam simulate`/`linslam import` (no GPS is read from it).
    """

    world: str = "worlds/office.yaml"
    route: str | None = None
    seed: int = 0
    gps: bool = True
    outliers: bool = True
    false_loops: float = 0.0
    refine: str = "linear"
    baselines: bool = True
    log: str | None = None

    def validate(self) -> None:
        if self.refine not in REFINE_CHOICES:
            raise InputError(
                f"refine must be one of {', '.join(REFINE_CHOICES)}, not {self.refine!r}"
            )
        if not (0.0 <= self.false_loops <= 1.0) or math.isnan(self.false_loops):
            raise InputError(f"false_loops is a fraction in [0, 1], not {self.false_loops}")


def default_run_dir(
    config: ExperimentConfig, world: WorldConfig | None, runs: Path = Path("runs")
) -> Path:
    """A new `runs/<world>-<route>-<seed>-<date>-<time>/` (`sim.harness.outputs`), or
    `runs/<log name>-<seed>-<date>-<time>/` for a recorded log (`world` None)."""
    from sim.harness.outputs import dated_folder

    if world is None:
        name = Path(str(config.log)).name.removesuffix(".gz").removesuffix(".log")
        return dated_folder(f"{name}-{config.seed}", runs)
    route = world.default_route if config.route is None else config.route
    return dated_folder(f"{world.name}-{route}-{config.seed}", runs)


@dataclass
class RunTimings:
    simulation_s: float = 0.0
    odometry_s: float = 0.0
    loop_closure_s: float = 0.0
    outliers_s: float = 0.0
    backend_s: float = 0.0
    final_solve_s: float = 0.0
    loop_wall_s: float = 0.0
    loop_cpu_s: float = 0.0  # with the stream's worker process (`sim.harness.overlap`)
    overlapped: bool = False  # the simulator and the odometry ran in that worker
    waited_s: float = 0.0  # wall seconds the loop waited for the worker
    worker_cpu_s: float = 0.0  # that worker's CPU seconds (part of `loop_cpu_s`; 0 inline)
    baselines_s: dict[str, float] = field(default_factory=dict)
    evaluation_s: float = 0.0
    outputs_s: float = 0.0


@dataclass
class RunData:
    """Everything a run produced, for the metrics, the files and the plots."""

    config: ExperimentConfig
    world: WorldConfig | None  # None: a recorded log (`config.log`)
    source: str  # the world's name, or the log's
    route: str
    frontend: FrontEnd
    backend: GatedBackEnd
    duration_s: float
    keyframe_times_s: NDArray[np.float64]
    truth: NDArray[np.float64] | None  # (N, 3) reference at the keyframes; None: a log without
    graph: PoseGraph  # every constraint sent
    solver_mask: NDArray[np.bool_]  # (M,) constraints the solver used
    estimates: dict[str, NDArray[np.float64]]  # method -> (N, 3), its own output frame
    enu_frame: set[str]  # methods whose output is in the world (ENU) frame
    gps: GpsMeasurements | None  # fixes attached to keyframes (ENU), used by the back-end or not
    gps_used: bool  # the back-end had the fixes
    coincident_sets: list[NDArray[np.intp]]
    timings: RunTimings
    extra: dict[str, Any] = field(default_factory=dict)
    #: when a closure counts as true against `truth` (a corrected log's reference is itself
    #: an estimate, so recorded runs use looser ones, `sim.harness.recorded`)
    label_thresholds: LabelThresholds = field(default_factory=LabelThresholds)

    @property
    def gps_world(self) -> bool:
        """The source has GPS (only simulated worlds do)."""
        return self.world is not None and bool(self.world.gps.enabled)

    @property
    def solver_graph(self) -> PoseGraph:
        return self.graph.with_edges(self.solver_mask)
