"""The PNG figures of a run (matplotlib figures drawn by Agg: headless, no pyplot).

    map.png           lidar points of every keyframe placed by linslam's poses, its trajectory
    trajectories.png  ground truth, odometry, linslam and each baseline; GPS fixes
    loops.png         loop-closure edges: admitted, flagged by the outlier module, injected
                      false ones (distinct styles); coincident sets (§2.3)
    errors.png        translation error over time, per method (linslam online and each of its
                      stages on the final graph, the baselines; with GPS, GTSAM + GPS)

Estimates without GPS live in their first keyframe's frame; for the figures they are moved
onto the ground truth by the same SE(2) alignment as the ATE. With GPS, linslam is drawn as
it is, in ENU (the world frame).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from linslam.se2 import compose_batch
from sim.harness.metrics import align_to_reference, translation_errors

if TYPE_CHECKING:
    from sim.harness.run_data import RunData

#: Colour and line style of each method, everywhere.
STYLE = {
    "ground_truth": {"color": "black", "linestyle": "-", "linewidth": 2.2, "label": "ground truth"},
    "odometry": {"color": "tab:gray", "linestyle": "--", "linewidth": 1.2, "label": "odometry"},
    "linslam": {"color": "tab:blue", "linestyle": "-", "linewidth": 1.6, "label": "linslam"},
    "gtsam_lm": {"color": "tab:orange", "linestyle": "-.", "linewidth": 1.2, "label": "GTSAM LM"},
    "isam2": {"color": "tab:green", "linestyle": ":", "linewidth": 1.4, "label": "iSAM2"},
    "lago": {
        "color": "tab:purple",
        "linestyle": (0, (5, 1, 1, 1)),
        "linewidth": 1.2,
        "label": "LAGO",
    },
    "linslam_seed": {
        "color": "tab:cyan",
        "linestyle": "--",
        "linewidth": 1.0,
        "label": "linslam seed",
    },
    "linslam_linear": {
        "color": "navy",
        "linestyle": ":",
        "linewidth": 1.2,
        "label": "linslam linear",
    },
    "linslam_gauss_newton": {
        "color": "tab:brown",
        "linestyle": "-.",
        "linewidth": 1.0,
        "label": "linslam Gauss-Newton",
    },
    "gtsam_lm_gps": {"color": "tab:red", "linestyle": "-.", "linewidth": 1.2, "label": "LM + GPS"},
    "isam2_gps": {"color": "olive", "linestyle": ":", "linewidth": 1.4, "label": "iSAM2 + GPS"},
    "linslam_auxiliary": {
        "color": "teal",
        "linestyle": "--",
        "linewidth": 1.0,
        "label": "linslam linear, auxiliary poses",
    },
    "gtsam_lm_auxiliary": {
        "color": "grey",
        "linestyle": ":",
        "linewidth": 1.0,
        "label": "LM, aux.",
    },
    "gtsam_lm_gps_auxiliary": {
        "color": "salmon",
        "linestyle": ":",
        "linewidth": 1.0,
        "label": "LM + GPS, aux.",
    },
}
#: Methods whose unaligned (ENU) error errors.png also draws, when they are in ENU.
ENU_ERROR_METHODS = ("linslam", "gtsam_lm_gps")


def _subplots(figsize: tuple[float, float]):
    """A figure and its axes, drawn headless by Agg when saved. No pyplot: its global
    state (the backend, the list of open figures) stays as the caller had it."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=110)
    return fig, fig.subplots()


def world_frame_poses(data: RunData) -> dict[str, NDArray[np.float64]]:
    """Each method's poses in the world frame: as output when in ENU, else aligned (ATE);
    without a reference, as output (every method starts from the first keyframe's frame)."""
    out = {}
    for method, poses in data.estimates.items():
        if method in data.enu_frame or data.truth is None:
            out[method] = poses
        else:
            out[method] = align_to_reference(data.truth, poses)
    return out


def _map_points(data: RunData, poses: NDArray[np.float64], max_points: int = 60_000) -> NDArray:
    parts = []
    for keyframe, pose in zip(data.frontend.keyframes, poses, strict=True):
        xy = keyframe.points_map[:, :2]
        c, s = np.cos(pose[2]), np.sin(pose[2])
        parts.append(xy @ np.array([[c, s], [-s, c]]) + pose[:2])
    points = np.concatenate(parts) if parts else np.zeros((0, 2))
    if len(points) > max_points:  # evenly thinned: the figure, not the data, is the limit
        points = points[np.linspace(0, len(points) - 1, max_points).astype(int)]
    return points


