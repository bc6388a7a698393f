"""Per-keyframe back-end latency on a simulated run's stream: linslam online against iSAM2.

    .venv/bin/python -m benchmarks.backend_latency [--world worlds/campus.yaml]
        [--route short] [--seed 0] [--repeat 3]

One simulated run (`sim.harness.loop.simulate_and_estimate`, the whole pipeline in the loop,
baselines off) gives the final graph (the constraints the solver used) and the GPS fixes.
That graph is then streamed keyframe by keyframe, each constraint as soon as both its ends
exist and each fix with its keyframe, through:

- linslam online (`linslam.online.stream_graph`): refine "none" (the seed, Processes 1-2
  incrementally) and "linear" (the default), the whole trajectory read back after every
  keyframe; with GPS every fix (its gate leaves multipath out online);
- GTSAM iSAM2 (`sim.harness.baselines.gtsam_isam2_stream`): one update per keyframe, the
  newest pose read back; with GPS a translation prior per fix linslam's gate admitted.

Each method's per-keyframe time (its arrival, its constraints and fixes, the estimate), as
median, p99 and total, and the ratios to iSAM2's with the same GPS setting, measured in the
same run; passes of all methods are interleaved and each method reported by its median
pass (the machine is shared). The linslam rows also give the final estimate's largest
difference to the batch solve of the same graph (metres).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default=str(WORLDS / "campus.yaml"))
    parser.add_argument("--route", default="short")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    from linslam import solve
    from linslam.online import stream_graph
    from sim.harness.baselines import gtsam_isam2_stream
    from sim.harness.loop import simulate_and_estimate
    from sim.harness.run_data import ExperimentConfig

    console = Console(width=160)
    config = ExperimentConfig(args.world, route=args.route, seed=args.seed, baselines=False)
    console.print(f"simulating {args.world} / {args.route} (seed {args.seed}) …")
    data = simulate_and_estimate(config, progress=False)
    graph = data.solver_graph
    fixes = data.gps if data.gps_used else None
    admitted = None
    if fixes is not None:
        rejected = solve(graph, gps=fixes).gps_rejected
        admitted = fixes.subset(~rejected)

    methods = {
        ("linslam seed (refine none)", False): lambda: stream_graph(graph, refine="none"),
        ("linslam linear", False): lambda: stream_graph(graph),
        ("GTSAM iSAM2", False): lambda: gtsam_isam2_stream(graph),
    }
    if fixes is not None:
        methods |= {
            ("linslam seed (refine none)", True): lambda: stream_graph(
                graph, refine="none", gps=fixes
            ),
            ("linslam linear", True): lambda: stream_graph(graph, gps=fixes),
            ("GTSAM iSAM2", True): lambda: gtsam_isam2_stream(graph, gps=admitted),
        }
    passes: dict[tuple[str, bool], list] = {key: [] for key in methods}
    for r in range(args.repeat):
        console.print(f"pass {r + 1} of {args.repeat} …")
        for key, run in methods.items():
            passes[key].append(run())

    table = Table(
        title=f"back-end latency per keyframe, {data.world.name}/{data.route}: "
        f"{graph.num_nodes} keyframes, {graph.num_edges - graph.num_nodes + 1} closures, "
        f"{0 if fixes is None else len(fixes)} fixes (same run, median of {args.repeat} passes)"
    )
    for column in ("method", "GPS", "median ms", "p99 ms", "total s", "total / iSAM2",
                   "p99 / iSAM2", "|final - batch| m", "passes' totals s"):  # fmt: skip
        table.add_column(column, justify="left" if column in ("method", "GPS") else "right")
    for key, results in passes.items():
        name, with_gps = key
        best = sorted(results, key=lambda result: result.seconds)[len(results) // 2]
        reference = sorted(passes["GTSAM iSAM2", with_gps], key=lambda result: result.seconds)
        isam2 = reference[len(reference) // 2]
        difference = ""
        if name.startswith("linslam"):
            refine = "none" if "seed" in name else "linear"
            batch = solve(graph, refine=refine, gps=fixes if with_gps else None).poses
            difference = f"{np.abs(best.poses[:, :2] - batch[:, :2]).max():.1e}"
        table.add_row(
            name, "on" if with_gps else "off", f"{best.median_ms:.3f}", f"{best.p99_ms:.2f}",
            f"{best.seconds:.2f}", f"{best.seconds / isam2.seconds:.2f}",
            f"{best.p99_ms / isam2.p99_ms:.2f}", difference,
            ", ".join(f"{result.seconds:.2f}" for result in results),
        )  # fmt: skip
    console.print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
