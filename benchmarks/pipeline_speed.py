"""Real-time factor of the whole pipeline in the loop (issue 6: at least 10x on the office route).

    .venv/bin/python -m benchmarks.pipeline_speed [--repeats 2] [--route loop]

The office world's route (720-beam lidar at 10 Hz) is run three ways, measured in the same
process, each `--repeats` times (the fastest run counts: the machine is shared):

1. the simulator alone (every event, nothing consumes them);
2. simulator + front-end (KISS-ICP, keyframes, loop closures) on an odometry-only back-end;
3. the full pipeline of `linslam run`: simulator, front-end, the §5 outlier gate and the
   online back-end in the loop (`sim.harness.experiment.simulate_and_estimate`, baselines off).

The real-time factor is simulated seconds over wall seconds of the loop; the CPU column is
the same over process CPU time, which other users' load does not inflate (the load average
is printed for that reason). Ratios are against the simulator alone. Then the full
pipeline's per-module time (from its own timers) and its share of the loop, and the
baselines of the same graph for comparison with the back-end.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def _simulator_alone(world_path: Path, route: str | None) -> tuple[float, float, float]:
    from sim.world.config import load_world
    from sim.world.simulation import Simulation

    world = load_world(world_path)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    with Simulation(world, route, seed=0) as sim:
        for _event in sim.run():
            pass
        duration = sim.duration_s
    return duration, time.perf_counter() - wall0, time.process_time() - cpu0


def _with_frontend(world_path: Path, route: str | None) -> tuple[float, float, float]:
    from frontends.config import FrontEndConfig
    from frontends.pipeline import FrontEnd, OdometryOnlyBackEnd
    from sim.world.config import load_world
    from sim.world.simulation import LidarScan, Simulation, WheelOdometry

    world = load_world(world_path)
    frontend = FrontEnd(FrontEndConfig(), OdometryOnlyBackEnd())
    wheel = None
    wall0, cpu0 = time.perf_counter(), time.process_time()
    with Simulation(world, route, seed=0) as sim:
        for event in sim.run():
            if isinstance(event, WheelOdometry):
                wheel = event.pose
            elif isinstance(event, LidarScan):
                frontend.process_scan(event.t_s, event.ranges_m, event.angles_rad, wheel)
        duration = sim.duration_s
    return duration, time.perf_counter() - wall0, time.process_time() - cpu0


def _full(world_path: Path, route: str | None, baselines: bool = False):
    from sim.harness.experiment import ExperimentConfig, compute_metrics, simulate_and_estimate

    config = ExperimentConfig(str(world_path), route=route, baselines=baselines)
    data = simulate_and_estimate(config, progress=False, threads=1)
    t = data.timings
    return (data.duration_s, t.loop_wall_s, t.loop_cpu_s), data, compute_metrics(data)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--world", type=Path, default=WORLDS / "office.yaml")
    parser.add_argument("--route", default=None)
    args = parser.parse_args()

    sim_only = min(
        (_simulator_alone(args.world, args.route) for _ in range(args.repeats)), key=lambda r: r[1]
    )
    frontend = min(
        (_with_frontend(args.world, args.route) for _ in range(args.repeats)), key=lambda r: r[1]
    )
    full_runs = [_full(args.world, args.route) for _ in range(args.repeats)]
    (duration, wall, cpu), data, metrics = min(full_runs, key=lambda r: r[0][1])

    print(
        f"{args.world.stem}/{data.route}: {duration:.1f} s simulated, "
        f"{data.world.lidar.beams} beams at {data.world.lidar.rate_hz:g} Hz, "
        f"{metrics['keyframes']} keyframes, {metrics['loops']['sent']} closures; "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; best of "
        f"{args.repeats}"
    )
    print()
    header = (
        f"{'configuration':<52} {'wall s':>7} {'cpu s':>7} {'RTF wall':>9} {'RTF cpu':>8} "
        f"{'x sim-alone wall':>17}"
    )
    print(header)
    print("-" * len(header))
    base_wall = sim_only[1]
    rows = [
        ("simulator alone", sim_only),
        ("simulator + front-end (odometry-only back-end)", frontend),
        ("full pipeline (front-end, §5 gate, online back-end)", (duration, wall, cpu)),
    ]
    for name, (d, w, c) in rows:
        print(
            f"{name:<52} {w:>7.2f} {c:>7.2f} {d / w:>8.1f}x {d / c:>7.1f}x {w / base_wall:>16.2f}x"
        )
    verdict = "PASS" if duration / wall >= 10.0 else "FAIL"
    print()
    print(
        f"issue 6 target: full pipeline at least 10x real time (wall): {duration / wall:.1f}x "
        f"-> {verdict} (CPU-time factor {duration / cpu:.1f}x)"
    )
    print()
    t = metrics["timing_s"]
    print(
        f"{'module (full pipeline)':<28} {'seconds':>8} {'share of loop':>14} {'x real time':>12}"
    )
    for module in ("simulation", "odometry", "loop_closure", "outliers", "backend"):
        s = t[module]
        rate = f"{duration / s:>11.0f}x" if s > 0 else f"{'-':>12}"
        print(f"{module:<28} {s:>8.3f} {s / wall:>13.1%} {rate}")
    print(f"{'loop total':<28} {wall:>8.3f} {1:>13.1%}")
    print()
    *_, metrics_b = _full(args.world, args.route, baselines=True)
    backend = metrics_b["timing_s"]["backend"]
    print(f"{'back-end on the same graph':<34} {'seconds':>8} {'x linslam online':>17}")
    print(f"{'linslam online (all keyframes)':<34} {backend:>8.3f} {1:>16.2f}x")
    # GTSAM LM and LAGO solve the final graph once; iSAM2 is fed keyframe by keyframe
    for name, s in metrics_b["timing_s"]["baselines"].items():
        print(f"{name:<34} {s:>8.3f} {s / backend:>16.2f}x")


if __name__ == "__main__":
    main()
