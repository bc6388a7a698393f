"""The end-to-end experiment: simulator -> front-end -> online back-end -> evaluation.

    metrics = run_experiment(ExperimentConfig("worlds/office.yaml"), Path("runs/office"))

`run_experiment` is one pure function of its config (and seed): the simulator drives the
route; every lidar scan goes through the `FrontEnd` (KISS-ICP odometry, keyframes, loop
closures); each keyframe and each loop closure goes at once to the back-end, whose current
estimate is what the loop-closure search uses. In front of the solver sits the §5 outlier
module (`linslam.outliers.OnlineOutlierFilter`), when on: a closure enters the solver only
while its latest verdict is ADMITTED; flagged ones stay in the graph file and are reported.

The back-end in the loop is `linslam.online.OnlineBackEnd`. It does not remove constraints,
so when the outlier module revises an admitted closure to REJECTED the back-end is rebuilt
from the admitted constraints (counted in `metrics.json` as `backend_rebuilds`).

**GPS.** Fixes are attached to the keyframe nearest in time (within `GPS_MAX_DT_S`) as they
arrive and handed to `OnlineBackEnd.add_gps`; from the second fixed keyframe on, the
back-end's estimate (what the loop-closure search sees) is the GPS solve in ENU, computed
incrementally (`linslam.online.gps`). The final
linslam answer with GPS is `linslam.solve(graph, refine, gps=...)` on the graph the back-end
holds after the last keyframe, the same computation (without GPS it is the online estimate).

**Baselines** run on the same final graph: the constraints the solver used (without the
flagged closures when the outlier module is on; with every closure sent when it is off).

**Outputs** (one folder, written whole or not at all: a hidden temporary sibling renamed at
the end; a stale one from a killed run is removed by the next run):

    config.yaml            the resolved experiment, world, front-end and outlier settings
    metrics.json           ATE/RPE per method, counts, timing (see `sim.harness.report`)
    report.md              a readable summary with the figures
    graph.g2o              keyframes (odometry poses) and every constraint sent, flagged too
    loops.csv              every closure sent: verdict, injected label, ground-truth error
    ground_truth.tum, odometry.tum, linslam.tum, gtsam_lm.tum, isam2.tum, lago.tum
                           keyframe trajectories (each method in its own output frame)
    map.png, trajectories.png, loops.png, errors.png
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from frontends.config import FrontEndConfig
from frontends.offline import LabelThresholds, interpolate_poses
from frontends.pipeline import FrontEnd
from linslam.errors import InputError
from linslam.formats import write_g2o, write_tum
from linslam.gps import GeodeticOrigin, GpsMeasurements, geodetic_to_enu
from linslam.graph import EdgeKind, PoseGraph
from linslam.online import OnlineBackEnd
from linslam.outliers import OnlineOutlierFilter, OutlierOptions, Verdict
from linslam.se2 import SE2, between_batch
from linslam.solver import REFINE_CHOICES, solve
from sim.errors import SimError
from sim.harness.metrics import (
    absolute_trajectory_error,
    relative_pose_error,
)
from sim.world.config import WorldConfig, load_world

logger = logging.getLogger(__name__)

#: A GPS fix is attached to the keyframe nearest in time when it is at most this far (s).
#: Keyframes come every 0.5 m or 15°, so on the move the nearest is ≤ 0.15 s away (≤ 0.3 m at
#: 2 m/s, well inside a 2 m fix); a robot standing still makes no keyframes and its fixes wait.
GPS_MAX_DT_S = 0.5

#: Methods in `metrics.json`, in the order reports show them.
METHODS = ("odometry", "linslam", "gtsam_lm", "isam2", "lago")


@dataclass(frozen=True)
class ExperimentConfig:
    """One run: a world, a route, a seed and the switches the ablations turn.

    Attributes:
        world: path to a world YAML.
        route: a route of the world; None: its default (first) route.
        seed: seeds the simulator's noise and the false-closure injection.
        gps: GPS used by the back-end (only if the world has GPS).
        outliers: the §5 outlier module in front of the solver.
        false_loops: fraction of verified closures for which a false one is injected.
        refine: the back-end's stage: "none" (the seed), "linear" or "gauss-newton".
        baselines: also run odometry, GTSAM LM, iSAM2 and LAGO on the final graph.
    """

    world: str = "worlds/office.yaml"
    route: str | None = None
    seed: int = 0
    gps: bool = True
    outliers: bool = True
    false_loops: float = 0.0
    refine: str = "linear"
    baselines: bool = True

    def validate(self) -> None:
        if self.refine not in REFINE_CHOICES:
            raise InputError(
                f"refine must be one of {', '.join(REFINE_CHOICES)}, not {self.refine!r}"
            )
        if not (0.0 <= self.false_loops <= 1.0) or math.isnan(self.false_loops):
            raise InputError(f"false_loops is a fraction in [0, 1], not {self.false_loops}")


def default_run_dir(
    config: ExperimentConfig, world: WorldConfig, runs: Path = Path("runs")
) -> Path:
    """`runs/<world>-<route>-<seed>/`."""
    route = world.default_route if config.route is None else config.route
    return runs / f"{world.name}-{route}-{config.seed}"


# --- the back-end in the loop -----------------------------------------------------------------


@dataclass
class _Closure:
    """A loop closure as sent by the front-end, and what the outlier module made of it."""

    i: int
    k: int
    T_ik: SE2
    covariance: NDArray[np.float64]
    kind: EdgeKind
    filter_edge: int | None = None
    verdict: Verdict = Verdict.ADMITTED
    reason: str = "outlier module off"
    in_solver: bool = False


@dataclass
class BackEndTimings:
    solver_s: float = 0.0
    outliers_s: float = 0.0


class GatedBackEnd:
    """The back-end the front-end drives: the §5 outlier gate in front of `OnlineBackEnd`.

    Implements the front-end's `BackEnd` protocol. Every closure is recorded; it is in the
    solver exactly while its latest verdict is ADMITTED (all of them with the gate off).
    """

    def __init__(self, refine: str, outliers: OutlierOptions | None) -> None:
        self.refine = refine
        self.solver = OnlineBackEnd(refine=refine)
        self.filter = OnlineOutlierFilter(outliers) if outliers is not None else None
        self.odometry: list[tuple[SE2, NDArray[np.float64]]] = []
        self.closures: list[_Closure] = []
        self.gps: list[tuple[int, float, float, float]] = []  # keyframe, lat, lon, sigma
        self.rebuilds = 0
        self.timings = BackEndTimings()
        self._by_filter_edge: dict[int, int] = {}

    # -- the protocol --

    def add_keyframe(self, T_prev_new: SE2, covariance: np.ndarray) -> int:
        start = time.perf_counter()
        k = self.solver.add_keyframe(T_prev_new, covariance)
        self.timings.solver_s += time.perf_counter() - start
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
        self, i: int, k: int, T_ik: SE2, covariance: np.ndarray, kind: EdgeKind
    ) -> None:
        closure = _Closure(int(i), int(k), T_ik, np.asarray(covariance, dtype=np.float64), kind)
        self.closures.append(closure)
        if self.filter is None:
            self._enter(closure)
            return
        start = time.perf_counter()
        closure.filter_edge = self.filter.add_constraint(
            i, k, T_ik.as_array(), np.linalg.inv(covariance), kind
        )
        self._by_filter_edge[closure.filter_edge] = len(self.closures) - 1
        closure.verdict, closure.reason = Verdict.PENDING, "not examined yet"
        self.timings.outliers_s += time.perf_counter() - start
        self._apply_changes()

    def estimate(self) -> np.ndarray:
        start = time.perf_counter()
        poses = self.solver.estimate()
        self.timings.solver_s += time.perf_counter() - start
        return poses

    def add_gps(self, keyframe: int, lat_deg: float, lon_deg: float, sigma_m: float) -> None:
        self.gps.append((keyframe, lat_deg, lon_deg, sigma_m))
        self.solver.add_gps(keyframe, lat_deg, lon_deg, sigma_m)

    # -- the gate --

    def finish(self) -> None:
        """After the last keyframe: the extended search for closures still pending (§5)."""
        if self.filter is not None:
            start = time.perf_counter()
            self.filter.resolve_pending()
            self.timings.outliers_s += time.perf_counter() - start
            self._apply_changes()

    def _enter(self, closure: _Closure) -> None:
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
            c = self._by_filter_edge.get(change.edge)
            if c is None:
                continue  # the trusted odometry chain
            closure = self.closures[c]
            closure.verdict, closure.reason = change.new, change.reason
            if change.new == Verdict.ADMITTED and not closure.in_solver:
                self._enter(closure)
            elif change.new != Verdict.ADMITTED and closure.in_solver:
                closure.in_solver = False
                removed = True
        if removed:
            self._rebuild()

    def _rebuild(self) -> None:
        """Replay the keyframes and the closures still admitted into a new back-end (the
        online back-end cannot take a constraint out)."""
        start = time.perf_counter()
        self.rebuilds += 1
        solver = OnlineBackEnd(refine=self.refine)
        closures_at: dict[int, list[_Closure]] = {}
        for closure in self.closures:
            if closure.in_solver:
                closures_at.setdefault(max(closure.i, closure.k), []).append(closure)
        for k, (T, covariance) in enumerate(self.odometry):
            solver.add_keyframe(T, covariance)
            for closure in closures_at.get(k, []):
                solver.add_constraint(
                    closure.i, closure.k, closure.T_ik, closure.covariance, closure.kind
                )
        for keyframe, lat, lon, sigma in self.gps:
            solver.add_gps(keyframe, lat, lon, sigma)
        self.solver = solver
        self.timings.solver_s += time.perf_counter() - start


class _GpsAttacher:
    """Attaches each fix to the keyframe nearest in time, as soon as no later keyframe can be
    nearer (the online form of `linslam.gps.attach_fixes_by_time`)."""

    def __init__(self, max_dt_s: float) -> None:
        self.max_dt_s = max_dt_s
        self.pending: list[Any] = []  # GpsFix events
        self.attached: list[tuple[int, Any]] = []
        self.dropped = 0

    def on_keyframe(self, times_s: list[float]) -> list[tuple[int, Any]]:
        """Fixes decided now that keyframe `len(times_s) - 1` exists."""
        k = len(times_s) - 1
        t_k = times_s[k]
        done, keep = [], []
        for fix in self.pending:
            if fix.t_s > t_k:
                keep.append(fix)
                continue
            best = k
            if k > 0 and abs(times_s[k - 1] - fix.t_s) <= abs(t_k - fix.t_s):
                best = k - 1
            if abs(times_s[best] - fix.t_s) <= self.max_dt_s:
                done.append((best, fix))
            else:
                self.dropped += 1
        self.pending = keep
        self.attached.extend(done)
        return done

    def on_end(self, times_s: list[float]) -> list[tuple[int, Any]]:
        done = []
        for fix in self.pending:
            if times_s and abs(times_s[-1] - fix.t_s) <= self.max_dt_s:
                done.append((len(times_s) - 1, fix))
            else:
                self.dropped += 1
        self.pending = []
        self.attached.extend(done)
        return done


# --- the run ----------------------------------------------------------------------------------


@dataclass
class RunTimings:
    simulation_s: float = 0.0
    odometry_s: float = 0.0
    loop_closure_s: float = 0.0
    outliers_s: float = 0.0
    backend_s: float = 0.0
    final_solve_s: float = 0.0
    loop_wall_s: float = 0.0
    loop_cpu_s: float = 0.0
    baselines_s: dict[str, float] = field(default_factory=dict)
    evaluation_s: float = 0.0
    outputs_s: float = 0.0


@dataclass
class RunData:
    """Everything a run produced, for the metrics, the files and the plots."""

    config: ExperimentConfig
    world: WorldConfig
    route: str
    frontend: FrontEnd
    backend: GatedBackEnd
    duration_s: float
    keyframe_times_s: NDArray[np.float64]
    truth: NDArray[np.float64]  # (N, 3) ground truth at the keyframes, world frame
    graph: PoseGraph  # every constraint sent
    solver_mask: NDArray[np.bool_]  # (M,) constraints the solver used
    estimates: dict[str, NDArray[np.float64]]  # method -> (N, 3), its own output frame
    enu_frame: set[str]  # methods whose output is in the world (ENU) frame
    gps: GpsMeasurements | None  # fixes attached to keyframes (ENU), used by the back-end or not
    gps_used: bool  # the back-end had the fixes
    coincident_sets: list[NDArray[np.intp]]
    timings: RunTimings
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def solver_graph(self) -> PoseGraph:
        return self.graph.with_edges(self.solver_mask)


def _frontend_config(config: ExperimentConfig, world: WorldConfig, threads: int) -> FrontEndConfig:
    # KISS-ICP keeps its local map within its max range of the robot: the sensor's range, so
    # a 12 m indoor lidar does not get a 30 m map that holds the whole floor
    base = FrontEndConfig().for_sensor(world.lidar.min_range_m, world.lidar.max_range_m)
    return base.model_copy(
        update={
            "odometry": base.odometry.model_copy(update={"threads": threads}),
            "false_loops": base.false_loops.model_copy(
                update={"fraction": float(config.false_loops), "seed": int(config.seed)}
            ),
        }
    )


def simulate_and_estimate(
    config: ExperimentConfig, *, progress: bool = True, threads: int | None = None
) -> RunData:
    """Drive the route with the whole pipeline in the loop and run the baselines; no files."""
    from sim.world.simulation import GpsFix, GroundTruth, LidarScan, Simulation, WheelOdometry

    config.validate()
    threads = 1 if threads is None else int(threads)
    world = load_world(config.world)
    world = world.model_copy(update={"ray_threads": threads})
    route = world.default_route if config.route is None else config.route
    gps_world = bool(world.gps.enabled)  # fixes are collected for the evaluation
    gps_on = bool(config.gps and gps_world)  # ... and given to the back-end
    frontend_config = _frontend_config(config, world, threads)
    backend = GatedBackEnd(config.refine, OutlierOptions() if config.outliers else None)
    frontend = FrontEnd(frontend_config, backend)
    attacher = _GpsAttacher(GPS_MAX_DT_S)
    timings = RunTimings()

    truth_t: list[float] = []
    truth_pose: list[NDArray[np.float64]] = []
    wheel: NDArray[np.float64] | None = None
    collision = None
    scan_s = 0.0
    start = time.perf_counter()
    cpu_start = time.process_time()
    with Simulation(world, route=route, seed=config.seed) as sim:
        duration = sim.duration_s
        bar = _progress_bar(duration, f"{world.name}/{route}", progress)
        try:
            for event in sim.run():
                if isinstance(event, GroundTruth):
                    truth_t.append(event.t_s)
                    truth_pose.append(event.pose)
                elif isinstance(event, WheelOdometry):
                    wheel = event.pose
                elif isinstance(event, LidarScan):
                    tic = time.perf_counter()
                    result = frontend.process_scan(
                        event.t_s, event.ranges_m, event.angles_rad, wheel
                    )
                    if result.keyframe is not None and gps_world:
                        times = [kf.t_s for kf in frontend.keyframes]
                        for k, fix in attacher.on_keyframe(times):
                            if gps_on:
                                backend.add_gps(k, fix.lat_deg, fix.lon_deg, fix.sigma_m)
                    scan_s += time.perf_counter() - tic
                    if bar is not None:
                        bar.update(round(event.t_s, 1) - bar.n)
                        if len(frontend.scan_times_s) % 10 == 0:
                            bar.set_postfix(
                                keyframes=len(frontend.keyframes),
                                loops=len(frontend.closures),
                                refresh=False,
                            )
                elif isinstance(event, GpsFix):
                    if gps_world:
                        attacher.pending.append(event)
                else:
                    collision = event
        finally:
            if bar is not None:
                bar.close()
    if gps_world:
        times = [kf.t_s for kf in frontend.keyframes]
        for k, fix in attacher.on_end(times):
            if gps_on:
                backend.add_gps(k, fix.lat_deg, fix.lon_deg, fix.sigma_m)
    backend.finish()
    online = backend.estimate()
    timings.loop_wall_s = time.perf_counter() - start
    timings.loop_cpu_s = time.process_time() - cpu_start
    t = frontend.timings
    timings.odometry_s = t.odometry_s
    timings.loop_closure_s = t.loop_closure_s
    timings.outliers_s = backend.timings.outliers_s
    timings.backend_s = backend.timings.solver_s
    timings.simulation_s = timings.loop_wall_s - scan_s
    if collision is not None:
        logger.warning(
            "the route stopped at t = %.1f s before hitting %s", collision.t_s, collision.obstacle
        )

    graph = frontend.pose_graph()
    n_odometry = len(frontend.odometry_constraints)
    if len(frontend.closures) != len(backend.closures):
        raise SimError("the front-end and the back-end disagree on the closures sent")
    solver_mask = np.ones(graph.num_edges, dtype=bool)
    solver_mask[n_odometry:] = [c.in_solver for c in backend.closures]
    solver_graph = graph.with_edges(solver_mask)

    keyframe_times = frontend.keyframe_times_s
    truth = interpolate_poses(np.array(truth_t), np.array(truth_pose), keyframe_times)
    origin = world.gps_origin
    gps = _gps_measurements(
        [(k, f.lat_deg, f.lon_deg, f.sigma_m) for k, f in attacher.attached],
        GeodeticOrigin(origin.lat_deg, origin.lon_deg, origin.alt_m),
    )

    estimates: dict[str, NDArray[np.float64]] = {}
    enu_frame: set[str] = set()
    start = time.perf_counter()
    gps_used = gps_on and gps is not None and len(gps) >= 2
    if gps_used:
        solution = solve(solver_graph, refine=config.refine, gps=gps)
        estimates["linslam"] = solution.poses
        coincident = list(solution.coincident_sets)
        enu_frame.add("linslam")
    else:
        estimates["linslam"] = online
        coincident = backend.solver.reduced_graph().coincident_sets()
    timings.final_solve_s = time.perf_counter() - start

    extra: dict[str, Any] = {"collision": None if collision is None else asdict(collision)}
    if config.baselines:
        estimates.update(_run_baselines(solver_graph, timings, extra))
    else:
        from sim.harness.baselines import odometry_poses

        estimates["odometry"] = odometry_poses(solver_graph)
    return RunData(
        config=config,
        world=world,
        route=route,
        frontend=frontend,
        backend=backend,
        duration_s=float(duration),
        keyframe_times_s=keyframe_times,
        truth=truth,
        graph=graph,
        solver_mask=solver_mask,
        estimates=estimates,
        enu_frame=enu_frame,
        gps=gps,
        gps_used=gps_used,
        coincident_sets=coincident,
        timings=timings,
        extra=extra,
    )


def _progress_bar(duration_s: float, name: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=round(duration_s, 1), unit="sim s", desc=name, leave=False)


def _gps_measurements(
    fixes: list[tuple[int, float, float, float]], origin: GeodeticOrigin
) -> GpsMeasurements | None:
    if not fixes:
        return None
    keyframe, lat, lon, sigma = (np.array(column) for column in zip(*fixes, strict=True))
    enu = geodetic_to_enu(lat, lon, np.full(len(lat), origin.alt_m), origin)
    return GpsMeasurements.from_fixes(keyframe, enu, sigma)


def _run_baselines(
    graph: PoseGraph, timings: RunTimings, extra: dict[str, Any]
) -> dict[str, NDArray[np.float64]]:
    from sim.harness.baselines import (
        gtsam_isam2_stream,
        gtsam_lago,
        gtsam_lm_from_odometry,
        odometry_baseline,
    )

    out: dict[str, NDArray[np.float64]] = {}
    for name, method in (
        ("odometry", odometry_baseline),
        ("gtsam_lm", gtsam_lm_from_odometry),
        ("isam2", gtsam_isam2_stream),
        ("lago", gtsam_lago),
    ):
        start = time.perf_counter()
        result = method(graph)
        timings.baselines_s[name] = time.perf_counter() - start
        out[name] = result.poses
        gtsam_error = getattr(result, "gtsam_error", None)
        if gtsam_error is not None:
            extra.setdefault("gtsam_error", {})[name] = gtsam_error
    return out


# --- evaluation -------------------------------------------------------------------------------


def _closure_labels(data: RunData, thresholds: LabelThresholds | None = None) -> list[bool]:
    """Whether each closure sent is true: its transform is within the thresholds of the
    ground truth's (injected ones are false by construction)."""
    thresholds = thresholds or LabelThresholds()
    labels = []
    for sent, closure in zip(data.frontend.closures, data.backend.closures, strict=True):
        gt = between_batch(data.truth[closure.i], data.truth[closure.k])
        err = between_batch(gt, closure.T_ik.as_array())
        ok = (
            float(np.hypot(err[0], err[1])) <= thresholds.max_translation_m
            and math.degrees(abs(float(err[2]))) <= thresholds.max_rotation_deg
        )
        labels.append(bool(ok and sent.injected is None))
    return labels


