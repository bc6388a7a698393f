"""The loop on a recorded log: its scans -> front-end -> gated online back-end, then the
baselines, exactly as `sim.harness.loop` does for a simulated route.

The log is a CARMEN `.log`/`.log.gz` or a log folder (`linslam simulate`/`linslam import`),
read by `frontends.recorded`. Its scans go through the `FrontEnd` in order with the wheel
odometry at each scan as the motion prior; the front-end's settings are derived from the log
(`frontends.sensor_profile`) and `overrides` change only what they name. The reference, when
the log has one (a simulation's ground truth, a corrected log's poses), is read at the
keyframes' scans for the evaluation only: nothing in the loop sees it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from frontends.carmen import is_carmen_path
from frontends.offline import LabelThresholds
from frontends.pipeline import FrontEnd
from frontends.recorded import read_recorded_log
from frontends.sensor_profile import frontend_config_for_log
from linslam.online.gated import GatedBackEnd
from linslam.outliers.options import OutlierOptions
from sim.harness.evaluation import step_errors
from sim.harness.loop import finish_run, loop_timings
from sim.harness.progress import Progress
from sim.harness.run_data import ExperimentConfig, RunData, RunTimings

#: A corrected log's reference is itself a SLAM estimate, jittering ~0.3° per scan (measured
#: in docs/decisions.md): a closure counts as false when it is off by more than 0.5 m or 5°
#: (the issue's fixed definition), not the 0.3 m / 2° of a simulation's exact ground truth.
RECORDED_LABELS = LabelThresholds(max_translation_m=0.5, max_rotation_deg=5.0)


def estimate_log(
    config: ExperimentConfig,
    *,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    threads: int | None = None,
) -> RunData:
    """Run `config.log` through the whole pipeline and the baselines; no files.

    Raises:
        InputError: no such log, or one that cannot be read (one line, what and where).
    """
    config.validate()
    if config.log is None:
        raise ValueError("estimate_log needs a config with a log")
    path = Path(config.log)
    log = read_recorded_log(path)
    overrides = dict(overrides or {})
    # the experiment's switches, as a simulated run sets them (`sim.harness.loop`)
    overrides["odometry"] = {
        **overrides.get("odometry", {}),
        "threads": 1 if threads is None else int(threads),
    }
    overrides["false_loops"] = {
        **overrides.get("false_loops", {}),
        "fraction": float(config.false_loops),
        "seed": int(config.seed),
    }
    frontend_config, profile = frontend_config_for_log(log, overrides)
    backend_options: dict[str, Any] = {}  # OnlineBackEnd's defaults, as a simulated run's
    backend = GatedBackEnd(
        config.refine,
        OutlierOptions() if config.outliers else None,
        odometry_model=frontend_config.uncertainty.resolved_odometry_model(False, config.refine),
        **backend_options,
    )
    frontend = FrontEnd(frontend_config, backend)
    wheel = log.wheel_at_scans()
    timings = RunTimings()

    bar = Progress(log.scans, "scan", log.name or path.name, enabled=progress)
    pipeline_s = 0.0
    solver_s_at_keyframe: list[float] = []  # the back-end's seconds so far, at each keyframe
    start = time.perf_counter()
    cpu_start = time.process_time()
    try:
        for s in range(log.scans):
            tic = time.perf_counter()
            result = frontend.process_scan(
                float(log.scan_times_s[s]),
                log.ranges_m[s],
                log.angles_rad,
                None if wheel is None else wheel[s],
            )
            pipeline_s += time.perf_counter() - tic
            if result.keyframe is not None:
                solver_s_at_keyframe.append(backend.timings.solver_s)
            if bar is not None:
                bar.update()
                if s % 50 == 0:
                    bar.set_postfix(keyframes=len(frontend.keyframes), loops=len(frontend.closures))
    finally:
        if bar is not None:
            bar.close()
    backend.finish()
    online = backend.estimate()
    loop_timings(timings, frontend, backend, start, cpu_start, pipeline_s)

    truth_scans = log.truth_at_scans()
    scan_index = np.array([kf.scan_index for kf in frontend.keyframes], dtype=np.intp)
    truth = None if truth_scans is None else truth_scans[scan_index]
    extra: dict[str, Any] = {
        "log": {
            "path": str(path),
            "name": log.name,
            "scans": log.scans,
            "wheel_odometry": wheel is not None,
            "reference": truth is not None,
            "sensor": profile.as_dict(),
            "warnings": list(log.warnings),
        },
        "log_warnings": list(log.warnings),
    }
    if truth_scans is not None:
        extra["odometry_steps"] = step_errors(truth_scans, np.array(frontend.scan_poses))
    duration = float(log.scan_times_s[-1] - log.scan_times_s[0]) if log.scans else 0.0
    return finish_run(
        config,
        frontend,
        backend,
        timings,
        online=online,
        world=None,
        source=log.name or path.name,
        route="log",
        duration_s=duration,
        truth=truth,
        backend_options=backend_options,
        solver_s_at_keyframe=solver_s_at_keyframe,
        extra=extra,
        # a simulation's log folder carries its exact ground truth: the simulated labels
        label_thresholds=RECORDED_LABELS if is_carmen_path(path) else LabelThresholds(),
    )
