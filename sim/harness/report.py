"""`report.md`: a run's metrics as a page a person reads (tables and the figures).

Definitions used in the tables (also in `sim.harness.metrics`):

- ATE: translation RMSE of the keyframes after SE(2) alignment to ground truth (evo's APE,
  translation part, `align=True, correct_scale=False`).
- ATE (ENU): the same without alignment, each method's output as it is: only linslam with GPS
  outputs ENU; the others (and linslam without GPS) are in their first keyframe's frame, so
  this figure says how far from georeferenced they are. Shown when the world has GPS.
- ATE (georeferenced): without alignment to ground truth, after a rigid fit of the keyframes
  to their GPS fixes (what a user without GPS in the back-end would do afterwards).
- RPE: evo's RPE, translation part and rotation angle, Δ = 1 keyframe, consecutive pairs.
- χ²: g2o's cost of each method's poses on the graph the solver used (DESIGN.md).
- linslam is the online estimate with the configured refine; linslam seed / linear /
  Gauss-Newton are those stages solved in batch on the final graph with the same coincident
  sets (and fixes); "GTSAM … + GPS" adds a translation prior per GPS fix (same σ).
- NEES/3: mean normalised squared error of the odometry and loop-closure constraints at the
  true poses, over 3 (1 when the front-end's covariances are honest).
"""

from __future__ import annotations

from typing import Any

from sim.harness.run_data import METHODS, ExperimentConfig

_NAMES = {
    "odometry": "odometry only",
    "linslam": "linslam (online)",
    "linslam_seed": "linslam seed (§2-§6)",
    "linslam_linear": "linslam linear",
    "linslam_gauss_newton": "linslam Gauss-Newton",
    "gtsam_lm": "GTSAM LM (from odometry)",
    "isam2": "GTSAM iSAM2 (online)",
    "lago": "GTSAM LAGO",
    "gtsam_lm_gps": "GTSAM LM + GPS",
    "isam2_gps": "GTSAM iSAM2 + GPS (online)",
    "linslam_auxiliary": "linslam linear, auxiliary poses",
    "gtsam_lm_auxiliary": "GTSAM LM, auxiliary poses",
    "gtsam_lm_gps_auxiliary": "GTSAM LM + GPS, auxiliary poses",
}


def _num(value: Any, digits: int = 4) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def _gps_setting(metrics: dict[str, Any], config: ExperimentConfig) -> str:
    """What GPS did in this run, in words that are true for every case."""
    fixes = metrics["gps_fixes"]
    if "log" in metrics:
        return "GPS: none (a recorded log's GPS is not read)"
    if not fixes["world_has_gps"]:
        return "GPS: none (the world has no receiver, so `--gps` changes nothing)"
    if not config.gps:
        return (
            "GPS off (the world's fixes serve only the ENU and georeferenced figures, "
            "not the back-end)"
        )
    if fixes["used"]:
        return (
            f"GPS on ({fixes['given_to_backend']} fixes given to the back-end, "
            f"{fixes['keyframes_with_fix']} keyframes with a fix)"
        )
    return (
        f"GPS on, but not used: {fixes['keyframes_with_fix']} keyframes with a fix "
        "(the back-end needs at least 2)"
    )


#: What every column of the accuracy table means (shown under it).
COLUMN_DEFINITIONS = {
    "ATE [m]": "translation RMSE of the keyframes after the best SE(2) alignment to ground "
    "truth (evo's APE, no scale)",
    "ATE ENU [m]": "the same without any alignment: each method's output as it is (only "
    "linslam with GPS outputs the world's ENU frame; the others start at their first "
    "keyframe)",
    "ATE georef. [m]": "without alignment to ground truth, after a rigid fit of the "
    "keyframes to their GPS fixes (what a user would do afterwards to georeference a map)",
    "RPE trans RMSE [m]": "RMSE of the relative translation error between consecutive "
    "keyframes (evo's RPE, Δ = 1 keyframe)",
    "RPE rot RMSE [deg]": "the same for the relative rotation angle",
    "χ² (g2o)": "g2o's cost of the method's poses on the graph the solver used (DESIGN.md)",
}


