"""Cell functions: what runs one cell (the real experiment, or a fast synthetic stand-in).

A cell function runs one cell into `out_dir` (which does not exist yet) and returns its
metrics (the metrics.json dict). It must be importable by name (a module-level function or
a functools.partial of one) so that spawned workers and Ray tasks can load it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sim.harness.ablation.grid import Cell
from sim.harness.metrics import absolute_trajectory_error

CellFunction = Callable[[Cell, Path], Mapping[str, Any]]


def cell_configuration(cell: Cell, function: CellFunction) -> dict[str, Any]:
    """The resolved configuration a cell's result depends on: its parameters, the world as
    loaded (defaults filled in, so an edited comment changes nothing), and for
    the real experiment the front-end, outlier and back-end settings that follow from them.
    Its hash (`configuration_sha256`) keys the cell's folder when a sweep resumes."""
    inner = function.func if isinstance(function, functools.partial) else function
    path = Path(cell.world)
    stat = path.stat()
    world = _load_world_cached(str(path), stat.st_mtime_ns, stat.st_size)
    configuration: dict[str, Any] = {
        "parameters": cell.parameters(),
        "world": world.model_dump(mode="json"),
    }
    if inner is run_experiment_cell:
        from linslam.outliers.options import OutlierOptions
        from sim.harness.loop import _frontend_config, resolved_backend_options

        config = _experiment_config(cell)
        route_world = world.for_route(cell.route)  # the front-end follows the route's lidar
        configuration["frontend"] = _frontend_config(config, route_world, 1).model_dump(mode="json")
        outliers = OutlierOptions().model_dump(mode="json") if cell.outliers else None
        configuration["outliers"] = outliers
        configuration["backend"] = resolved_backend_options(cell.refine, {}, cell.gps)
    return configuration


@functools.lru_cache(maxsize=32)
def _load_world_cached(path: str, mtime_ns: int, size: int):
    """A world loaded once per sweep (keyed by its file's state: an edit loads it anew)."""
    from sim.world.config import load_world

    return load_world(path)


def configuration_sha256(configuration: Mapping[str, Any]) -> str:
    """SHA-256 of a configuration's canonical JSON (sorted keys)."""
    text = json.dumps(configuration, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _experiment_config(cell: Cell):
    from sim.harness.run_data import ExperimentConfig

    return ExperimentConfig(
        world=cell.world,
        route=cell.route,
        seed=cell.seed,
        gps=cell.gps,
        outliers=cell.outliers,
        false_loops=cell.false_loops,
        refine=cell.refine,
        baselines=cell.baselines,
    )


def run_experiment_cell(cell: Cell, out_dir: Path) -> dict[str, Any]:
    """The default cell: the real experiment (simulator, KISS-ICP, linslam, baselines)."""
    from sim.harness.experiment import run_experiment

    return run_experiment(_experiment_config(cell), out_dir, progress=False, threads=1)


def synthetic_cell(cell: Cell, out_dir: Path, num_keyframes: int = 80) -> dict[str, Any]:
    """A cell on a synthetic pose graph instead of the simulator: fast, for tests and demos.

    Uses the cell's seed and switches, not its world: a noisy random trajectory with loop
    closures (`linslam.synthetic`), `round(false_loops × loops)` false closures injected,
    the outlier test (§5) when `outliers`, GPS fixes (σ 0.5 m, every 4th keyframe, in the
    truth frame) when `gps`, then `linslam.solve`. Writes `out_dir/metrics.json`.
    """
    from linslam import EdgeKind, solve
    from linslam.gps import GpsMeasurements
    from linslam.injection import inject_false_loops
    from linslam.outliers import admitted_graph, detect_outliers
    from linslam.se2 import compose_batch
    from linslam.synthetic import synthetic_graph

    graph_seq, loops_seq, gps_seq = np.random.SeedSequence(cell.seed).spawn(3)
    truth = synthetic_graph(
        num_keyframes, int(graph_seq.generate_state(1)[0]), noise=True, max_loops=20
    )
    graph, true_poses = truth.graph, truth.true_poses
    num_loops = int(np.sum(graph.kind == EdgeKind.LOOP))
    num_false = round(cell.false_loops * num_loops)
    graph, injected = inject_false_loops(graph, num_false, int(loops_seq.generate_state(1)[0]))

    start = time.perf_counter()
    rejected = np.zeros(graph.num_edges, bool)
    if cell.outliers:
        report = detect_outliers(graph)
        rejected = report.flagged_mask
        graph = admitted_graph(graph, report)
    gps = None
    if cell.gps:
        rng = np.random.default_rng(gps_seq)
        keyframes = np.arange(0, num_keyframes, 4)
        enu_m = true_poses[keyframes, :2] + rng.normal(0.0, 0.5, (len(keyframes), 2))
        gps = GpsMeasurements(keyframes, enu_m, np.full(len(keyframes), 0.5))
    solution = solve(graph, refine=cell.refine, gps=gps)  # type: ignore[arg-type]
    seconds = time.perf_counter() - start

    steps = np.zeros((num_keyframes, 3))
    chain = (truth.graph.kind == EdgeKind.ODOMETRY) & (truth.graph.edge_k == truth.graph.edge_i + 1)
    steps[truth.graph.edge_k[chain]] = truth.graph.T_ik[chain]
    odometry = np.zeros((num_keyframes, 3))
    for n in range(1, num_keyframes):
        odometry[n] = compose_batch(odometry[n - 1], steps[n])
    metrics: dict[str, Any] = {
        "ate_m": {
            "odometry": absolute_trajectory_error(true_poses, odometry),
            "linslam": absolute_trajectory_error(true_poses, solution.poses),
        },
        "keyframes": num_keyframes,
        "coincident_sets": len(solution.coincident_sets),
        "loops": {
            "verified": num_loops,
            "injected": num_false,
            "rejected": int(rejected.sum()),
            "injected_rejected": int(np.sum(rejected & injected)),
        },
        "gps_fixes": 0 if gps is None else len(gps),
        "timing_s": {"linslam": seconds},
    }
    if gps is not None:
        error = solution.poses[:, :2] - true_poses[:, :2]
        metrics["ate_enu_m"] = {"linslam": float(np.sqrt(np.mean(np.sum(error**2, axis=1))))}
    out_dir.mkdir(parents=True)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics
