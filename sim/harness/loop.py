"""The loop: simulator -> front-end -> gated online back-end, then the baselines.

`simulate_and_estimate` drives the route; every lidar scan goes through the `FrontEnd`
(KISS-ICP odometry, keyframes, loop closures); each keyframe and each loop closure goes at
once to `linslam.online.GatedBackEnd`, whose current estimate is what the loop-closure
search uses. GPS fixes are attached to the keyframe nearest in time (within
`GPS_MAX_DT_S`) as they arrive and handed to the back-end, whose estimates are then in the
world's ENU frame. `linslam` is the online estimate after the last keyframe; each stage of
`linslam.solve` is then solved on the final graph (`sim.harness.stages`), and the
baselines run on the same graph: the constraints the solver used (with GPS, GTSAM also
with the fixes the GPS gate admitted). That end of a run, `finish_run`, is shared with the
loop on a recorded log (`sim.harness.recorded`).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from frontends.config import FrontEndConfig, merge_config
from frontends.offline import LabelThresholds, interpolate_poses
from frontends.pipeline import FrontEnd
from frontends.scan_registrar import RegisteredScan
from frontends.uncertainty import auxiliary_odometry
from linslam.auxiliary import AuxiliaryGraph
from linslam.gps import GeodeticOrigin, GpsMeasurements, geodetic_to_enu
from linslam.graph import PoseGraph
from linslam.online.gated import GatedBackEnd
from linslam.outliers.options import OutlierOptions
from linslam.solver import solve
from sim.errors import SimError
from sim.harness.overlap import ScanStream, overlap_available
from sim.harness.progress import Progress
from sim.harness.run_data import ExperimentConfig, RunData, RunTimings
from sim.harness.stages import stage_estimates
from sim.world.config import WorldConfig, load_world

logger = logging.getLogger(__name__)

#: A GPS fix is attached to the keyframe nearest in time when it is at most this far (s).
#: Keyframes come every 0.5 m or 15°, so on the move the nearest is ≤ 0.15 s away (≤ 0.3 m at
#: 2 m/s, well inside a 2 m fix); a robot standing still makes no keyframes and its fixes wait.
GPS_MAX_DT_S = 0.5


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


def _frontend_config(
    config: ExperimentConfig, world: WorldConfig, threads: int, overrides=None
) -> FrontEndConfig:
    # KISS-ICP keeps its local map within its max range of the robot: the sensor's range, so
    # a 12 m indoor lidar does not get a 30 m map that holds the whole floor
    base = FrontEndConfig().for_sensor(world.lidar.min_range_m, world.lidar.max_range_m)
    if overrides:
        base = merge_config(base, overrides)
    return base.model_copy(
        update={
            "odometry": base.odometry.model_copy(update={"threads": threads}),
            "false_loops": base.false_loops.model_copy(
                update={"fraction": float(config.false_loops), "seed": int(config.seed)}
            ),
        }
    )


def simulate_and_estimate(
    config: ExperimentConfig,
    *,
    progress: bool = True,
    threads: int | None = None,
    overrides: dict[str, Any] | None = None,
    overlap: bool | None = None,
) -> RunData:
    """Drive the route with the whole pipeline in the loop and run the baselines; no files.
    `overrides`: front-end settings over those derived from the world (a front-end YAML's
    mapping, `frontends.config.read_frontend_overrides`). `overlap`: the simulator and the
    odometry in a worker process (`sim.harness.overlap`; same results); None: where the
    machine has two cores."""
    from sim.world.simulation import GpsFix, GroundTruth

    config.validate()
    threads = 1 if threads is None else int(threads)
    world = load_world(config.world)
    world = world.model_copy(update={"ray_threads": threads})
    route = world.default_route if config.route is None else config.route
    world = world.for_route(route)  # the sensors the route is driven with
    gps_world = bool(world.gps.enabled)  # fixes are collected for the evaluation
    gps_on = bool(config.gps and gps_world)  # ... and given to the back-end
    frontend_config = _frontend_config(config, world, threads, overrides)
    origin = world.gps_origin
    # OnlineBackEnd's defaults (what the seed gives), plus the world's GPS origin
    backend_options: dict[str, Any] = {
        "gps_origin": GeodeticOrigin(origin.lat_deg, origin.lon_deg, origin.alt_m)
    }
    odometry_model = frontend_config.uncertainty.resolved_odometry_model(gps_on, config.refine)
    backend = GatedBackEnd(
        config.refine,
        OutlierOptions() if config.outliers else None,
        odometry_model=odometry_model,
        **backend_options,
    )
    frontend = FrontEnd(frontend_config, backend)
    attacher = _GpsAttacher(GPS_MAX_DT_S)
    timings = RunTimings()

    truth_t: list[float] = []
    truth_pose: list[NDArray[np.float64]] = []
    collision = None
    solver_s_at_keyframe: list[float] = []  # the back-end's seconds so far, at each keyframe
    keyframe_times: list[float] = []  # grown with the keyframes: O(1) per keyframe, not O(N)
    start = time.perf_counter()
    cpu_start = time.process_time()
    overlap = overlap_available() if overlap is None else bool(overlap)
    with ScanStream(
        world,
        route,
        config.seed,
        frontend_config.odometry,
        overlap=overlap,
        # the keyframes and their steps' second registration read only the odometry: made
        # in the worker too, off the loop's process
        keyframes=frontend_config.keyframes,
        step_fits=frontend_config.uncertainty.from_registration,
    ) as stream:
        duration = stream.duration_s
        bar = Progress(round(duration, 1), "sim s", f"{world.name}/{route}", enabled=progress)
        try:
            for event in stream.events():
                if isinstance(event, GroundTruth):
                    truth_t.append(event.t_s)
                    truth_pose.append(event.pose)
                elif isinstance(event, RegisteredScan):
                    result = frontend.process_registered(event)
                    if result.keyframe is not None:
                        solver_s_at_keyframe.append(backend.timings.solver_s)
                        keyframe_times.append(frontend.keyframes[-1].t_s)
                    if result.keyframe is not None and gps_world:
                        for k, fix in attacher.on_keyframe(keyframe_times):
                            if gps_on:
                                backend.add_gps(k, fix.lat_deg, fix.lon_deg, fix.sigma_m)
                    if len(frontend.scan_times_s) % 10 == 0:
                        bar.set_postfix(
                            keyframes=len(frontend.keyframes), loops=len(frontend.closures)
                        )
                    bar.update_to(round(event.t_s, 1))
                elif isinstance(event, GpsFix):
                    if gps_world:
                        attacher.pending.append(event)
                else:
                    collision = event
        finally:
            bar.close()
    if gps_world:
        for k, fix in attacher.on_end(keyframe_times):
            if gps_on:
                backend.add_gps(k, fix.lat_deg, fix.lon_deg, fix.sigma_m)
    backend.finish()
    online = backend.estimate()
    loop_timings(timings, frontend, backend, start, cpu_start, stream.timings.simulation_s)
    # the worker's CPU time is the loop's too (0 inline, where the loop's own holds it)
    timings.loop_cpu_s += stream.timings.worker_cpu_s
    timings.worker_cpu_s = stream.timings.worker_cpu_s
    timings.overlapped = overlap
    timings.waited_s = stream.timings.waited_s
    if collision is not None:
        logger.info(
            "the route stopped at t = %.1f s before hitting %s", collision.t_s, collision.obstacle
        )

    keyframe_times = frontend.keyframe_times_s
    truth = interpolate_poses(np.array(truth_t), np.array(truth_pose), keyframe_times)
    gps = _gps_measurements(
        [(k, f.lat_deg, f.lon_deg, f.sigma_m) for k, f in attacher.attached],
        GeodeticOrigin(origin.lat_deg, origin.lon_deg, origin.alt_m),
    )
    return finish_run(
        config,
        frontend,
        backend,
        timings,
        online=online,
        world=world,
        source=world.name,
        route=route,
        duration_s=float(duration),
        truth=truth,
        gps=gps,
        gps_on=gps_on,
        backend_options=backend_options,
        solver_s_at_keyframe=solver_s_at_keyframe,
        extra={"collision": collision_record(collision)},
    )


def loop_timings(
    timings: RunTimings,
    frontend: FrontEnd,
    backend: GatedBackEnd,
    start: float,
    cpu_start: float,
    source_s: float,
) -> None:
    """Fill `timings` once the stream has ended: wall and CPU time since `start`/`cpu_start`,
    each module's share, and `source_s`, the time the source of the scans took (the
    simulator, or reading a log)."""
    timings.loop_wall_s = time.perf_counter() - start
    timings.loop_cpu_s = time.process_time() - cpu_start
    timings.odometry_s = frontend.timings.odometry_s
    timings.loop_closure_s = frontend.timings.loop_closure_s
    timings.outliers_s = backend.timings.outliers_s
    timings.backend_s = backend.timings.solver_s
    timings.simulation_s = source_s


def finish_run(
    config: ExperimentConfig,
    frontend: FrontEnd,
    backend: GatedBackEnd,
    timings: RunTimings,
    *,
    online: NDArray[np.float64],
    world: WorldConfig | None,
    source: str,
    route: str,
    duration_s: float,
    truth: NDArray[np.float64] | None,
    backend_options: dict[str, Any],
    solver_s_at_keyframe: list[float],
    gps: GpsMeasurements | None = None,
    gps_on: bool = False,
    extra: dict[str, Any] | None = None,
    label_thresholds: LabelThresholds | None = None,
) -> RunData:
    """The run once the stream has ended (`backend.finish()` called, `online` its estimate):
    the graph the solver used, every linslam stage solved on it, the baselines on it.
    Shared by simulated and recorded runs; `backend_options`: what the run gave
    `OnlineBackEnd`, `solver_s_at_keyframe`: the back-end's seconds so far at each keyframe."""
    graph = frontend.pose_graph()
    n_odometry = len(frontend.odometry_constraints)
    if len(frontend.closures) != len(backend.closures):
        raise SimError("the front-end and the back-end disagree on the closures sent")
    solver_mask = np.ones(graph.num_edges, dtype=bool)
    solver_mask[n_odometry:] = [c.in_solver for c in backend.closures]
    solver_graph = graph.with_edges(solver_mask)

    estimates: dict[str, NDArray[np.float64]] = {"linslam": online}
    gps_used = gps_on and gps is not None and len(gps) >= 2
    enu_frame: set[str] = {"linslam"} if gps_used else set()
    reduced = backend.solver.reduced_graph()
    coincident = reduced.coincident_sets()
    start = time.perf_counter()
    stages = stage_estimates(solver_graph, reduced.group, gps if gps_used else None)
    timings.final_solve_s = time.perf_counter() - start
    estimates.update(stages.poses)
    # the odometry as registrations against a drifting map (an auxiliary pose per keyframe,
    # `linslam.auxiliary`): the linear stage on that graph
    # (a run that stopped at its first keyframe has no odometry to split: no such stage)
    # (with `uncertainty.long_run` the step covariances already carry the long run: a split
    # would take the drift out a second time, so that run has no auxiliary stage)
    auxiliary = None
    long_run = frontend.config.uncertainty.long_run
    if frontend.odometry_constraints and not long_run:
        auxiliary = auxiliary_odometry(
            solver_graph,
            [o.disagreement for o in frontend.odometry_constraints],
            [o.independent for o in frontend.odometry_constraints],
        )
        start = time.perf_counter()
        solution = solve(auxiliary.graph, refine="linear", gps=gps if gps_used else None)
        stages.seconds["linslam_auxiliary"] = time.perf_counter() - start
        estimates["linslam_auxiliary"] = auxiliary.keyframe_poses(solution.poses)
    extra = {} if extra is None else dict(extra)
    extra["backend"] = resolved_backend_options(config.refine, backend_options, gps_used)
    extra["backend"]["odometry_model"] = backend.odometry_model
    if long_run:
        extra["auxiliary_stage"] = "skipped: uncertainty.long_run already scales the steps"
    admitted = None
    if gps_used:
        enu_frame.update(stages.poses)
        if auxiliary is not None:
            enu_frame.add("linslam_auxiliary")
        rejected = stages.gps_rejected["linslam_linear"]
        admitted = gps if rejected is None else gps.subset(~rejected)
        extra["gps_stages"] = {
            "triangles": stages.gps_triangles,
            "rejected": {
                m: 0 if r is None else int(r.sum()) for m, r in stages.gps_rejected.items()
            },
            "online_rejected": int(np.sum(backend.solver.gps_rejected))
            if backend.solver.gps_rejected is not None
            else 0,
        }
    extra["stage_seconds"] = stages.seconds
    # the back-end's time per keyframe: its arrival, the estimate the front-end reads, and the
    # closures found with it (GPS fixes attached to it enter with the next one's estimate)
    extra["update_ms"] = {"linslam": 1e3 * np.diff(solver_s_at_keyframe, prepend=0.0)}
    if config.baselines:
        estimates.update(_run_baselines(solver_graph, timings, extra, admitted, auxiliary))
        if admitted is not None:
            enu_frame.update(("gtsam_lm_gps", "isam2_gps"))
            if auxiliary is not None:
                enu_frame.add("gtsam_lm_gps_auxiliary")
    else:
        from sim.harness.baselines import odometry_poses

        estimates["odometry"] = odometry_poses(solver_graph)
    return RunData(
        config=config,
        world=world,
        source=source,
        route=route,
        frontend=frontend,
        backend=backend,
        duration_s=duration_s,
        keyframe_times_s=frontend.keyframe_times_s,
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
        label_thresholds=label_thresholds or LabelThresholds(),
    )


def resolved_backend_options(
    refine: str, options: dict[str, Any], gps_used: bool
) -> dict[str, Any]:
    """Every setting of the back-end of a run (for config.yaml): the online back-end's
    options (its defaults, overridden by `options`) and the final GPS solve's."""
    import inspect
    from dataclasses import asdict

    from linslam.gps import GpsOptions
    from linslam.online.backend import OnlineBackEnd

    online: dict[str, Any] = {}
    for name, parameter in inspect.signature(OnlineBackEnd.__init__).parameters.items():
        if name in ("self", "refine") or parameter.default is inspect.Parameter.empty:
            continue
        value = options.get(name, parameter.default)
        online[name] = asdict(value) if hasattr(value, "__dataclass_fields__") else value
    return {
        "class": "linslam.online.GatedBackEnd",
        "refine": refine,
        "online": online,
        "answer": "the online estimate",
        # the stages solved on the final graph (linslam_seed/linear/gauss_newton)
        "stages": (
            {"gps": True, "gps_options": asdict(GpsOptions())} if gps_used else {"gps": False}
        ),
    }


def collision_record(collision: Any) -> dict[str, Any] | None:
    """The JSON-ready record of a `Collision` event (None when the route was driven whole):
    when, where the robot stopped (x, y, θ in the world frame) and what it was about to hit."""
    if collision is None:
        return None
    return {
        "t_s": float(collision.t_s),
        "pose": [float(v) for v in collision.pose],
        "obstacle": str(collision.obstacle),
    }


def _gps_measurements(
    fixes: list[tuple[int, float, float, float]], origin: GeodeticOrigin
) -> GpsMeasurements | None:
    if not fixes:
        return None
    keyframe, lat, lon, sigma = (np.array(column) for column in zip(*fixes, strict=True))
    enu = geodetic_to_enu(lat, lon, np.full(len(lat), origin.alt_m), origin)
    return GpsMeasurements.from_fixes(keyframe, enu, sigma)


def _run_baselines(
    graph: PoseGraph,
    timings: RunTimings,
    extra: dict[str, Any],
    gps: GpsMeasurements | None = None,
    auxiliary: AuxiliaryGraph | None = None,
) -> dict[str, NDArray[np.float64]]:
    """Odometry and GTSAM on the final graph; with `gps` (the fixes linslam's gate admitted)
    also GTSAM LM and iSAM2 with a translation prior per fix; with `auxiliary` (the graph
    with an auxiliary pose per keyframe) GTSAM LM on that graph, with GPS as above."""
    from functools import partial

    from sim.harness.baselines import (
        gtsam_isam2_stream,
        gtsam_lago,
        gtsam_levenberg_marquardt,
        gtsam_lm_from_odometry,
        gtsam_lm_gps,
        odometry_baseline,
        odometry_poses,
    )

    methods = [
        ("odometry", odometry_baseline),
        ("gtsam_lm", gtsam_lm_from_odometry),
        ("isam2", gtsam_isam2_stream),
        ("lago", gtsam_lago),
    ]
    if gps is not None:
        methods += [
            ("gtsam_lm_gps", partial(gtsam_lm_gps, gps=gps)),
            ("isam2_gps", partial(gtsam_isam2_stream, gps=gps)),
        ]
    graphs = {}
    if auxiliary is not None:
        name = "gtsam_lm_auxiliary" if gps is None else "gtsam_lm_gps_auxiliary"
        # from chained odometry as the other LM baselines, each auxiliary pose at its
        # keyframe's (the auxiliary graph has no keyframe chain: a spanning tree of it
        # would reach keyframes through closures first)
        start = auxiliary.initial_poses(odometry_poses(graph))
        methods.append(
            (
                name,
                partial(gtsam_levenberg_marquardt, initial_poses=start, name="gtsam-lm-auxiliary")
                if gps is None
                else partial(gtsam_lm_gps, gps=gps, initial_poses=start),
            )
        )
        graphs[name] = auxiliary.graph
    out: dict[str, NDArray[np.float64]] = {}
    for name, method in methods:
        start = time.perf_counter()
        result = method(graphs.get(name, graph))
        timings.baselines_s[name] = time.perf_counter() - start
        out[name] = result.poses if name not in graphs else auxiliary.keyframe_poses(result.poses)
        gtsam_error = getattr(result, "gtsam_error", None)
        if gtsam_error is not None:
            extra.setdefault("gtsam_error", {})[name] = gtsam_error
        update_ms = getattr(result, "update_ms", None)
        if update_ms is not None:  # iSAM2: its per-keyframe latency, beside linslam's
            extra.setdefault("update_ms", {})[name] = update_ms
    return out
