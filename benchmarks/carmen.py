"""Recorded CARMEN logs through the whole pipeline in the loop, scored against their reference.

    .venv/bin/python -m benchmarks.carmen [--logs intel aces freiburg-079] [--markdown]

For each corrected log in `../shared/data/carmen`: the front-end with the settings derived
from the log (`frontends.sensor_profile`), the §5 outlier gate and linslam's online back-end
in the loop (the same `GatedBackEnd` as `linslam run`), then odometry, GTSAM LM and LAGO on
the graph the solver used. Reported per log:

- per-step odometry error of the front-end (consecutive scans) against the reference, and of
  the wheel prior alone;
- ATE and RPE per method (keyframes, after the best rigid alignment);
- loop closures: candidates, accepted by the front-end, admitted by the outlier module, false
  ones admitted (off the reference by more than 0.5 m or 5°), and recall: the share of
  reference revisits (a keyframe within 1 m and 30° of an earlier one that is at least 5 m of
  travel behind) closed by an admitted true closure. These thresholds are fixed, independent
  of the search settings;
- scans per second of the in-loop pipeline (front-end, outlier module, online back-end) and
  of the whole run with the baselines, both measured in this process.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from frontends.carmen import read_carmen_log
from frontends.pipeline import FrontEnd
from frontends.sensor_profile import config_for_log
from linslam.errors import LinslamError
from linslam.formats import write_g2o, write_tum
from linslam.online import GatedBackEnd
from linslam.outliers import OutlierOptions
from linslam.se2 import between_batch
from linslam.solver import solve
from sim.harness.metrics import absolute_trajectory_error, relative_pose_error

CARMEN = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "carmen"
LOGS = ("intel", "aces", "freiburg-079")

#: Recall and false-closure thresholds (the issue's, fixed).
REVISIT_DISTANCE_M = 1.0
REVISIT_TURN_DEG = 30.0
REVISIT_MIN_TRAVEL_M = 5.0
FALSE_TRANSLATION_M = 0.5
FALSE_ROTATION_DEG = 5.0


def step_errors(reference: np.ndarray, estimate: np.ndarray) -> dict[str, float]:
    """Median and 95th percentile of the per-step translation and heading errors."""
    e = between_batch(
        between_batch(reference[:-1], reference[1:]), between_batch(estimate[:-1], estimate[1:])
    )
    xy = np.hypot(e[:, 0], e[:, 1])
    deg = np.degrees(np.abs(e[:, 2]))
    return {
        "xy_median_m": float(np.median(xy)),
        "xy_p95_m": float(np.percentile(xy, 95)),
        "heading_median_deg": float(np.median(deg)),
        "heading_p95_deg": float(np.percentile(deg, 95)),
        "heading_max_deg": float(deg.max()),
    }


def revisits(truth_kf: np.ndarray) -> set[int]:
    """Keyframes the reference says revisit an earlier place (module docstring)."""
    xy = truth_kf[:, :2]
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    out = set()
    for k in range(len(xy)):
        earlier = np.flatnonzero(travelled <= travelled[k] - REVISIT_MIN_TRAVEL_M)
        if len(earlier) == 0:
            continue
        d = np.hypot(*(xy[earlier] - xy[k]).T)
        turn = np.degrees(np.abs(np.angle(np.exp(1j * (truth_kf[earlier, 2] - truth_kf[k, 2])))))
        if np.any((d < REVISIT_DISTANCE_M) & (turn < REVISIT_TURN_DEG)):
            out.add(k)
    return out


def closure_error(truth_kf: np.ndarray, i: int, k: int, T_ik: np.ndarray) -> tuple[float, float]:
    err = between_batch(between_batch(truth_kf[i], truth_kf[k]), T_ik)
    return float(math.hypot(err[0], err[1])), math.degrees(abs(float(err[2])))


def run_log(name: str, out_dir: Path | None = None, say=print) -> dict[str, Any]:
    from sim.harness.baselines import gtsam_lago, gtsam_lm_from_odometry, odometry_baseline

    log = read_carmen_log(CARMEN / f"{name}-corrected.log.gz")
    config, profile = config_for_log(log)
    backend = GatedBackEnd("linear", OutlierOptions())
    frontend = FrontEnd(config, backend)
    wheel = log.wheel_at_scans()
    start = time.perf_counter()
    for s, t_s in enumerate(log.scan_times_s):
        frontend.process_scan(float(t_s), log.ranges_m[s], log.angles_rad, wheel[s])
    backend.finish()
    online = backend.estimate()
    loop_s = time.perf_counter() - start

    graph = frontend.pose_graph()
    n_odometry = len(frontend.odometry_constraints)
    mask = np.ones(graph.num_edges, dtype=bool)
    mask[n_odometry:] = [c.in_solver for c in backend.closures]
    solver_graph = graph.with_edges(mask)
    estimates = {"linslam": online}
    seconds = {"loop": loop_s}
    # the linslam stages as batch solves of the same graph: the seed's method alone, and the
    # Gauss-Newton polish (the online estimate is the default `linear` stage)
    for method, refine in (("linslam_seed", "none"), ("linslam_gn", "gauss-newton")):
        tic = time.perf_counter()
        try:
            estimates[method] = solve(solver_graph, refine=refine).poses
        except LinslamError as error:
            say(f"{name}: {method} failed: {error}")
        seconds[method] = time.perf_counter() - tic
    for method, run in (
        ("odometry", odometry_baseline),
        ("gtsam_lm", gtsam_lm_from_odometry),
        ("lago", gtsam_lago),
    ):
        tic = time.perf_counter()
        estimates[method] = run(solver_graph).poses
        seconds[method] = time.perf_counter() - tic

    truth_scans = log.truth_at_scans()
    scan_index = np.array([kf.scan_index for kf in frontend.keyframes])
    truth_kf = truth_scans[scan_index]
    places = revisits(truth_kf)
    closed, false_admitted, true_admitted = set(), 0, 0
    false_errors = []
    for sent, record in zip(frontend.closures, backend.closures, strict=True):
        if not record.in_solver:
            continue
        error_m, error_deg = closure_error(truth_kf, sent.i, sent.k, sent.T_ik.as_array())
        if error_m > FALSE_TRANSLATION_M or error_deg > FALSE_ROTATION_DEG:
            false_admitted += 1
            false_errors.append((sent.i, sent.k, round(error_m, 3), round(error_deg, 2)))
        else:
            true_admitted += 1
            closed.add(sent.k)
    accepted = sum(1 for v in frontend.candidates if v.accepted)
    result = {
        "log": name,
        "scans": log.scans,
        "keyframes": len(frontend.keyframes),
        "profile": profile.as_dict(),
        "odometry_steps": step_errors(truth_scans, np.array(frontend.scan_poses)),
        "wheel_steps": step_errors(truth_scans, wheel),
        "fallbacks": frontend.odometry_fallbacks,
        "ate_m": {m: absolute_trajectory_error(truth_kf, p) for m, p in estimates.items()},
        "rpe_m": {
            m: relative_pose_error(truth_kf, p).translation_m.rmse for m, p in estimates.items()
        },
        "loops": {
            "candidates": len(frontend.candidates),
            "accepted": accepted,
            "admitted": true_admitted + false_admitted,
            "false_admitted": false_admitted,
            "false_admitted_errors": false_errors,
            "noise_scale": frontend.odometry_noise_scale(),
            "revisits": len(places),
            "closed_revisits": len(places & closed),
            "recall": len(places & closed) / len(places) if places else None,
        },
        "scans_per_s_loop": log.scans / loop_s,
        "scans_per_s_total": log.scans / sum(seconds.values()),
        "seconds": seconds,
        "timing_s": {
            "odometry": frontend.timings.odometry_s,
            "loop_closure": frontend.timings.loop_closure_s,
            "backend": backend.timings.solver_s,
            "outliers": backend.timings.outliers_s,
        },
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_g2o(out_dir / f"{name}.g2o", solver_graph)
        times = frontend.keyframe_times_s
        write_tum(out_dir / f"{name}-ground_truth.tum", times, truth_kf)
        for method, poses in estimates.items():
            write_tum(out_dir / f"{name}-{method}.tum", times, poses)
        (out_dir / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    say(json.dumps(result, indent=1))
    return result


def markdown(results: list[dict[str, Any]]) -> str:
    lines = [
        "| log | scans | odometry step heading median / p95 [°] | wheel step heading median [°] "
        "| ATE odometry | ATE linslam seed | ATE linslam linear (online) | ATE linslam GN "
        "| ATE GTSAM LM | ATE LAGO | RPE linslam [m] | loops admitted / false | recall "
        "| scans/s (loop) |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for r in results:
        a, lo = r["ate_m"], r["loops"]
        lines.append(
            f"| {r['log']} | {r['scans']} | {r['odometry_steps']['heading_median_deg']:.3f} / "
            f"{r['odometry_steps']['heading_p95_deg']:.2f} | "
            f"{r['wheel_steps']['heading_median_deg']:.3f} | {a['odometry']:.3f} | "
            f"{a.get('linslam_seed', math.nan):.3f} | **{a['linslam']:.3f}** | "
            f"{a.get('linslam_gn', math.nan):.3f} | {a['gtsam_lm']:.3f} | {a['lago']:.3f} | "
            f"{r['rpe_m']['linslam']:.4f} | {lo['admitted']} / {lo['false_admitted']} | "
            f"{lo['closed_revisits']}/{lo['revisits']} | {r['scans_per_s_loop']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", nargs="+", default=list(LOGS))
    parser.add_argument("--markdown", action="store_true")
    parser.add_argument("--out", type=Path, help="write each log's graph, trajectories, metrics")
    args = parser.parse_args()
    results = [run_log(name, args.out) for name in args.logs]
    if args.markdown:
        print(markdown(results))


if __name__ == "__main__":
    main()
