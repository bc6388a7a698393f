"""A run's numbers: ATE/RPE per method, loop-closure counts, χ², timings (`metrics.json`).

Error metrics need a reference (a simulation's ground truth, a corrected log's poses); a run
without one gets everything else.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from frontends.offline import LabelThresholds
from frontends.uncertainty import auxiliary_odometry
from linslam.auxiliary import AuxiliaryGraph
from linslam.cost import chi2, edge_chi2
from linslam.gps import GpsMeasurements, align_to_fixes
from linslam.outliers.options import Verdict
from linslam.se2 import SE2, align_batch, between_batch, compose_batch, inverse_batch, wrap_angle
from sim.harness.metrics import absolute_trajectory_error, relative_pose_error
from sim.harness.run_data import METHODS, RunData

#: A keyframe revisits a place when the reference puts it within 1 m and 30° of an earlier
#: keyframe at least 5 m of travel behind: the recall's denominator, fixed by the issue and
#: independent of the search settings (so that recall compares settings fairly).
REVISIT_DISTANCE_M = 1.0
REVISIT_TURN_DEG = 30.0
REVISIT_MIN_TRAVEL_M = 5.0


def reference_revisits(truth_kf: NDArray[np.float64]) -> set[int]:
    """The keyframes the reference says revisit an earlier place (see the constants)."""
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


def step_errors(reference: NDArray[np.float64], estimate: NDArray[np.float64]) -> dict[str, float]:
    """Median and 95th percentile of the per-step translation and heading errors of
    consecutive poses (e.g. the odometry at every scan) against the reference's steps."""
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


def closure_labels(data: RunData, thresholds: LabelThresholds | None = None) -> list[bool] | None:
    """Whether each closure sent is true: its transform is within the thresholds (default:
    the run's) of the reference's (injected ones are false by construction); None without
    a reference."""
    if data.truth is None:
        return None
    thresholds = thresholds or data.label_thresholds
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
    metrics: dict[str, Any] = {
        "world": data.source,
        "route": data.route,
        "seed": data.config.seed,
        "simulated_s": data.duration_s,
        "reference": truth is not None,
    }
    if data.world is None:
        metrics["log"] = data.config.log
    if truth is not None:
        ate = {m: absolute_trajectory_error(truth, p) for m, p in data.estimates.items()}
        metrics["ate_m"] = {m: ate[m] for m in METHODS if m in ate}
    if truth is not None and data.gps is not None and len(data.gps) >= 2 and data.world:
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
    if truth is not None:
        rpe = {m: relative_pose_error(truth, p).as_dict() for m, p in data.estimates.items()}
        metrics["rpe"] = {m: rpe[m] for m in METHODS if m in rpe}

    closures = data.frontend.closures
    records = data.backend.closures
    labels = closure_labels(data)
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
        "false_accepted": None
        if labels is None
        else sum(1 for ok, e in zip(labels, entered, strict=True) if e and not ok),
        "true_rejected": None
        if labels is None
        else sum(1 for ok, e in zip(labels, entered, strict=True) if ok and not e),
        "injected_rejected": sum(
            1 for inj, e in zip(injected, entered, strict=True) if inj and not e
        ),
        "verdicts": {v.name.lower(): sum(1 for r in records if r.verdict == v) for v in Verdict},
        "outlier_module": data.config.outliers,
        "backend_rebuilds": data.backend.rebuilds,
    }
    if truth is not None and labels is not None:
        places = reference_revisits(truth)
        closed = {c.k for c, ok, e in zip(closures, labels, entered, strict=True) if ok and e}
        metrics["loops"]["false_thresholds"] = {
            "translation_m": data.label_thresholds.max_translation_m,
            "rotation_deg": data.label_thresholds.max_rotation_deg,
        }
        metrics["loops"]["revisits"] = len(places)
        metrics["loops"]["closed_revisits"] = len(places & closed)
        metrics["loops"]["recall"] = len(places & closed) / len(places) if places else None
    gps_world = data.gps_world
    metrics["gps_fixes"] = {
        "world_has_gps": gps_world,
        "used": data.gps_used,
        "given_to_backend": len(data.backend.gps),
        "keyframes_with_fix": 0 if data.gps is None else len(data.gps),
        "in_solver": GPS_IN_SOLVER[data.config.refine] if data.gps_used else "none",
    }
    if "gps_stages" in data.extra:
        stages = data.extra["gps_stages"]
        metrics["gps_fixes"].update(
            triangles=stages["triangles"],
            rejected_by_gate=stages["online_rejected"],
            rejected_by_gate_per_stage=stages["rejected"],
            in_gps_baselines="the fixes the linear stage's gate admitted on the final graph",
        )
    if truth is not None:
        metrics["nees"] = constraint_nees(data)
    if "update_ms" in data.extra:
        metrics["backend_latency_ms"] = latency_summary(data.extra["update_ms"])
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
    metrics["timing_s"]["in_loop_cpu"] = t.loop_cpu_s  # both processes' when overlapped
    # the simulator and the odometry ran in a worker process beside the loop
    # (`sim.harness.overlap`): their seconds overlap the others', and the loop waited this long
    metrics["overlapped"] = bool(t.overlapped)
    metrics["timing_s"]["waited_for_worker"] = t.waited_s
    metrics["timing_s"]["worker_cpu"] = t.worker_cpu_s  # of `in_loop_cpu`
    # simulated seconds per wall second of the loop (simulator + front-end + back-end); the CPU
    # figure is the same over process CPU time, steadier on a shared machine
    metrics["realtime_factor"] = data.duration_s / t.loop_wall_s if t.loop_wall_s > 0 else None
    metrics["realtime_factor_cpu"] = data.duration_s / t.loop_cpu_s if t.loop_cpu_s > 0 else None
    scans = metrics["scans"]
    metrics["scans_per_s"] = scans / t.loop_wall_s if t.loop_wall_s > 0 else None
    metrics["scans_per_s_cpu"] = scans / t.loop_cpu_s if t.loop_cpu_s > 0 else None
    if "odometry_steps" in data.extra:
        metrics["odometry_steps"] = data.extra["odometry_steps"]
    if "log_warnings" in data.extra:
        metrics["log_warnings"] = data.extra["log_warnings"]
    metrics["chi2"] = _chi2_of(data)
    if "gtsam_error" in data.extra:
        metrics["gtsam_error"] = data.extra["gtsam_error"]
    metrics["collision"] = data.extra.get("collision")
    metrics["worse_than_odometry"] = worse_than_odometry(metrics.get("ate_m", {}))
    return metrics


