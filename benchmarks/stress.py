"""The stress corpus: linslam's stages against GTSAM on graphs unlike the dev graphs.

    .venv/bin/python -m benchmarks.stress [--cases NAME ...] [--seeds 0 1 2] [--large]
        [--markdown]

Every case is a seeded graph of `linslam.stress` (or of a shared file with its measurements
redrawn, "manhattan-heading-σ": the M3500a/b/c family rebuilt on manhattan.g2o, its
optimum taken as the truth), solved in one run by linslam (`solve(refine="gauss-newton")`:
the "seed", "linear" and "gauss-newton" stages), GTSAM LM started from chained odometry and
GTSAM LAGO. Every χ² is g2o's, given as a ratio to the best known optimum of that graph:
GTSAM LM started at the ground truth, polished by linslam's Levenberg-Marquardt, or any
method's answer if lower. Targets (issue 11, default options): Gauss-Newton ≤ 1.001x,
linear ≤ 1.5x (aim 1.1x), Gauss-Newton never above GTSAM LM from odometry. `--large` adds
the 100,000-keyframe constant-density graph (minutes). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from benchmarks.shared_data import shared_files

TARGET_GN, TARGET_LINEAR, AIM_LINEAR = 1.001, 1.5, 1.1


@dataclass(frozen=True)
class Case:
    name: str
    what: str
    build: Callable  # (seed) -> SyntheticGraph


def _cases(large: bool) -> list[Case]:
    from linslam.stress import stress_graph

    def family(name, n, **options):
        return lambda seed: stress_graph(name, n, seed, **options)

    cases = [
        Case("correlated", "1000 kf, 6-10 cm steps, σ_weak 0.15 m, ρ 0.95 at 45°",
             family("correlated", 1000)),
        Case("rotated", "1000 kf, as correlated, axes at random angles",
             family("rotated", 1000)),
        Case("anisotropic", "grid 2000 kf, translation information up to 1e4:1",
             family("anisotropic", 2000)),
        Case("relabelled", "2000 kf, spins in place, ids scattered out of order",
             family("relabelled", 2000)),
        Case("broken-chain-1", "grid 2000 kf, 1 odometry edge removed",
             family("broken-chain", 2000, breaks=1)),
        Case("broken-chain-5", "grid 2000 kf, 5 odometry edges removed",
             family("broken-chain", 2000, breaks=5)),
        Case("broken-chain-15k", "constant density 15000 kf, 1 odometry edge removed",
             family("broken-chain", 15000, breaks=1, world="spread")),
    ]  # fmt: skip
    for sigma in (0.1, 0.2, 0.3):
        cases.append(
            Case(f"grid-heading-{sigma}", f"grid 3500 kf, heading σ {sigma} rad",
                 family("heading-noise", 3500, heading_sigma_rad=sigma))
        )  # fmt: skip
    cases.append(Case("spread-10k", "constant density 10000 kf", family("spread", 10_000)))
    if large:
        cases.append(Case("spread-100k", "constant density 100000 kf", family("spread", 100_000)))
    for stem, path in shared_files(["manhattan"], say=_progress):
        for sigma in (0.1, 0.2, 0.3):
            cases.append(
                Case(f"{stem}-heading-{sigma}", f"{stem}.g2o redrawn, heading σ {sigma} rad",
                     _redrawn(path, sigma))
            )  # fmt: skip
    return cases


def _redrawn(path, sigma: float) -> Callable:
    """The file's graph with every measurement redrawn around its optimum, heading σ set."""

    def build(seed: int):
        import numpy as np

        from linslam import read_g2o, solve
        from linslam.stress import resample_measurements, with_heading_sigma
        from linslam.synthetic import SyntheticGraph

        graph = read_g2o(path)
        truth = solve(graph, refine="gauss-newton").poses
        info = with_heading_sigma(graph.information, sigma)
        rng = np.random.default_rng([seed, round(1000 * sigma)])
        return SyntheticGraph(resample_measurements(graph, truth, rng, info), truth)

    return build


def _progress(message: str) -> None:
    print(f"benchmarks.stress: {message}", file=sys.stderr, flush=True)


@dataclass
class Row:
    case: Case
    seed: int
    nodes: int
    edges: int
    best: float = math.nan
    chi2: dict[str, float] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    notes: str = ""

    def ratio(self, method: str) -> float:
        return self.chi2.get(method, math.nan) / self.best


