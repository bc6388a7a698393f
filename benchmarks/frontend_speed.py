"""Front-end speed, the in-place rotation study, and the calibration of its noise models.

    .venv/bin/python -m benchmarks.frontend_speed [--quick]

1. Speed: scans per second of the whole front-end (KISS-ICP odometry, keyframes, loop-closure
   search and verification, odometry-only back-end) on 720-beam scans, against bare
   `KissICP.register_frame` on the same scans in the same run (threads = 1 for both).
2. Rotation: 360° spins in place started abruptly (angular acceleration 100 rad/s²) at
   several turn rates and places of the office, with KISS-ICP's constant-velocity
   prediction and with the wheel-odometry guess; a spin "keeps track" when the odometry stays
   within 0.2 m and 3° of the truth.
3. Calibration: the odometry noise model fitted against ground truth (NNLS on squared
   keyframe-step errors), beside the defaults, with the NEES of each; the per-axis RMS error
   of accepted loop closures beside the configured σ.

Simulated logs are made first (not timed). About a minute in full, 20 s with --quick.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import yaml
from rich.console import Console
from rich.table import Table

from frontends.config import FrontEndConfig
from frontends.odometry import kiss_config, scan_to_points
from frontends.offline import SensorLog, evaluate_log, interpolate_poses, sensor_log_from_events
from frontends.uncertainty import OdometryNoiseModel, calibrate_odometry_noise, odometry_errors
from linslam.se2 import between_batch
from sim.world.config import load_world, world_from_dict
from sim.world.simulation import Simulation

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def _simulate(world, route: str, seed: int = 0) -> SensorLog:
    with Simulation(world, route=route, seed=seed) as sim:
        return sensor_log_from_events(sim.run())


def _bare_kiss_icp_seconds(log: SensorLog, config: FrontEndConfig) -> float:
    """`KissICP.register_frame` alone on every scan: the baseline of the speed ratio."""
    from kiss_icp.kiss_icp import KissICP

    kiss = KissICP(kiss_config(config.odometry))
    o = config.odometry
    start = time.perf_counter()
    for ranges in log.ranges_m:
        points = scan_to_points(ranges, log.angles_rad, o.min_range_m, o.max_range_m)
        kiss.register_frame(points, np.zeros(len(points)))
    return time.perf_counter() - start


def speed(console: Console, logs: dict[str, SensorLog], repeats: int) -> None:
    config = FrontEndConfig()
    table = Table(title="1. front-end speed, 720-beam scans, threads = 1 (best of runs)")
    for column in (
        "log",
        "scans",
        "keyframes",
        "loop candidates",
        "bare KISS-ICP scans/s",
        "front-end scans/s",
        "time vs bare",
        "of which loop closure",
    ):
        table.add_column(column, justify="right")
    for name, log in logs.items():
        bare = min(_bare_kiss_icp_seconds(log, config) for _ in range(repeats))
        runs = [evaluate_log(log, config) for _ in range(repeats)]
        best = min(runs, key=lambda r: r.metrics["seconds"])
        m = best.metrics
        scans = m["scans"]
        table.add_row(
            name,
            str(scans),
            str(m["keyframes"]),
            str(m["loops"]["candidates"]),
            f"{scans / bare:.0f}",
            f"{m['scans_per_second']:.0f}",
            f"{m['seconds'] / bare:.2f}×",
            f"{100 * m['seconds_loop_closure'] / m['seconds']:.0f} %",
        )
    console.print(table)


def _spin_world(turn_deg_per_scan: float, start: list[float]):
    data = yaml.safe_load((WORLDS / "office.yaml").read_text())
    rate = math.radians(turn_deg_per_scan * data["lidar"]["rate_hz"])
    data["robot"].update({"max_turn_rate_radps": rate, "max_angular_accel_radps2": 100.0})
    data["routes"] = {
        "spin": {
            "start": start,
            "heading_deg": 90,
            "segments": [{"type": "rotate", "angle_deg": 360}],
        }
    }
    return world_from_dict(data, "office.yaml + spin", "office_spin")


def rotation(console: Console, rates: list[float]) -> None:
    places = [[25, 6], [25, 15], [36, 15], [5, 15], [15, 15]]
    table = Table(
        title="2. 360° spins in place (office, 5 places, abrupt start): spins kept on track"
    )
    table.add_column("turn per scan", justify="right")
    for guess in ("constant velocity (KISS-ICP)", "wheel odometry guess"):
        table.add_column(guess, justify="right")
    table.add_column("worst error, wheel guess", justify="right")
    for rate in rates:
        kept = {"constant_velocity": 0, "wheel": 0}
        worst = (0.0, 0.0)
        for place in places:
            log = _simulate(_spin_world(rate, place), "spin")
            for guess in kept:
                config = FrontEndConfig.model_validate({"odometry": {"initial_guess": guess}})
                m = evaluate_log(log, config).metrics
                err = (m["odometry_max_translation_error_m"], m["odometry_max_heading_error_deg"])
                kept[guess] += err[0] <= 0.2 and err[1] <= 3.0
                if guess == "wheel":
                    worst = (max(worst[0], err[0]), max(worst[1], err[1]))
        table.add_row(
            f"{rate:g}°",
            f"{kept['constant_velocity']}/{len(places)}",
            f"{kept['wheel']}/{len(places)}",
            f"{worst[0]:.3f} m, {worst[1]:.2f}°",
        )
    console.print(table)


def calibration(console: Console, logs: dict[str, SensorLog]) -> None:
    config = FrontEndConfig()
    defaults = config.uncertainty
    table = Table(title="3. odometry noise model, fitted to ground truth vs defaults")
    for column in (
        "log",
        "steps",
        "var_xy_per_m",
        "var_xy_floor_m2",
        "var_theta_per_m",
        "var_theta_per_rad",
        "NEES fitted",
        "NEES defaults",
    ):
        table.add_column(column, justify="right")
    table.add_row(
        "defaults",
        "",
        f"{defaults.var_xy_per_m:.3g}",
        f"{defaults.var_xy_floor_m2:.3g}",
        f"{defaults.var_theta_per_m:.3g}",
        f"{defaults.var_theta_per_rad:.3g}",
        "",
        "",
    )
    loops = Table(title="3b. accepted loop closures: RMS error per axis vs configured σ")
    for column in ("log", "accepted", "rms x/y (m)", "σ_xy (m)", "rms θ (°)", "σ_θ (°)", "NEES"):
        loops.add_column(column, justify="right")
    model = OdometryNoiseModel(defaults)
    for name, log in logs.items():
        result = evaluate_log(log, config)
        frontend = result.frontend
        truth = interpolate_poses(log.truth_times_s, log.truth_poses, frontend.keyframe_times_s)
        fit = calibrate_odometry_noise(frontend.keyframe_odometry_poses, truth)
        steps, errors = odometry_errors(frontend.keyframe_odometry_poses, truth)
        nees = np.mean(
            [
                e @ np.linalg.solve(model.covariance(s), e) / 3
                for s, e in zip(steps, errors, strict=True)
            ]
        )
        f = fit.config
        table.add_row(
            name,
            str(fit.steps),
            f"{f.var_xy_per_m:.3g}",
            f"{f.var_xy_floor_m2:.3g}",
            f"{f.var_theta_per_m:.3g}",
            f"{f.var_theta_per_rad:.3g}",
            f"{fit.nees:.2f}",
            f"{nees:.2f}",
        )
        accepted = [v for v in frontend.candidates if v.accepted]
        if accepted:
            gt = between_batch(truth[[v.i for v in accepted]], truth[[v.k for v in accepted]])
            err = between_batch(gt, np.array([v.T_ik.as_array() for v in accepted]))
            cov = frontend.closures[0].covariance
            loop_nees = np.mean([e @ np.linalg.solve(cov, e) / 3 for e in err])
            lc = config.loop_closure
            loops.add_row(
                name,
                str(len(accepted)),
                f"{math.sqrt(np.mean(err[:, :2] ** 2)):.4f}",
                f"{lc.sigma_xy_m:g}",
                f"{math.degrees(math.sqrt(np.mean(err[:, 2] ** 2))):.3f}",
                f"{lc.sigma_theta_deg:g}",
                f"{loop_nees:.2f}",
            )
    console.print(table)
    console.print(loops)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer logs and rates, one repeat")
    args = parser.parse_args()
    console = Console(width=150)
    routes = [("office", "loop"), ("warehouse", "aisles")]
    if not args.quick:
        routes += [("office", "tour"), ("campus", "short")]
    logs = {f"{w}/{r}": _simulate(load_world(WORLDS / f"{w}.yaml"), r) for w, r in routes}
    speed(console, logs, repeats=1 if args.quick else 3)
    rotation(console, [9.0, 18.0] if args.quick else [4.5, 9.0, 18.0, 30.0])
    calibration(console, logs)


if __name__ == "__main__":
    main()