def compute_metrics(data: RunData) -> dict[str, Any]:
    """The `metrics.json` dictionary of a run."""
    truth = data.truth
    ate = {m: absolute_trajectory_error(truth, p) for m, p in data.estimates.items()}
    rpe = {m: relative_pose_error(truth, p).as_dict() for m, p in data.estimates.items()}
    metrics: dict[str, Any] = {
        "world": data.world.name,
        "route": data.route,
        "seed": data.config.seed,
        "simulated_s": data.duration_s,
        "ate_m": {m: ate[m] for m in METHODS if m in ate},
    }
    if data.gps is not None and len(data.gps) >= 2:
        # no alignment: each method's output as it is (only linslam with GPS is in ENU)
        metrics["ate_enu_m"] = {
            m: absolute_trajectory_error(truth, data.estimates[m], align=False)
            for m in METHODS
            if m in data.estimates
        }
        # georeferenced after the fact: a rigid fit of the keyframes to their GPS fixes
        metrics["ate_georeferenced_m"] = {
            m: absolute_trajectory_error(
                truth, georeference(data.estimates[m], data.gps), align=False
            )
            for m in METHODS
            if m in data.estimates
        }
        metrics["gps_sigma_m"] = float(data.world.gps.sigma_m)
    metrics["rpe"] = {m: rpe[m] for m in METHODS if m in rpe}

    closures = data.frontend.closures
    records = data.backend.closures
    labels = _closure_labels(data)
    injected = [c.injected is not None for c in closures]
    entered = [r.in_solver for r in records]
    verified = data.frontend.candidates
    metrics["keyframes"] = len(data.frontend.keyframes)
    metrics["scans"] = len(data.frontend.scan_times_s)
    metrics["coincident_sets"] = len(data.coincident_sets)
    metrics["coincident_keyframes"] = int(sum(len(s) for s in data.coincident_sets))
    metrics["loops"] = {
        "candidates": len(verified),
        "accepted": sum(1 for v in verified if v.accepted),
        "sent": len(closures),
        "rejected_by_outliers": sum(1 for e in entered if not e),
        "false_injected": sum(injected),
        "false_accepted": sum(1 for ok, e in zip(labels, entered, strict=True) if e and not ok),
        "true_rejected": sum(1 for ok, e in zip(labels, entered, strict=True) if ok and not e),
        "injected_rejected": sum(
            1 for inj, e in zip(injected, entered, strict=True) if inj and not e
        ),
        "verdicts": {v.name.lower(): sum(1 for r in records if r.verdict == v) for v in Verdict},
        "outlier_module": data.config.outliers,
        "backend_rebuilds": data.backend.rebuilds,
    }
    gps_world = data.world.gps.enabled
    metrics["gps_fixes"] = {
        "world_has_gps": gps_world,
        "used": data.gps_used,
        "given_to_backend": len(data.backend.gps),
        "keyframes_with_fix": 0 if data.gps is None else len(data.gps),
        "in_solver": "final batch solve (OnlineBackEnd stores fixes, linear stages do not use them)"
        if data.gps_used
        else "none",
    }
    t = data.timings
    loop = {
        "simulation": t.simulation_s,
        "odometry": t.odometry_s,
        "loop_closure": t.loop_closure_s,
        "outliers": t.outliers_s,
        "backend": t.backend_s,
    }
    metrics["timing_s"] = {
        **loop,
        "in_loop_total": t.loop_wall_s,
        "final_solve": t.final_solve_s,
        "baselines": dict(t.baselines_s),
    }
    metrics["timing_s"]["in_loop_cpu"] = t.loop_cpu_s
    # simulated seconds per wall second of the loop (simulator + front-end + back-end); the CPU
    # figure is the same over process CPU time, steadier on a shared machine
    metrics["realtime_factor"] = data.duration_s / t.loop_wall_s if t.loop_wall_s > 0 else None
    metrics["realtime_factor_cpu"] = data.duration_s / t.loop_cpu_s if t.loop_cpu_s > 0 else None
    metrics["chi2"] = _chi2_of(data)
    if "gtsam_error" in data.extra:
        metrics["gtsam_error"] = data.extra["gtsam_error"]
    metrics["collision"] = data.extra.get("collision")
    return metrics


def georeference(poses: NDArray[np.float64], gps: GpsMeasurements) -> NDArray[np.float64]:
    """`(N, 3)` poses moved into ENU by the rigid motion that best fits their GPS fixes."""
    from linslam.gps import align_to_fixes
    from linslam.se2 import align_batch

    theta, t = align_to_fixes(poses[:, :2], gps)
    return align_batch(poses, SE2.from_xy_theta(float(t[0]), float(t[1]), theta))


def _chi2_of(data: RunData) -> dict[str, float]:
    from linslam.cost import chi2

    graph = data.solver_graph
    return {m: float(chi2(graph, data.estimates[m])) for m in METHODS if m in data.estimates}


# --- outputs ----------------------------------------------------------------------------------


def resolved_config(data: RunData, threads: int | None) -> dict[str, Any]:
    return {
        "experiment": {**asdict(data.config), "route": data.route},
        "threads": 1 if threads is None else threads,
        "gps_max_dt_s": GPS_MAX_DT_S,
        "frontend": data.frontend.config.model_dump(mode="json"),
        "outliers": OutlierOptions().model_dump(mode="json") if data.config.outliers else None,
        "world": data.world.model_dump(mode="json"),
    }


def _loops_csv(data: RunData) -> str:
    labels = _closure_labels(data)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        [
            "i",
            "k",
            "t_i_s",
            "t_k_s",
            "x",
            "y",
            "theta",
            "injected",
            "true",
            "verdict",
            "in_solver",
            "gt_error_m",
            "reason",
        ]
    )
    times = data.keyframe_times_s
    for sent, record, ok in zip(data.frontend.closures, data.backend.closures, labels, strict=True):
        T = sent.T_ik.as_array()
        gt = between_batch(data.truth[sent.i], data.truth[sent.k])
        err = between_batch(gt, T)
        writer.writerow(
            [
                sent.i,
                sent.k,
                f"{times[sent.i]:.3f}",
                f"{times[sent.k]:.3f}",
                *(f"{v:.6f}" for v in T),
                sent.injected or "",
                int(ok),
                record.verdict.name.lower(),
                int(record.in_solver),
                f"{math.hypot(err[0], err[1]):.4f}",
                record.reason,
            ]
        )
    return buffer.getvalue()


def write_run_folder(
    folder: Path, data: RunData, metrics: dict[str, Any], threads: int | None
) -> None:
    """Write every output of a run into `folder` (an empty, temporary folder)."""
    from sim.harness.plots import write_plots
    from sim.harness.report import render_report

    write_g2o(folder / "graph.g2o", data.graph, data.frontend.keyframe_odometry_poses)
    (folder / "loops.csv").write_text(_loops_csv(data))
    times = data.keyframe_times_s
    write_tum(folder / "ground_truth.tum", times, data.truth)
    for method, poses in data.estimates.items():
        write_tum(folder / f"{method}.tum", times, poses)
    (folder / "config.yaml").write_text(
        yaml.safe_dump(resolved_config(data, threads), sort_keys=False, default_flow_style=None)
    )
    (folder / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2) + "\n")
    figures = write_plots(folder, data)
    (folder / "report.md").write_text(render_report(metrics, data.config, figures))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | float):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


_PARTIAL = ".partial-"


def _remove_stale_partials(out_dir: Path) -> None:
    """Remove temporary folders of killed runs (their process is gone)."""
    for stale in out_dir.parent.glob(f".{out_dir.name}{_PARTIAL}*"):
        pid = stale.name.rsplit(_PARTIAL, 1)[1].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _make_readable(folder: Path) -> None:
    """Ordinary permissions (temporary files and folders are created private)."""
    umask = os.umask(0)
    os.umask(umask)
    folder.chmod(0o777 & ~umask)
    for path in folder.iterdir():
        path.chmod(0o666 & ~umask)