def worse_than_odometry(ate_m: dict[str, float]) -> list[str]:
    """The methods whose ATE exceeds odometry's: a back-end that made the map worse than
    the dead reckoning it started from (a false closure let in, a failed solve)."""
    odometry = ate_m.get("odometry")
    if odometry is None or not math.isfinite(odometry):
        return []
    # above round-off: a method that returns the odometry itself (no closures) is not worse
    limit = odometry * (1.0 + 1e-9)
    return [m for m, ate in ate_m.items() if m != "odometry" and ate is not None and ate > limit]


#: What the online estimate does with GPS fixes, per refine (`metrics.json`'s
#: `gps_fixes.in_solver`).
GPS_IN_SOLVER = {
    "none": "online seed: §4.2 triangles (Processes 3-4) among fixed keyframes in the "
    "similarity system, then a rigid alignment to the fixes (ENU)",
    "linear": "online linear stage: chordal headings corrected by the translations (joint "
    "correction) and positions, a prior per fix (σ of the fix), multipath gated (χ² test), "
    "incremental after every keyframe",
    "gauss-newton": "online Gauss-Newton: the linear stage's answer polished on g2o's χ² "
    "plus the fixes' priors (the maximum-likelihood estimate), multipath gated",
}


def constraint_nees(data: RunData) -> dict[str, Any]:
    """Mean NEES/3 of the odometry and of the loop-closure constraints against ground truth:
    `eᵀ Ω e / 3`, `e` g2o's error of the constraint at the true poses (1 when the front-end's
    covariances are honest). Loops: the true closures the solver used (a false one measures
    the outlier module, not the covariance)."""
    graph = data.graph  # the odometry chain first, then every closure sent, in order
    nees = edge_chi2(graph, data.truth) / 3.0
    n_odometry = len(data.frontend.odometry_constraints)
    auxiliary = (
        auxiliary_odometry(
            graph,
            [o.disagreement for o in data.frontend.odometry_constraints],
            [o.independent for o in data.frontend.odometry_constraints],
        )
        if n_odometry
        else None
    )
    odometry = np.arange(graph.num_edges) < n_odometry
    loops = ~odometry
    loops[n_odometry:] &= data.solver_mask[n_odometry:] & np.array(closure_labels(data), bool)
    return {
        "odometry": float(np.mean(nees[odometry])) if odometry.any() else None,
        "loops": float(np.mean(nees[loops])) if loops.any() else None,
        "constraints": {"odometry": n_odometry, "loops": int(loops.sum())},
        "odometry_spans": {
            str(k): chain_nees(graph, data.truth, n_odometry, k) for k in CHAIN_NEES_SPANS
        },
        # the same spans under the auxiliary-pose model (linslam_auxiliary's graph)
        "odometry_spans_auxiliary": {
            str(k): chain_nees(graph, data.truth, n_odometry, k, auxiliary) if auxiliary else None
            for k in CHAIN_NEES_SPANS
        },
    }