def render_report(metrics: dict[str, Any], config: ExperimentConfig, figures: list[str]) -> str:
    """The markdown text of `report.md`."""
    m = metrics
    recorded = "log" in m
    enu = m.get("ate_enu_m")
    georef = m.get("ate_georeferenced_m")
    columns = ["ATE [m]"]
    columns += ["ATE ENU [m]"] if enu is not None else []
    columns += ["ATE georef. [m]"] if georef is not None else []
    columns += ["RPE trans RMSE [m]", "RPE rot RMSE [deg]", "χ² (g2o)"]
    lines = [
        f"# linslam run: {m['world']} / {m['route']} / seed {m['seed']}",
        "",
        *([f"Recorded log: `{m['log']}`.", ""] if recorded else []),
    ]
    collision = m.get("collision")
    if collision:
        x, y, theta = collision["pose"]
        lines += [
            f"**The route stopped early (collision):** at t = {_num(collision['t_s'])} s the "
            f"robot halted at ({x:.2f} m, {y:.2f} m, {theta:.2f} rad) just before hitting "
            f"`{collision['obstacle']}`; everything below covers the route up to there.",
            "",
        ]
    worse = m.get("worse_than_odometry") or []
    if worse:
        ate, odometry = m["ate_m"], m["ate_m"]["odometry"]
        names = "; ".join(
            f"{_NAMES.get(w, w)} {_num(ate[w], 3)} m ({_num(ate[w] / odometry, 3)}x)" for w in worse
        )
        lines += [
            f"**Worse than odometry** (ATE {_num(odometry, 3)} m): {names}: the back-end made "
            "the map worse than dead reckoning."
        ]
        reference = ate.get("gtsam_lm_gps")
        if reference is not None and reference > odometry:
            lines[-1] += (
                f" GTSAM LM with the same GPS factors is too ({_num(reference, 3)} m): with "
                "GPS the maximum-likelihood answer for these covariances is worse than "
                "odometry, see the front-end's NEES below."
            )
        lines += [""]
    lines += [
        f"{_num(m['simulated_s'])} s {'recorded' if recorded else 'simulated'}, "
        f"{m['keyframes']} keyframes from {m['scans']} scans "
        f"(**{_num(m.get('scans_per_s'), 3)} scans/s** in the loop), {m['coincident_sets']} "
        f"coincident sets ({m['coincident_keyframes']} keyframes), "
        f"real-time factor **{_num(m['realtime_factor'], 3)}x** wall, "
        f"{_num(m['realtime_factor_cpu'], 3)}x CPU "
        f"({'reading the log' if recorded else 'simulator'}, front-end and back-end in the "
        "loop"
        + (
            "; the simulator and the odometry in a worker process, CPU of both"
            if m.get("overlapped")
            else ""
        )
        + ").",
        "",
        f"Settings: {_gps_setting(m, config)}; outlier module "
        f"{'on' if config.outliers else 'off'}; false loops {config.false_loops:g} of the "
        f"verified closures; refine `{config.refine}`.",
        "",
        "## Accuracy",
        "",
    ]
    lines += [f"- the log's reader: {warning}" for warning in m.get("log_warnings", [])]
    reference = m.get("reference", True)  # a metrics.json before logs were runs: simulated
    if not reference:
        lines += [
            "No reference trajectory in this log, so no error figures; χ² of each method on "
            "the graph the solver used:",
            "",
            "| method | χ² (g2o) |",
            "|---|---:|",
        ]
        lines += [f"| {_NAMES[k]} | {_num(v)} |" for k, v in m["chi2"].items() if k in _NAMES]
    else:
        lines += ["| method | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    for method in METHODS:
        if method not in m.get("ate_m", {}):
            continue
        rpe = m["rpe"][method]
        name = _NAMES[method] + (" (worse than odometry)" if method in worse else "")
        cells = [_num(m["ate_m"][method])]
        cells += [_num(enu.get(method))] if enu is not None else []
        cells += [_num(georef.get(method))] if georef is not None else []
        cells += [
            _num(rpe["translation_m"]["rmse"]),
            _num(rpe["rotation_deg"]["rmse"]),
            _num(m["chi2"].get(method)),
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [""]
    if reference:
        lines += [f"- {column}: {COLUMN_DEFINITIONS[column]}." for column in columns]
    if "gps_sigma_m" in m:
        lines += [f"- GPS σ: {_num(m['gps_sigma_m'])} m per horizontal axis."]
    lines += ["- Baselines ran on the graph the solver used."]
    if "gps_sigma_m" in m:
        lines += _gps_lines(m)
    lines += _nees_lines(m)
    lines += _latency_lines(m)
    loops = m["loops"]
    lines += [
        "",
        "## Loop closures",
        "",
        "| candidates | accepted by the front-end | sent | flagged by outlier module | "
        "injected false | false in the solver | true flagged |",
        "|---:|---:|---:|---:|---:|---:|---:|",
        f"| {loops['candidates']} | {loops['accepted']} | {loops['sent']} | "
        f"{loops['rejected_by_outliers']} | {loops['false_injected']} | "
        f"{_num(loops['false_accepted'])} | {_num(loops['true_rejected'])} |",
        "",
        "- candidates: keyframe pairs the front-end verified by registration; accepted: "
        "passed its tests; sent: accepted plus injected false ones, given to the back-end.",
        "- flagged: kept out of the solver by the outlier module (§5); false in the solver: "
        "closures in the solver whose transform is off the ground truth's (or injected); "
        "true flagged: true closures kept out.",
        "- `loops.csv` lists every candidate with its scores and verdicts, and every "
        "injected closure.",
    ]
    if "recall" in loops:
        limits = loops["false_thresholds"]
        lines += [
            f"- false: off the reference by more than {_num(limits['translation_m'])} m or "
            f"{_num(limits['rotation_deg'])}°. Recall: **{loops['closed_revisits']} of "
            f"{loops['revisits']}** reference revisits (a keyframe within 1 m and 30° of one "
            "at least 5 m of travel back) closed by a true closure in the solver.",
        ]
    steps = m.get("odometry_steps")
    if steps:
        lines += [
            "- odometry per scan against the reference: translation median "
            f"{_num(steps['xy_median_m'])} m, heading median "
            f"{_num(steps['heading_median_deg'])}° (95th percentile "
            f"{_num(steps['heading_p95_deg'])}°).",
        ]
    lines += [
        "",
        "## Time per module [s]",
        "",
        "| module | seconds |",
        "|---|---:|",
    ]
    for key, value in m["timing_s"].items():
        if key == "outputs":
            continue  # still being written while this page is
        if isinstance(value, dict):
            for name, seconds in value.items():
                lines.append(f"| {key}: {name} | {_num(seconds, 3)} |")
        else:
            lines.append(f"| {key} | {_num(value, 3)} |")
    lines += [
        "",
        "in_loop_total: wall time of the loop (simulator, front-end, back-end); in_loop_cpu: "
        "its process CPU time; the modules above it are parts of it.",
        "",
        "## Figures",
        "",
    ]
    lines += [f"![{name}]({name})" for name in figures]
    lines += [""]
    return "\n".join(lines)


def _gps_lines(m: dict[str, Any]) -> list[str]:
    """linslam against GTSAM with the same GPS factors, aligned and in ENU."""
    ate, enu = m.get("ate_m", {}), m.get("ate_enu_m", {})
    reference = ate.get("gtsam_lm_gps")
    if reference is None or not enu.get("gtsam_lm_gps"):
        return []
    lines = ["", "Against GTSAM LM with the same GPS factors (ratios; 1 = as good):", ""]
    lines += ["| method | ATE / LM+GPS | ATE ENU / LM+GPS |", "|---|---:|---:|"]
    for method in METHODS:
        if method.startswith("linslam") and method in ate and enu.get(method) is not None:
            lines.append(
                f"| {_NAMES[method]} | {_num(ate[method] / reference, 3)} | "
                f"{_num(enu[method] / enu['gtsam_lm_gps'], 3)} |"
            )
    gps = m["gps_fixes"]
    if "triangles" in gps:
        lines += [
            "",
            f"GPS in the solver: {gps['in_solver']}; {gps['triangles']} §4.2 triangles in "
            f"the seed, {gps['rejected_by_gate']} fixes gated out online.",
        ]
    return lines


def _nees_lines(m: dict[str, Any]) -> list[str]:
    nees = m.get("nees")
    if not nees:
        return []
    count = nees["constraints"]
    return [
        "",
        f"Front-end covariances against ground truth, mean NEES/3 (1 = honest): odometry "
        f"{_num(nees['odometry'], 3)} ({count['odometry']} constraints), loop closures "
        f"{_num(nees['loops'], 3)} ({count['loops']} true closures in the solver).",
    ]


def _latency_lines(m: dict[str, Any]) -> list[str]:
    latency = m.get("backend_latency_ms")
    if not latency:
        return []
    lines = [
        "",
        "## Back-end latency per keyframe [ms]",
        "",
        "linslam in the loop (its arrival, the estimate the front-end reads, the closures found "
        "with it); iSAM2 streamed on the final graph (one update per keyframe, newest pose read "
        "back). Same run, same machine.",
        "",
        "| method | median | p99 | max | total [s] |",
        "|---|---:|---:|---:|---:|",
    ]
    for method, row in latency.items():
        if method.startswith("linslam_over_"):
            continue
        lines.append(
            f"| {_NAMES.get(method, method)} | {_num(row['median'], 3)} | {_num(row['p99'], 3)} "
            f"| {_num(row['max'], 3)} | {_num(row['total_s'], 3)} |"
        )
    for key, ratios in latency.items():
        if key.startswith("linslam_over_"):
            other = _NAMES[key.removeprefix("linslam_over_")]
            text = ", ".join(f"{name} {_num(value, 3)}" for name, value in ratios.items())
            lines.append(f"\nlinslam / {other}: {text}.")
    return lines
