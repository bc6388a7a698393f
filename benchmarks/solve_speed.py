"""Batch speed: linslam `solve(refine="linear")` against GTSAM LM from odometry, same run.

    .venv/bin/python -m benchmarks.solve_speed [--repeats 3] [--files city10000 intel ...]
    .venv/bin/python -m benchmarks.solve_speed --against DIR [--processes 5] [--files ...]

For each shared data set (../shared/data, skipped when absent) both methods run `--repeats`
times, alternating; the table gives medians. linslam's time is the whole `solve` call (every
stage, file reading excluded); LM's time is GTSAM's `optimize()` alone (factor-graph building
and chained odometry excluded, which favours LM), with its building time beside it. Target
(issue #15): linslam linear ≤ 0.15 of LM's time on city10000, aiming at 0.1.

`--against DIR` instead compares this checkout's `solve(refine="linear")` with another
checkout's (e.g. `git worktree add /tmp/pre11 <commit>`), each in its own processes,
interleaved: per process the best of `--repeats` solves (wall and CPU seconds), the table
the median over `--processes` pairs and the ratio (issue 11: no slower than before).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from benchmarks.shared_data import shared_files

FILES = ("city10000", "intel", "manhattan", "kitti_00")
TARGET_FILE, TARGET_RATIO = "city10000", 0.15


#: Run in a fresh interpreter whose working directory is the checkout to time: that
#: checkout's `linslam` comes first on the path, ahead of any installed one.
_TIMER = """
import json, os, sys, time
sys.path.insert(0, os.getcwd())
import linslam
assert os.path.realpath(linslam.__file__).startswith(os.path.realpath(os.getcwd()))
from linslam import chi2, read_g2o, solve
graph = read_g2o(sys.argv[1])
solve(graph, refine="linear")
wall, cpu = [], []
for _ in range(int(sys.argv[2])):
    w, c = time.perf_counter(), time.process_time()
    poses = solve(graph, refine="linear").poses
    cpu.append(time.process_time() - c)
    wall.append(time.perf_counter() - w)
print(json.dumps({"wall": min(wall), "cpu": min(cpu), "chi2": chi2(graph, poses)}))
"""


def _time_in(checkout: str, path, repeats: int) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", _TIMER, str(path), str(repeats)],
        cwd=checkout, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def compare_checkouts(other: str, files: list[str], repeats: int, processes: int) -> int:
    """This checkout's linear stage against `other`'s, interleaved processes (see module)."""
    from rich.console import Console
    from rich.table import Table

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    table = Table(title=f"solve(refine='linear'): this checkout vs {other}, "
                  f"median of {processes} processes, best of {repeats} solves each")  # fmt: skip
    for column in ("file", "wall s", "other wall s", "wall ratio", "CPU s", "other CPU s",
                   "CPU ratio", "χ²", "other χ²", "load"):  # fmt: skip
        table.add_column(column, justify="left" if column == "file" else "right")
    for stem, path in shared_files(files):
        runs: dict[str, list[dict]] = {"this": [], "other": []}
        for index in range(processes):
            print(f"solve_speed: {stem} process pair {index + 1}/{processes}", file=sys.stderr)
            runs["this"].append(_time_in(here, path, repeats))
            runs["other"].append(_time_in(other, path, repeats))
        med = {
            (who, key): statistics.median(run[key] for run in runs[who])
            for who in runs
            for key in ("wall", "cpu")
        }
        table.add_row(
            stem,
            f"{med['this', 'wall']:.4f}", f"{med['other', 'wall']:.4f}",
            f"{med['this', 'wall'] / med['other', 'wall']:.2f}",
            f"{med['this', 'cpu']:.4f}", f"{med['other', 'cpu']:.4f}",
            f"{med['this', 'cpu'] / med['other', 'cpu']:.2f}",
            f"{runs['this'][-1]['chi2']:.6g}", f"{runs['other'][-1]['chi2']:.6g}",
            f"{os.getloadavg()[0]:.1f}",
        )  # fmt: skip
    Console(width=160).print(table)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per method (median shown)")
    parser.add_argument("--files", nargs="+", default=list(FILES), help="data set stems")
    parser.add_argument("--against", metavar="DIR", help="another checkout to compare with")
    parser.add_argument("--processes", type=int, default=5, help="process pairs (--against)")
    args = parser.parse_args(argv)
    if args.against:
        return compare_checkouts(args.against, args.files, args.repeats, args.processes)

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
