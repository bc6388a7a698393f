"""The front-end's odometry alone on the recorded CARMEN logs: per-step errors and where
they come from, without loop closure or back-end (a minute where the full run takes ten).

    .venv/bin/python -m benchmarks.carmen_odometry [--logs intel aces freiburg-079]
        [--scans N] [--config FRONTEND.yaml] [--reference-floor] [--out DIR]

For each corrected log in `../shared/data/carmen`, `frontends.scan_registrar.odometry_over_log`
(KISS-ICP, the polish and the wheel gate, with the settings `linslam run --log` derives
from the log) is scored against the log's reference between consecutive scans:

- per-step heading and translation error, median / p95, and scans per second of the
  odometry alone;
- the heading error by quartile of the reference step's length and turn, of the scan's
  valid beams and of its geometric confidence (`frontends.odometry.scan_confidence`);
- the error's lag-1 autocorrelation and the robust σ of its sums over K steps: an error of
  each pose (jitter, of the reference or of scan-to-map registration) gives -0.5 and a σ that
  does not grow with K; an error of each step (drift) gives 0 and σ ∝ √K.

`--reference-floor` also registers every scan point-to-line, from its reference pose and to
convergence (50 iterations, 1 µm / 0.1 µrad), against (a) the previous scan at its reference
pose and (b) its 10 neighbours on each side at theirs: how far the reference's own steps are
from what the scans say, whatever the front-end (the floor of the per-step target), and the
heading σ the registrations' own information predicts from range noise (σ_r² H⁻¹).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from frontends.carmen import read_carmen_log
from frontends.config import read_frontend_overrides
from frontends.odometry import scan_to_points
from frontends.point_to_line import align_point_to_line, line_map
from frontends.scan_registrar import odometry_over_log
from frontends.sensor_profile import config_for_log
from linslam.se2 import SE2, between_batch

CARMEN = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "carmen"
LOGS = ("intel", "aces", "freiburg-079")
#: neighbours on each side in the reference-floor map (b): 20 scans of the same walls
FLOOR_NEIGHBOURS = 10


def _quartiles(x: NDArray[np.float64], error_deg: NDArray[np.float64]) -> list[dict[str, float]]:
    """Median heading error within each quartile of `x`."""
    edges = np.percentile(x, [0, 25, 50, 75, 100])
    out = []
    for lo, hi in itertools.pairwise(edges):
        inside = (x >= lo) & (x <= hi)
        out.append(
            {"from": float(lo), "to": float(hi), "heading_median_deg": _median(error_deg[inside])}
        )
    return out


def _median(x: NDArray[np.float64]) -> float:
    return float(np.median(x)) if len(x) else math.nan


def error_structure(heading_error_rad: NDArray[np.float64]) -> dict[str, Any]:
    """Lag-1 autocorrelation of the per-step heading errors and the robust σ (1.4826 MAD)
    of their sums over K consecutive steps."""
    e = np.asarray(heading_error_rad, dtype=np.float64)
    centred = e - e.mean()
    lag1 = float(np.corrcoef(centred[:-1], centred[1:])[0, 1]) if len(e) > 2 else math.nan
    sums = np.concatenate([[0.0], np.cumsum(e)])
    sigma = {}
    for k in (1, 2, 4, 16):
        if len(e) > k:
            s = sums[k:] - sums[:-k]
            sigma[str(k)] = math.degrees(1.4826 * float(np.median(np.abs(s - np.median(s)))))
    return {"lag1_autocorrelation": lag1, "sum_sigma_deg_by_k": sigma}


def odometry_errors(name: str, scans: int | None, overrides: dict[str, Any] | None):
    """The odometry over the log (or its first `scans` scans) and its errors."""
    log = read_carmen_log(CARMEN / f"{name}-corrected.log.gz")
    config, profile = config_for_log(log, overrides)
    start = time.perf_counter()
    track = odometry_over_log(log, config.odometry, scans=scans)
    seconds = time.perf_counter() - start
    reference = log.truth_at_scans()[: len(track.poses)]
    ref_steps = between_batch(reference[:-1], reference[1:])
    est_steps = between_batch(track.poses[:-1], track.poses[1:])
    e = between_batch(ref_steps, est_steps)
    deg = np.degrees(np.abs(e[:, 2]))
    xy = np.hypot(e[:, 0], e[:, 1])
    result = {
        "log": name,
        "scans": len(track.poses),
        "heading_median_deg": float(np.median(deg)),
        "heading_p95_deg": float(np.percentile(deg, 95)),
        "heading_max_deg": float(deg.max()),
        "xy_median_m": float(np.median(xy)),
        "xy_p95_m": float(np.percentile(xy, 95)),
        "fallbacks": int(track.fallbacks),
        "scans_per_s": len(track.poses) / seconds,
        "structure": error_structure(e[:, 2]),
        "by_step_m": _quartiles(np.hypot(ref_steps[:, 0], ref_steps[:, 1]), deg),
        "by_turn_deg": _quartiles(np.degrees(np.abs(ref_steps[:, 2])), deg),
        "by_valid_beams": _quartiles(track.valid_beams[1:].astype(np.float64), deg),
        "by_confidence": _quartiles(track.confidence[1:], deg),
        "profile": profile.as_dict(),
    }
    return result, log, reference, deg


def reference_floor(log, reference: NDArray[np.float64]) -> dict[str, Any]:
    """Per-step heading of converged registrations started at the reference, against the
    reference's steps (see the module docstring)."""
    n = len(reference)
    scan_xy = [
        scan_to_points(log.ranges_m[s], log.angles_rad, 0.0, math.inf)[:, :2] for s in range(n)
    ]
    placed = [SE2.from_array(reference[s]) @ scan_xy[s] for s in range(n)]
    converge = {"iterations": 50, "tolerance_m": 1e-6, "tolerance_rad": 1e-7}
    pair = np.full((n, 3), np.nan)  # (a): scan k against scan k-1, as a step error
    offset = np.full((n, 3), np.nan)  # (b): scan k's optimum against its neighbours
    sigma_pair, sigma_map = np.full(n, np.nan), np.full(n, np.nan)
    for k in range(n):
        T_ref = SE2.from_array(reference[k])
        if k > 0 and len(scan_xy[k]) >= 10 and len(placed[k - 1]) >= 3:
            a = align_point_to_line(scan_xy[k], line_map(placed[k - 1]), T_ref, **converge)
            if a.usable:
                pair[k] = between_batch(reference[k], a.T.as_array())
                sigma_pair[k] = math.sqrt(a.covariance()[2, 2])
        lo, hi = max(0, k - FLOOR_NEIGHBOURS), min(n, k + FLOOR_NEIGHBOURS + 1)
        others = [placed[j] for j in range(lo, hi) if j != k]
        if len(scan_xy[k]) >= 10 and others:
            b = align_point_to_line(scan_xy[k], line_map(np.concatenate(others)), T_ref, **converge)
            if b.usable:
                offset[k] = between_batch(reference[k], b.T.as_array())
                sigma_map[k] = math.sqrt(b.covariance()[2, 2])
    pair_deg = np.degrees(np.abs(pair[1:, 2]))
    pair_deg = pair_deg[np.isfinite(pair_deg)]
    # the reference's steps against the neighbours' optima: θ_k - θ_{k-1} of the offsets
    map_step_deg = np.degrees(np.abs(np.diff(offset[:, 2])))
    map_step_deg = map_step_deg[np.isfinite(map_step_deg)]
    return {
        "pair_step_heading_median_deg": float(np.median(pair_deg)),
        "pair_step_heading_p95_deg": float(np.percentile(pair_deg, 95)),
        "map_step_heading_median_deg": float(np.median(map_step_deg)),
        "map_step_heading_p95_deg": float(np.percentile(map_step_deg, 95)),
        "map_offset_heading_median_deg": math.degrees(float(np.nanmedian(np.abs(offset[:, 2])))),
        "predicted_sigma_pair_deg": math.degrees(float(np.nanmedian(sigma_pair))),
        "predicted_sigma_map_deg": math.degrees(float(np.nanmedian(sigma_map))),
        "pair_heading_deg": pair_deg,
    }


