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
"""

from __future__ import annotations

from typing import Any

from sim.harness.experiment import METHODS, ExperimentConfig

_NAMES = {
    "odometry": "odometry only",
    "linslam": "linslam",
    "gtsam_lm": "GTSAM LM (from odometry)",
    "isam2": "GTSAM iSAM2 (online)",
    "lago": "GTSAM LAGO",
}


def _num(value: Any, digits: int = 4) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def render_report(metrics: dict[str, Any], config: ExperimentConfig, figures: list[str]) -> str:
    """The markdown text of `report.md`."""
    m = metrics
    lines = [
        f"# linslam run: {m['world']} / {m['route']} / seed {m['seed']}",
        "",
        f"{_num(m['simulated_s'])} s simulated, {m['keyframes']} keyframes from {m['scans']} "
        f"scans, {m['coincident_sets']} coincident sets ({m['coincident_keyframes']} keyframes), "
        f"real-time factor **{_num(m['realtime_factor'], 3)}x** wall, "
        f"{_num(m['realtime_factor_cpu'], 3)}x CPU (simulator, front-end and back-end in the "
        "loop).",
        "",
        f"Settings: GPS {'on' if config.gps else 'off'} (used: {m['gps_fixes']['used']}), "
        f"outlier module {'on' if config.outliers else 'off'}, false loops "
        f"{config.false_loops:g}, refine `{config.refine}`.",
        "",
        "## Accuracy",
        "",
        "| method | ATE [m] | ATE ENU [m] | ATE georef. [m] | RPE trans RMSE [m] "
        "| RPE rot RMSE [deg] | χ² (g2o) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    enu = m.get("ate_enu_m", {})
    georef = m.get("ate_georeferenced_m", {})
    for method in METHODS:
        if method not in m["ate_m"]:
            continue
        rpe = m["rpe"][method]
        lines.append(
            f"| {_NAMES[method]} | {_num(m['ate_m'][method])} | {_num(enu.get(method))} | "
            f"{_num(georef.get(method))} | "
            f"{_num(rpe['translation_m']['rmse'])} | {_num(rpe['rotation_deg']['rmse'])} | "
            f"{_num(m['chi2'].get(method))} |"
        )
    if "gps_sigma_m" in m:
        lines += ["", f"GPS σ: {_num(m['gps_sigma_m'])} m per axis."]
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
        f"{loops['false_accepted']} | {loops['true_rejected']} |",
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
    lines += ["", "## Figures", ""]
    lines += [f"![{name}]({name})" for name in figures]
    lines += [
        "",
        "ATE: SE(2)-aligned translation RMSE at the keyframes (evo's APE); ENU: not aligned; "
        "RPE: Δ = 1 keyframe (evo's RPE). Baselines ran on the graph the solver used.",
        "",
    ]
    return "\n".join(lines)