def _check_replaceable(out_dir: Path) -> None:
    """An existing output folder is replaced only if it is empty or a previous run's."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the output path is a file; give a folder", out_dir)
    previous_run = (out_dir / "metrics.json").is_file() and (out_dir / "config.yaml").is_file()
    if out_dir.is_dir() and any(out_dir.iterdir()) and not previous_run:
        raise InputError(
            "the output folder exists and is not a previous run's (no metrics.json and "
            "config.yaml); choose another --out or empty it",
            out_dir,
        )


def run_experiment(
    config: ExperimentConfig,
    out_dir: Path,
    *,
    progress: bool = True,
    threads: int | None = None,
) -> dict[str, Any]:
    """Run the whole pipeline and write `out_dir` whole or not at all.

    Args:
        config: the experiment.
        out_dir: the run folder; an existing previous run's folder there is replaced.
        progress: a progress bar on stderr (simulated time, keyframes, loop closures).
        threads: threads of KISS-ICP and of the lidar's ray casting (default 1).

    Returns:
        the `metrics.json` dictionary.

    Raises:
        InputError, SimError (ConfigError): bad config or world, unusable output folder.
    """
    out_dir = Path(out_dir)
    config.validate()
    _check_replaceable(out_dir)
    data = simulate_and_estimate(config, progress=progress, threads=threads)
    return write_run(data, out_dir, threads=threads)


def write_run(data: RunData, out_dir: Path, *, threads: int | None = None) -> dict[str, Any]:
    """Evaluate a run and write its folder whole or not at all; returns `metrics.json`'s dict.

    The files go into a hidden temporary sibling (`.<name>.partial-<pid>-…`), renamed onto
    `out_dir` at the end; on any error, or Ctrl-C, it is removed. A partial folder left by a
    killed process is removed by the next run into the same parent.
    """
    out_dir = Path(out_dir)
    _check_replaceable(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(out_dir)
    start = time.perf_counter()
    metrics = compute_metrics(data)
    data.timings.evaluation_s = time.perf_counter() - start
    metrics["timing_s"]["evaluation"] = data.timings.evaluation_s
    tmp = Path(
        tempfile.mkdtemp(prefix=f".{out_dir.name}{_PARTIAL}{os.getpid()}-", dir=out_dir.parent)
    )
    try:
        start = time.perf_counter()
        metrics["timing_s"]["outputs"] = 0.0
        write_run_folder(tmp, data, metrics, threads)
        metrics["timing_s"]["outputs"] = time.perf_counter() - start
        (tmp / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2) + "\n")
        _make_readable(tmp)
        _check_replaceable(out_dir)
        if out_dir.exists():
            old = Path(
                tempfile.mkdtemp(
                    prefix=f".{out_dir.name}{_PARTIAL}{os.getpid()}-old-", dir=out_dir.parent
                )
            )
            old.rmdir()
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _jsonable(metrics)


__all__ = [
    "METHODS",
    "ExperimentConfig",
    "GatedBackEnd",
    "RunData",
    "compute_metrics",
    "default_run_dir",
    "run_experiment",
    "simulate_and_estimate",
    "write_run",
]
