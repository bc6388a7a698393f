"""Real-time factor of the whole pipeline in the loop, on one route or on every shipped route.

Targets: issue 6, at least 10x on the office route; issue 13, at least 20x on every shipped
route with GPS on.

    .venv/bin/python -m benchmarks.pipeline_speed [--repeats 2] [--route loop]
    .venv/bin/python -m benchmarks.pipeline_speed --all [--routes campus/short ...] \
        [--json OUT.json] [--against BEFORE.json] [--inline]

`--all` runs every route of every world in `worlds/` (or those `--routes` names) once, GPS
on wherever the world has it, baselines off, and prints one table: simulated seconds, the
loop's wall and process CPU seconds, the real-time factor by each, each module's share of the
loop (from the pipeline's own timers; "odometry" includes the keyframe steps' second
registration, which the registrar makes; "other" is the rest: the keyframe covariances'
bookkeeping, keyframing and the loop's glue), keyframes, closures
sent (and how many the solver admitted off the ground truth by 0.3 m / 2°), linslam's aligned
ATE, and digests of the keyframes, the closures and the online estimate (equal digests:
bit-identical results). `--json` keeps the rows; `--against` a file
written by another version of the code (e.g. `git worktree add /tmp/before <commit>`, then
this command with `--json` from that folder) adds the speed-up by wall and CPU time and
whether keyframes, closures and estimates are identical. On two cores the simulator and
the odometry run in a worker process ahead of the loop (`sim.harness.overlap`, the same
results); `--inline` runs them in the loop's process. The CPU seconds are both processes'
either way ("worker CPU s": the worker's part; "RTF slower process": simulated seconds over
the CPU seconds of the busier of the two processes, the real-time factor a quiet 2-core
machine would reach at best, whatever the load while measuring); with the worker, the shares
of simulation and odometry are of the worker's own time and overlap the rest (their sum
exceeds 100 %, "other" is then meaningless).

Without `--all`, the office world's route (720-beam lidar at 10 Hz) is run three ways,
measured in the same process, each `--repeats` times (the fastest run counts: the machine is
shared):

1. the simulator alone (every event, nothing consumes them);
2. simulator + front-end (KISS-ICP, keyframes, loop closures) on an odometry-only back-end;
3. the full pipeline of `linslam run`: simulator, front-end, the §5 outlier gate and the
   online back-end in the loop (`sim.harness.loop.simulate_and_estimate`, baselines off).

The real-time factor is simulated seconds over wall seconds of the loop; the CPU column is
the same over process CPU time, which other users' load inflates far less (the load average
is printed for that reason). Ratios are against the simulator alone. Then the full
pipeline's per-module time (from its own timers) and its share of the loop, and the
baselines of the same graph for comparison with the back-end.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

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
    from sim.harness.evaluation import compute_metrics
    from sim.harness.loop import simulate_and_estimate
    from sim.harness.run_data import ExperimentConfig

    config = ExperimentConfig(str(world_path), route=route, baselines=baselines)
    data = simulate_and_estimate(config, progress=False, threads=1)
    t = data.timings
    return (data.duration_s, t.loop_wall_s, t.loop_cpu_s), data, compute_metrics(data)


_MODULES = ("simulation", "odometry", "loop_closure", "outliers", "backend")


def _shipped_routes() -> list[tuple[Path, str]]:
    from sim.world.config import load_world

    return [
        (path, route) for path in sorted(WORLDS.glob("*.yaml")) for route in load_world(path).routes
    ]


def _route_row(world_path: Path, route: str, overlap: bool | None = None) -> dict:
    """One route in the loop, GPS on (where the world has it), no baselines; `overlap`: the
    simulator and the odometry in a worker process (None: where there are two cores)."""
    from sim.harness.loop import simulate_and_estimate
    from sim.harness.metrics import absolute_trajectory_error
    from sim.harness.run_data import ExperimentConfig

    config = ExperimentConfig(str(world_path), route=route, gps=True, baselines=False)
    data = simulate_and_estimate(config, progress=False, threads=1, overlap=overlap)
    t = data.timings
    online = np.ascontiguousarray(data.estimates["linslam"], dtype=np.float64)
    closures = [(c.i, c.k, *c.T_ik.as_array()) for c in data.frontend.closures]
    odometry = data.frontend.keyframe_odometry_poses
    # closures the solver admitted that are off the ground truth (the run's own labels)
    from frontends.offline import LabelThresholds
    from linslam.se2 import between_batch

    label = LabelThresholds()
    admitted = [
        c for c, b in zip(data.frontend.closures, data.backend.closures, strict=True) if b.in_solver
    ]
    false = 0
    if admitted:
        ends = np.array([(c.i, c.k) for c in admitted])
        true_ik = between_batch(data.truth[ends[:, 0]], data.truth[ends[:, 1]])
        error = between_batch(true_ik, np.array([c.T_ik.as_array() for c in admitted]))
        false = int(
            np.sum(
                (np.hypot(error[:, 0], error[:, 1]) > label.max_translation_m)
                | (np.degrees(np.abs(error[:, 2])) > label.max_rotation_deg)
            )
        )
    shares = {m: getattr(t, f"{m}_s") / t.loop_wall_s for m in _MODULES}
    shares["other"] = 1.0 - sum(shares.values())
    return {
        "route": f"{world_path.stem}/{route}",
        "gps": bool(data.gps_used),
        "simulated_s": float(data.duration_s),
        "wall_s": float(t.loop_wall_s),
        "cpu_s": float(t.loop_cpu_s),
        "worker_cpu_s": float(t.worker_cpu_s),
        "load": float(os.getloadavg()[0]),
        "overlapped": bool(t.overlapped),
        "waited_s": float(t.waited_s),
        "shares": shares,
        "keyframes": len(data.frontend.keyframes),
        "closures": len(closures),
        "false_admitted": false,
        "ate_m": float(absolute_trajectory_error(data.truth, online)),
        # digests of what the run produced: equal digests, bit-identical results
        "digest": {
            "keyframes": hashlib.sha1(np.ascontiguousarray(odometry).tobytes()).hexdigest()[:12],
            "closures": hashlib.sha1(np.array(closures, dtype=np.float64).tobytes()).hexdigest()[
                :12
            ],
            "estimate": hashlib.sha1(online.tobytes()).hexdigest()[:12],
        },
    }


def _table(rows: list[dict], against: dict[str, dict] | None) -> None:
    header = (
        "| route | GPS | simulated s | wall s | CPU s | worker CPU s | RTF wall | RTF CPU | "
        "RTF slower process | load | "
        + " | ".join(_MODULES)
        + " | other | keyframes | closures (false admitted) | ATE m |"
    )
    if against is not None:
        header += " wall speed-up | CPU speed-up | identical |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for r in rows:
        worker = r.get("worker_cpu_s", 0.0)  # 0: inline (or a file from before the column)
        line = (
            f"| {r['route']} | {'on' if r['gps'] else '-'} | {r['simulated_s']:.1f} | "
            f"{r['wall_s']:.1f} | {r['cpu_s']:.1f} | {worker:.1f} | "
            f"{r['simulated_s'] / r['wall_s']:.1f} | {r['simulated_s'] / r['cpu_s']:.1f} | "
            f"{r['simulated_s'] / max(worker, r['cpu_s'] - worker):.1f} | {r['load']:.1f} | "
            + " | ".join(f"{r['shares'][m]:.0%}" for m in (*_MODULES, "other"))
            + f" | {r['keyframes']} | {r['closures']} ({r.get('false_admitted', '?')}) | "
            f"{r['ate_m']:.4f} |"
        )
        before = None if against is None else against.get(r["route"])
        if before is not None:
            same = [
                k
                for k in ("keyframes", "closures", "estimate")
                if before["digest"][k] == r["digest"][k]
            ]
            identical = "all" if len(same) == 3 else (", ".join(same) or "no")
            line += (
                f" {before['wall_s'] / r['wall_s']:.2f}x | {before['cpu_s'] / r['cpu_s']:.2f}x | "
                f"{identical} (ATE before {before['ate_m']:.4f}) |"
            )
        elif against is not None:
            line += " - | - | - |"
        print(line)


def _all_routes(args: argparse.Namespace) -> None:
    selected = _shipped_routes()
    if args.routes:
        names = {f"{w.stem}/{r}": (w, r) for w, r in selected}
        unknown = [name for name in args.routes if name not in names]
        if unknown:
            raise SystemExit(
                f"pipeline_speed: no route {', '.join(unknown)}; shipped: {', '.join(names)}"
            )
        selected = [names[name] for name in args.routes]
    rows = []
    for world_path, route in selected:
        rows.append(_route_row(world_path, route, overlap=False if args.inline else None))
        r = rows[-1]
        print(
            f"{r['route']}: {r['simulated_s']:.0f} s simulated, {r['wall_s']:.1f} s wall, "
            f"{r['cpu_s']:.1f} s CPU (load {r['load']:.1f})",
            flush=True,
        )
        if args.json is not None:  # kept after every route: a long sweep can be read early
            args.json.write_text(json.dumps(rows, indent=1))
    against = None
    if args.against is not None:
        against = {r["route"]: r for r in json.loads(args.against.read_text())}
    print()
    print(
        f"{os.cpu_count()} cores; the loop runs on one thread, the simulator and the odometry "
        f"{'in it' if args.inline else 'in a worker process where there are two cores'} "
        "(CPU s: both processes; shares: of the loop's wall time, the worker's overlap it); "
        "load: the 1-minute average "
        "at the end of each route"
    )
    _table(rows, against)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--world", type=Path, default=WORLDS / "office.yaml")
    parser.add_argument("--route", default=None)
    parser.add_argument("--all", action="store_true", help="every shipped route, GPS on: a table")
    parser.add_argument("--routes", nargs="*", default=None, help="with --all: world/route names")
    parser.add_argument("--json", type=Path, default=None, help="with --all: write the rows")
    parser.add_argument(
        "--inline",
        action="store_true",
        help="with --all: the simulator and the odometry in the loop's process (no worker)",
    )
    parser.add_argument(
        "--against", type=Path, default=None, help="with --all: rows of another version"
    )
    args = parser.parse_args()
    if args.all:
        _all_routes(args)
        return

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
