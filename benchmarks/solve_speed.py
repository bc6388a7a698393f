"""Batch speed: linslam `solve(refine="linear")` against GTSAM LM from odometry, same run.

    .venv/bin/python -m benchmarks.solve_speed [--repeats 3] [--files city10000 intel ...]

For each shared data set (../shared/data, skipped when absent) both methods run `--repeats`
times, alternating; the table gives medians. linslam's time is the whole `solve` call (every
stage, file reading excluded); LM's time is GTSAM's `optimize()` alone (factor-graph building
and chained odometry excluded, which favours LM), with its building time beside it. Target
(issue #15): linslam linear ≤ 0.15 of LM's time on city10000, aiming at 0.1.
"""

from __future__ import annotations

import argparse
import statistics
import time

from benchmarks.shared_data import shared_files

FILES = ("city10000", "intel", "manhattan", "kitti_00")
TARGET_FILE, TARGET_RATIO = "city10000", 0.15


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per method (median shown)")
    parser.add_argument("--files", nargs="+", default=list(FILES), help="data set stems")
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    from linslam import chi2, read_g2o, solve
    from sim.harness.baselines import REFERENCE_CHI2_OPTIMA, gtsam_lm_from_odometry

    table = Table(
        title=f"linslam solve(refine='linear') vs GTSAM LM from odometry, median of {args.repeats}"
    )
    for column in ("file", "N", "M", "linslam s", "linslam χ²", "LM s", "LM build s", "LM χ²",
                   "χ²_opt", "linslam / LM time"):  # fmt: skip
        table.add_column(column, justify="left" if column == "file" else "right")
    verdict = None
    for stem, path in shared_files(args.files):
        graph = read_g2o(path)
        ours, lm, lm_build = [], [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            solution = solve(graph, refine="linear")
            ours.append(time.perf_counter() - start)
            result = gtsam_lm_from_odometry(graph)
            lm.append(result.seconds)
            lm_build.append(result.build_seconds)
        t_ours, t_lm = statistics.median(ours), statistics.median(lm)
        ratio = t_ours / t_lm
        optimum = REFERENCE_CHI2_OPTIMA.get(stem)
        table.add_row(
            stem,
            str(graph.num_nodes),
            str(graph.num_edges),
            f"{t_ours:.3f}",
            f"{chi2(graph, solution.poses):.6g}",
            f"{t_lm:.3f}",
            f"{statistics.median(lm_build):.3f}",
            f"{chi2(graph, result.poses):.6g}",
            "—" if optimum is None else f"{optimum:.6g}",
            f"{ratio:.3f}",
        )
        if stem == TARGET_FILE:
            verdict = ratio <= TARGET_RATIO
            stages = ", ".join(f"{s.name} {s.seconds:.3f} s" for s in solution.stages)
            print(f"{stem}: linslam stages (last run): {stages}")
    console = Console(width=160)  # a log file is not a terminal: never truncate the table
    console.print(table)
    if verdict is not None:
        status = "MET" if verdict else "NOT MET"
        console.print(f"target linslam/LM ≤ {TARGET_RATIO} on {TARGET_FILE}: {status}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