#: keyframe spans of the chain's NEES: what a back-end that chains the steps is told about
#: 5 m and 50 m of odometry (at 0.5 m keyframes), the scales GPS fixes and closures act on
CHAIN_NEES_SPANS = (10, 100)


def chain_nees(
    graph,
    truth: NDArray[np.float64],
    n_odometry: int,
    span: int,
    auxiliary: AuxiliaryGraph | None = None,
) -> float | None:
    """Mean NEES/3 of the chained odometry over disjoint stretches of `span` steps against the
    true relative pose, its covariance compounded from the steps' to first order (as a
    back-end that treats the steps as independent sees it). 1 when the steps' errors add up
    as independent ones with their claimed covariances; below 1 when they cancel.
    `auxiliary`: the covariance the auxiliary-pose model claims instead (`linslam.auxiliary`:
    the drift compounded, plus the registration errors of the two ends)."""
    if n_odometry < span or truth is None:
        return None
    T, cov = graph.T_ik[:n_odometry], graph.covariance()[:n_odometry]
    starts = np.arange(0, n_odometry - span + 1, span)
    acc = np.zeros((len(starts), 3))
    P = np.zeros((len(starts), 3, 3))
    if auxiliary is not None:  # its odometry first, then one tie per keyframe
        covariances = auxiliary.graph.covariance()
        cov, ends = covariances[:n_odometry], covariances[-auxiliary.num_keyframes :]
        P = ends[graph.edge_i[starts]].copy()  # moved along the span with the steps
    for j in range(span):
        step = T[starts + j]
        # e_end = Ad(step⁻¹) e_start + e_step: the accumulated error moved into the new frame
        inv = inverse_batch(step)
        c, s_ = np.cos(inv[:, 2]), np.sin(inv[:, 2])
        Ad = np.zeros((len(starts), 3, 3))
        Ad[:, 0, 0], Ad[:, 0, 1], Ad[:, 0, 2] = c, -s_, inv[:, 1]
        Ad[:, 1, 0], Ad[:, 1, 1], Ad[:, 1, 2] = s_, c, -inv[:, 0]
        Ad[:, 2, 2] = 1.0
        P = Ad @ P @ np.transpose(Ad, (0, 2, 1)) + cov[starts + j]
        acc = compose_batch(acc, step)
    i, k = graph.edge_i[starts], graph.edge_k[starts + span - 1]
    if auxiliary is not None:
        P = P + ends[k]
    e = between_batch(acc, between_batch(truth[i], truth[k]))
    e[:, 2] = wrap_angle(e[:, 2])
    return float(np.mean(np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])) / 3)


def latency_summary(update_ms: dict[str, NDArray[np.float64]]) -> dict[str, Any]:
    """Per-keyframe back-end latency (ms) of each streamed method, and linslam's ratios to
    iSAM2's (without and with GPS) measured in the same run."""
    out: dict[str, Any] = {
        method: {
            "median": float(np.median(ms)),
            "p99": float(np.percentile(ms, 99)),
            "max": float(np.max(ms)),
            "total_s": float(np.sum(ms) / 1e3),
        }
        for method, ms in update_ms.items()
        if len(ms)
    }
    if "linslam" in out:
        for other in ("isam2", "isam2_gps"):
            if other in out:
                out[f"linslam_over_{other}"] = {
                    key: out["linslam"][key] / out[other][key]
                    for key in ("median", "p99", "total_s")
                    if out[other][key] > 0
                }
    return out


def georeference(poses: NDArray[np.float64], gps: GpsMeasurements) -> NDArray[np.float64]:
    """`(N, 3)` poses moved into ENU by the rigid motion that best fits their GPS fixes."""
    theta, t = align_to_fixes(poses[:, :2], gps)
    return align_batch(poses, SE2.from_xy_theta(float(t[0]), float(t[1]), theta))


def _chi2_of(data: RunData) -> dict[str, float]:
    graph = data.solver_graph
    return {m: float(chi2(graph, data.estimates[m])) for m in METHODS if m in data.estimates}