def _finish(ax, title: str) -> None:
    ax.set_title(title)
    ax.set_xlabel("east x [m]")
    ax.set_ylabel("north y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def _map_figure(data: RunData, world: dict[str, NDArray]) -> object:
    fig, ax = _subplots((9, 7))
    points = _map_points(data, world["linslam"])
    ax.scatter(points[:, 0], points[:, 1], s=0.4, c="0.25", linewidths=0, label="lidar points")
    ax.plot(*world["linslam"][:, :2].T, **STYLE["linslam"])
    ax.legend(loc="best", fontsize=8, markerscale=8)
    _finish(ax, f"map from linslam's poses: {data.source}/{data.route}")
    return fig


def _trajectory_figure(data: RunData, world: dict[str, NDArray]) -> object:
    fig, ax = _subplots((9, 7))
    if data.truth is not None:
        ax.plot(*data.truth[:, :2].T, **STYLE["ground_truth"])
    for method, poses in world.items():
        ax.plot(*poses[:, :2].T, **STYLE.get(method, {"label": method}))
    if data.gps is not None and len(data.gps):
        ax.scatter(
            *data.gps.enu_m.T,
            s=10,
            marker="x",
            c="tab:red",
            alpha=0.7,
            label=f"GPS fixes ({'used' if data.gps_used else 'not used'})",
        )
    ax.legend(loc="best", fontsize=8)
    aligned = ", ".join(m for m in world if m not in data.enu_frame)
    if data.truth is None:
        title = "trajectories as output (no reference)"
    else:
        title = f"trajectories; SE(2)-aligned to ground truth: {aligned}"
    if data.enu_frame:
        title += f"\nin ENU as output (GPS): {', '.join(sorted(data.enu_frame))}"
    _finish(ax, title)
    return fig


def _loop_figure(data: RunData, world: dict[str, NDArray]) -> object:
    from matplotlib.collections import LineCollection

    fig, ax = _subplots((9, 7))
    xy = world["linslam"][:, :2]
    ax.plot(*xy.T, color="0.6", linewidth=1.0, label="linslam trajectory")
    # A closure is drawn from keyframe i to where it says k is (i's pose composed with T_ik):
    # a true closure lands on k (a short stub), a false one visibly elsewhere.
    groups: dict[str, list] = {
        "admitted": [],
        "flagged": [],
        "injected_admitted": [],
        "injected_flagged": [],
    }
    poses = world["linslam"]
    for sent, record in zip(data.frontend.closures, data.backend.closures, strict=True):
        claimed = compose_batch(poses[sent.i], sent.T_ik.as_array())
        segment = [xy[sent.i], claimed[:2]]
        key = "admitted" if record.in_solver else "flagged"
        if sent.injected is not None:
            key = "injected_" + key
        groups[key].append(segment)
    styles = {
        "admitted": ("tab:green", "-", 1.0, "o", "closure in the solver"),
        "flagged": ("tab:red", "--", 1.4, "s", "closure flagged by the outlier module"),
        "injected_admitted": ("magenta", "-", 2.0, "^", "INJECTED false closure, in the solver"),
        "injected_flagged": ("darkorange", ":", 1.8, "v", "injected false closure, flagged"),
    }
    for key, segments in groups.items():
        if not segments:
            continue
        color, style, width, marker, label = styles[key]
        segments = np.asarray(segments)
        ax.add_collection(
            LineCollection(segments, colors=color, linestyles=style, linewidths=width, alpha=0.8)
        )
        ax.scatter(
            *segments[:, 1].T,
            s=14,
            marker=marker,
            c=color,
            alpha=0.8,
            label=f"{label} ({len(segments)}): i -> claimed k",
        )
    sets = data.coincident_sets
    if sets:
        centres = np.array([xy[s].mean(axis=0) for s in sets])
        sizes = np.array([len(s) for s in sets])
        ax.scatter(
            *centres.T,
            s=20 + 6 * sizes,
            facecolors="none",
            edgecolors="tab:blue",
            linewidths=1.5,
            label=f"coincident sets ({len(sets)}; size ~ members)",
        )
    ax.legend(loc="best", fontsize=8)
    _finish(ax, "loop closures and coincident sets (on linslam's poses)")
    return fig


def _error_figure(data: RunData) -> object:
    fig, ax = _subplots((9, 4.5))
    t = data.keyframe_times_s
    for method in data.estimates:
        style = dict(STYLE.get(method, {"label": method}))
        errors = translation_errors(data.truth, data.estimates[method])
        style["label"] = f"{style['label']} (aligned)"
        ax.plot(t, errors, **style)
        if method in data.enu_frame and method in ENU_ERROR_METHODS:
            enu = translation_errors(data.truth, data.estimates[method], align=False)
            ax.plot(
                t,
                enu,
                color=style["color"],
                linewidth=0.8,
                alpha=0.6,
                label=f"{STYLE[method]['label']} (ENU, not aligned)",
            )
    ax.set_xlabel("simulated time [s]" if data.world is not None else "log time [s]")
    ax.set_ylabel("translation error [m]")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("translation error of each keyframe")
    return fig


def write_plots(folder: Path, data: RunData) -> list[str]:
    """Write the figures into `folder`; returns their file names (no errors.png without a
    reference)."""
    world = world_frame_poses(data)
    figures = {
        "map.png": _map_figure(data, world),
        "trajectories.png": _trajectory_figure(data, world),
        "loops.png": _loop_figure(data, world),
    }
    if data.truth is not None:
        figures["errors.png"] = _error_figure(data)
    for name, fig in figures.items():
        fig.tight_layout()
        fig.savefig(folder / name)
    return list(figures)