def plot(out: Path, name: str, odometry_deg, floor_deg) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(0.0, 2.0, 81)
    ax.hist(odometry_deg, bins=bins, histtype="step", label="odometry against the reference")
    if floor_deg is not None:
        ax.hist(floor_deg, bins=bins, histtype="step", label="converged pair from the reference")
    ax.set_xlabel("per-step heading error [°]")
    ax.set_ylabel("steps")
    ax.set_title(name)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"{name}-step-heading.png", dpi=120)
    plt.close(fig)


def markdown(results: list[dict[str, Any]]) -> str:
    lines = [
        "| log | scans | heading median / p95 [°] | xy median / p95 [cm] | lag-1 autocorr. "
        "| σ of K-step sums, K = 1 / 2 / 4 / 16 [°] | fallbacks | scans/s "
        "| floor: converged pair median / p95 [°] | floor: neighbours' map median / p95 [°] "
        "| σ_θ predicted by H, pair / map [°] |",
        "|---|---:|---|---|---:|---|---:|---:|---|---|---|",
    ]
    for r in results:
        s = r["structure"]["sum_sigma_deg_by_k"]
        f = r.get("reference_floor")
        floor = ("–", "–", "–")
        if f:
            floor = (
                f"{f['pair_step_heading_median_deg']:.3f} / {f['pair_step_heading_p95_deg']:.2f}",
                f"{f['map_step_heading_median_deg']:.3f} / {f['map_step_heading_p95_deg']:.2f}",
                f"{f['predicted_sigma_pair_deg']:.3f} / {f['predicted_sigma_map_deg']:.3f}",
            )
        lines.append(
            f"| {r['log']} | {r['scans']} | {r['heading_median_deg']:.3f} / "
            f"{r['heading_p95_deg']:.2f} | {100 * r['xy_median_m']:.1f} / "
            f"{100 * r['xy_p95_m']:.1f} | {r['structure']['lag1_autocorrelation']:.2f} | "
            + " / ".join(f"{s[k]:.2f}" for k in ("1", "2", "4", "16") if k in s)
            + f" | {r['fallbacks']} | {r['scans_per_s']:.0f} | {floor[0]} | {floor[1]} "
            f"| {floor[2]} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", nargs="+", default=list(LOGS))
    parser.add_argument("--scans", type=int, help="only the first N scans of each log")
    parser.add_argument("--config", type=Path, help="front-end YAML over the derived settings")
    parser.add_argument("--reference-floor", action="store_true")
    parser.add_argument("--out", type=Path, help="write each log's JSON and a histogram PNG")
    args = parser.parse_args()
    overrides = read_frontend_overrides(args.config) if args.config else None
    results = []
    for name in args.logs:
        result, log, reference, deg = odometry_errors(name, args.scans, overrides)
        floor_deg = None
        if args.reference_floor:
            floor = reference_floor(log, reference)
            floor_deg = floor.pop("pair_heading_deg")
            result["reference_floor"] = floor
        print(json.dumps(result, indent=1), flush=True)
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / f"{name}-odometry.json").write_text(json.dumps(result, indent=1) + "\n")
            plot(args.out, name, deg, floor_deg)
        results.append(result)
    print(markdown(results))


if __name__ == "__main__":
    main()
