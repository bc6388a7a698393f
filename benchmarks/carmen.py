"""Recorded CARMEN logs through the whole pipeline in the loop, scored against their reference.

    .venv/bin/python -m benchmarks.carmen [--logs intel aces freiburg-079] [--markdown]
        [--place-recognition off|on|alone|appearance] [--config FRONTEND.yaml] [--out DIR]

For each corrected log in `../shared/data/carmen`: `linslam run --log` (the same code,
`sim.harness.recorded`): the front-end with the settings derived from the log, the §5
outlier gate and linslam's online back-end in the loop, then odometry, GTSAM LM, iSAM2 and
LAGO on the graph the solver used. Reported per log:

- per-step odometry error of the front-end (consecutive scans) against the reference, and of
  the wheel prior alone;
- ATE and RPE per method (keyframes, after the best rigid alignment);
- place recognition's own closures (`frontends.place_recognition`) and how often its best
  candidate for a reference revisit is that place, before verification;
- loop closures: candidates, accepted by the front-end, admitted by the outlier module, false
  ones admitted (off the reference by more than 0.5 m or 5°), and recall: the share of
  reference revisits (a keyframe within 1 m and 30° of an earlier one that is at least 5 m of
  travel behind) closed by an admitted true closure. These thresholds are fixed, independent
  of the search settings;
- scans per second of the in-loop pipeline (front-end, outlier module, online back-end), by
  wall and by process CPU time (the pipeline runs on one thread: on an idle machine the two
  agree; the 1-minute load average is reported beside them), and of the whole run with the
  baselines, measured in this process.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from frontends.config import read_frontend_overrides
from linslam.formats import write_g2o, write_tum
from linslam.se2 import between_batch
from sim.harness.evaluation import reference_revisits, step_errors
from sim.harness.metrics import absolute_trajectory_error, relative_pose_error
from sim.harness.recorded import RECORDED_LABELS, estimate_log
from sim.harness.run_data import ExperimentConfig

CARMEN = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "carmen"
LOGS = ("intel", "aces", "freiburg-079")


#: `--place-recognition`: the front-end settings of each mode
PLACE_MODES: dict[str, dict[str, Any]] = {
    "off": {"place_recognition": {"enabled": False}},
    "on": {"place_recognition": {"enabled": True}},
    "alone": {
        "place_recognition": {"enabled": True, "agree_with_estimate": True},
        "loop_closure": {"from_estimate": False},
    },
    "appearance": {
        "place_recognition": {"enabled": True, "agree_with_estimate": False},
        "loop_closure": {"from_estimate": False},
    },
}


def closure_error(truth_kf: np.ndarray, i: int, k: int, T_ik: np.ndarray) -> tuple[float, float]:
    err = between_batch(between_batch(truth_kf[i], truth_kf[k]), T_ik)
    return float(math.hypot(err[0], err[1])), math.degrees(abs(float(err[2])))


def place_retrieval(frontend, truth_kf: np.ndarray, places: set[int]) -> dict[str, Any] | None:
    """How often place recognition's best candidate for a reference revisit is the place
    (within the revisit's 1 m and 30° by the reference), before any verification; and how
    far its heading guesses are from the reference's relative heading there."""
    recognizer = frontend.place_recognizer
    if recognizer is None:
        return None
    gap = frontend.config.loop_closure.min_keyframe_gap
    top, heading_deg = 0, []
    for k in sorted(places):
        matches = recognizer.candidates(k, k - gap)
        if not matches:
            continue
        rel = between_batch(truth_kf[matches[0].i], truth_kf[k])
        turn = math.degrees(abs(math.remainder(float(rel[2]), 2 * math.pi)))
        if math.hypot(rel[0], rel[1]) < 1.0 and turn < 30.0:
            top += 1
            heading_deg.append(
                min(
                    math.degrees(abs(math.remainder(h - float(rel[2]), 2 * math.pi)))
                    for h in (matches[0].heading_rad, matches[0].other_heading_rad)
                )
            )
    return {
        "revisits": len(places),
        "best_is_the_place": top,
        "heading_error_median_deg": float(np.median(heading_deg)) if heading_deg else None,
        "heading_error_p95_deg": float(np.percentile(heading_deg, 95)) if heading_deg else None,
    }


def run_log(
    name: str, out_dir: Path | None = None, say=print, overrides: dict[str, Any] | None = None
) -> dict[str, Any]:
    """`linslam run --log` on one corrected log (`sim.harness.recorded.estimate_log`, the
    same code: the online estimate and each linslam stage solved on the final graph)."""
    from frontends.carmen import read_carmen_log

    path = CARMEN / f"{name}-corrected.log.gz"
    log = read_carmen_log(path)
    data = estimate_log(ExperimentConfig(log=str(path)), overrides=overrides, progress=False)
    frontend, backend = data.frontend, data.backend
    solver_graph = data.solver_graph
    # linslam online and, solved on the same final graph, each of its stages (the seed's
    # method alone, the batch linear stage, Gauss-Newton), then the baselines
    names = ("linslam", "linslam_seed", "linslam_linear", "linslam_gauss_newton", "odometry")
    names += ("gtsam_lm", "lago")
    estimates = {m: data.estimates[m] for m in names if m in data.estimates}
    seconds = {"loop": data.timings.loop_wall_s, "stages": data.timings.final_solve_s}
    seconds.update(data.timings.baselines_s)

    truth_kf = data.truth
    places = reference_revisits(truth_kf)
    closed, false_admitted, true_admitted = set(), 0, 0
    false_errors = []
    # place recognition's own: sent by the front-end / admitted, false ones, revisits closed
    place = {"candidates": 0, "accepted": 0, "accepted_false": 0, "admitted": 0}
    place.update(false_admitted=0, closed=set())
    place["candidates"] = sum(1 for v in frontend.candidates if v.source == "place")
    for sent, record in zip(frontend.closures, backend.closures, strict=True):
        error_m, error_deg = closure_error(truth_kf, sent.i, sent.k, sent.T_ik.as_array())
        wrong = (
            error_m > RECORDED_LABELS.max_translation_m
            or error_deg > RECORDED_LABELS.max_rotation_deg
        )
        recognised = (
            sent.candidate is not None and frontend.candidates[sent.candidate].source == "place"
        )
        if recognised:
            place["accepted"] += 1
            place["accepted_false"] += wrong
            if record.in_solver:
                place["admitted"] += 1
                place["false_admitted"] += wrong
                if not wrong:
                    place["closed"].add(sent.k)
        if not record.in_solver:
            continue
        if wrong:
            false_admitted += 1
            false_errors.append((sent.i, sent.k, round(error_m, 3), round(error_deg, 2)))
        else:
            true_admitted += 1
            closed.add(sent.k)
    place["closed_revisits"] = len(places & place.pop("closed"))
    place["retrieval"] = place_retrieval(frontend, truth_kf, places)
    accepted = sum(1 for v in frontend.candidates if v.accepted)
    result = {
        "log": name,
        "scans": log.scans,
        "keyframes": len(frontend.keyframes),
        "profile": data.extra["log"]["sensor"],
        "odometry_steps": data.extra["odometry_steps"],
        "wheel_steps": step_errors(log.truth_at_scans(), log.wheel_at_scans()),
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
            "noise_scale": dict(
                zip(("translation", "heading"), frontend.odometry_noise_scale(), strict=True)
            ),
            "revisits": len(places),
            "closed_revisits": len(places & closed),
            "recall": len(places & closed) / len(places) if places else None,
            "place_recognition": place,
        },
        "scans_per_s_loop": log.scans / data.timings.loop_wall_s,
        "scans_per_s_loop_cpu": log.scans / data.timings.loop_cpu_s,
        "scans_per_s_total": log.scans / sum(seconds.values()),
        # other processes share the machine: its 1-minute load when this log finished
        "load_average": os.getloadavg()[0],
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
        "| ATE odometry | ATE linslam seed | ATE linslam linear (online) "
        "| ATE linslam linear (batch) | ATE linslam GN "
        "| ATE GTSAM LM | ATE LAGO | RPE linslam [m] | loops admitted / false | recall "
        "| scans/s in the loop, wall / CPU (load) "
        "| place recognition: admitted / false, revisits closed |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|",
    ]
    for r in results:
        a, lo = r["ate_m"], r["loops"]
        pr = lo["place_recognition"]
        lines.append(
            f"| {r['log']} | {r['scans']} | {r['odometry_steps']['heading_median_deg']:.3f} / "
            f"{r['odometry_steps']['heading_p95_deg']:.2f} | "
            f"{r['wheel_steps']['heading_median_deg']:.3f} | {a['odometry']:.3f} | "
            f"{a.get('linslam_seed', math.nan):.3f} | **{a['linslam']:.3f}** | "
            f"{a.get('linslam_linear', math.nan):.3f} | "
            f"{a.get('linslam_gauss_newton', math.nan):.3f} | {a['gtsam_lm']:.3f} | "
            f"{a['lago']:.3f} | "
            f"{r['rpe_m']['linslam']:.4f} | {lo['admitted']} / {lo['false_admitted']} | "
            f"{lo['closed_revisits']}/{lo['revisits']} | {r['scans_per_s_loop']:.0f} / "
            f"{r['scans_per_s_loop_cpu']:.0f} ({r['load_average']:.1f}) | "
            f"{pr['admitted']} / {pr['false_admitted']}, {pr['closed_revisits']} |"
        )
    return "\n".join(lines)