def run_case(case: Case, seed: int) -> Row:
    from linslam import chi2, solve
    from linslam.levenberg_marquardt import levenberg_marquardt
    from sim.harness import baselines

    sample = case.build(seed)
    graph = sample.graph
    row = Row(case, seed, graph.num_nodes, graph.num_edges)
    _progress(f"{case.name} seed {seed}: {graph.num_nodes} keyframes, {graph.num_edges} edges")
    start = time.perf_counter()
    solution = solve(graph, refine="gauss-newton")
    row.seconds["linslam"] = time.perf_counter() - start
    elapsed = 0.0
    for stage in solution.stages:
        elapsed += stage.seconds
        row.chi2[stage.name] = stage.chi2
        row.seconds[stage.name] = elapsed
    linear, polish = solution.stages[1], solution.stages[2]
    row.notes = (
        f"unwrap {linear.details.get('unwrapping')}; GN from {polish.details['start']}, "
        f"{polish.iterations} it, {polish.stop_reason}"
    )
    for key, run in (
        ("gtsam-lm-odometry", lambda: baselines.gtsam_lm_from_odometry(graph)),
        ("gtsam-lago", lambda: baselines.gtsam_lago(graph)),
    ):
        _progress(f"{case.name} seed {seed}: {key}")
        try:
            result = run()
        except RuntimeError as error:  # GTSAM's C++ exceptions
            _progress(f"{case.name}: {key} failed: {' '.join(str(error).split()[:12])}")
            continue
        row.chi2[key] = chi2(graph, result.poses)
        row.seconds[key] = result.seconds
    _progress(f"{case.name} seed {seed}: optimum (GTSAM LM from the truth, polished)")
    at_truth = baselines.gtsam_levenberg_marquardt(graph, sample.true_poses, name="lm-truth")
    polished, _ = levenberg_marquardt(graph, at_truth.poses, max_iterations=200)
    row.chi2["optimum"] = chi2(graph, polished)
    row.best = min(v for v in row.chi2.values() if math.isfinite(v))
    return row


METHODS = (
    ("seed", "seed"),
    ("linear", "linear"),
    ("gauss-newton", "gauss-newton"),
    ("gtsam-lm-odometry", "GTSAM LM from odometry"),
    ("gtsam-lago", "LAGO"),
)


def _cell(row: Row, key: str) -> str:
    ratio = row.ratio(key)
    if not math.isfinite(ratio):
        return "failed"
    return f"{ratio:.4f}" if ratio < 10 else f"{ratio:.4g}"


def markdown(rows: list[Row]) -> str:
    head = ["case", "seed", "N", "M", "best χ²"] + [title for _, title in METHODS]
    head += ["linear s", "GN s", "LM s", "how"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * 11) + "|"]
    for row in rows:
        cells = [row.case.name, str(row.seed), str(row.nodes), str(row.edges), f"{row.best:.6g}"]
        cells += [_cell(row, key) for key, _ in METHODS]
        cells += [f"{row.seconds.get(k, math.nan):.2f}" for k in ("linear", "gauss-newton")]
        cells += [f"{row.seconds.get('gtsam-lm-odometry', math.nan):.2f}", row.notes]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def verdicts(rows: list[Row]) -> list[str]:
    """One line per target, with the cases that miss it (and their ratio)."""

    def never_above_lm(r: Row) -> bool:
        return r.chi2["gauss-newton"] <= r.chi2.get("gtsam-lm-odometry", math.inf) * (1 + 1e-6)

    out = []
    for label, method, test in (
        (f"gauss-newton ≤ {TARGET_GN}x the best", "gauss-newton",
         lambda r: r.ratio("gauss-newton") <= TARGET_GN),
        (f"linear ≤ {TARGET_LINEAR}x the best", "linear",
         lambda r: r.ratio("linear") <= TARGET_LINEAR),
        (f"linear ≤ {AIM_LINEAR}x the best (aim)", "linear",
         lambda r: r.ratio("linear") <= AIM_LINEAR),
        ("gauss-newton ≤ GTSAM LM from odometry", "gauss-newton", never_above_lm),
    ):  # fmt: skip
        missed = [f"{r.case.name}/{r.seed} ({r.ratio(method):.4g})" for r in rows if not test(r)]
        out.append(f"{label}: {'MET' if not missed else 'NOT MET on ' + ', '.join(missed)}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", help="case names (default: all)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--large", action="store_true", help="add the 100k-keyframe case")
    parser.add_argument("--markdown", action="store_true", help="print a markdown table")
    args = parser.parse_args(argv)
    cases = _cases(args.large)
    if args.cases:
        known = {c.name for c in cases}
        unknown = sorted(set(args.cases) - known)
        if unknown:
            parser.error(f"unknown cases {unknown}; known: {sorted(known)}")
        cases = [c for c in cases if c.name in args.cases]
    rows = [run_case(case, seed) for case in cases for seed in args.seeds]
    if args.markdown:
        print(markdown(rows))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title="stress corpus: g2o χ² / best known optimum (same run)")
        for column in ["case", "seed", "N", "M", "best χ²"] + [t for _, t in METHODS] + ["how"]:
            table.add_column(column, justify="left" if column in ("case", "how") else "right")
        for row in rows:
            ratios = [_cell(row, k) for k, _ in METHODS]
            table.add_row(row.case.name, str(row.seed), str(row.nodes), str(row.edges),
                          f"{row.best:.6g}", *ratios, row.notes)  # fmt: skip
        Console(width=200).print(table)
    for line in verdicts(rows):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