def place_markdown(results: list[dict[str, Any]]) -> str:
    """Place recognition's own figures per log (`--config` says which mode ran)."""
    lines = [
        "| log | best candidate is the place (of reference revisits) | its heading error "
        "median / p95 [°] | candidates verified | accepted / false | admitted / false "
        "| revisits closed by it |",
        "|---|---:|---|---:|---|---|---:|",
    ]
    for r in results:
        pr = r["loops"]["place_recognition"]
        q = pr["retrieval"] or {}
        median, p95 = q.get("heading_error_median_deg"), q.get("heading_error_p95_deg")
        heading = "–" if median is None else f"{median:.1f} / {p95:.1f}"
        lines.append(
            f"| {r['log']} | {q.get('best_is_the_place', 0)}/{r['loops']['revisits']} | "
            f"{heading} | {pr['candidates']} | {pr['accepted']} / {pr['accepted_false']} | "
            f"{pr['admitted']} / {pr['false_admitted']} | {pr['closed_revisits']} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", nargs="+", default=list(LOGS))
    parser.add_argument("--markdown", action="store_true")
    parser.add_argument("--out", type=Path, help="write each log's graph, trajectories, metrics")
    parser.add_argument(
        "--config", type=Path, help="front-end YAML over the derived settings (as `linslam run`)"
    )
    parser.add_argument(
        "--place-recognition",
        choices=sorted(PLACE_MODES),
        help="over the settings: place recognition off, on (the default), alone (the "
        "estimate's candidates off; matches must agree with the estimate) or appearance "
        "(alone, and no agreement with the estimate asked)",
    )
    args = parser.parse_args()
    overrides = read_frontend_overrides(args.config) if args.config else {}
    if args.place_recognition:
        for section, values in PLACE_MODES[args.place_recognition].items():
            overrides[section] = {**overrides.get(section, {}), **values}
    results = [run_log(name, args.out, overrides=overrides or None) for name in args.logs]
    if args.markdown:
        print(markdown(results))
        print()
        print(place_markdown(results))


if __name__ == "__main__":
    main()
