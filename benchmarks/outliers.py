"""Outlier rejection (§5): false loop closures injected, caught, and what they do to the answer.

    .venv/bin/python -m benchmarks.outliers [--files intel manhattan] [--seeds 0 1 2]
        [--fraction 0.1] [--refine linear gauss-newton] [--box-m 3 | --box-m map] [--ablations]

For each shared data set (../shared/data, skipped when absent) and seed, `fraction` of the
file's loop-closure count is injected as false closures (`inject_false_loops`: random
non-consecutive pairs, translation uniform in a square of half-width `--box-m`, heading
uniform, information of a real closure), then `detect_outliers` runs. The table gives the
rejection scores and the χ² over the file's own edges (the injected ones excluded) of three
solves in the same run: the clean file, the spoiled file solved as is, and the spoiled file
solved on the admitted constraints only, with ratios to the clean run. Targets (issue 3):
recall ≥ 0.95, precision ≥ 0.9, χ² with rejection ≤ 1.2x the clean run's; without rejection
the injection must visibly hurt. The detection time is shown as a ratio to the clean linear
solve measured in the same run. `--ablations` adds a table of recall and precision with each
of the module's readings switched off in turn (odometry runs as hops, the extended search, the
noise calibration, the second pass).
"""

from __future__ import annotations

import argparse
import time

from benchmarks.shared_data import shared_files

FILES = ("intel", "manhattan")
TARGET_RECALL, TARGET_PRECISION, TARGET_CHI2_RATIO = 0.95, 0.9, 1.2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", nargs="+", default=list(FILES), help="data set stems")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--fraction", type=float, default=0.1, help="false / true closures")
    parser.add_argument("--refine", nargs="+", default=["linear", "gauss-newton"])
    parser.add_argument("--box-m", default="3", help="half-width in metres, or 'map'")
    parser.add_argument(
        "--ablations", action="store_true", help="also score the readings switched off, one by one"
    )
    args = parser.parse_args(argv)
    box = None if args.box_m == "map" else float(args.box_m)

    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from linslam import EdgeKind, chi2, read_g2o, solve
    from linslam.injection import inject_false_loops
    from linslam.outliers import admitted_graph, detect_outliers, evaluate_rejection

    box_text = "the map's half-extent" if box is None else f"±{box:g} m"
    table = Table(
        title=f"§5 outlier rejection: {args.fraction:.0%} of the loop closures injected as "
        f"false ones (translations within {box_text}); χ² over the file's own edges"
    )
    for column in ("file", "seed", "refine", "injected", "flagged", "TP", "FP", "recall",
                   "precision", "χ² clean", "χ² injected", "ratio", "χ² rejected", "ratio",
                   "detect / solve time"):  # fmt: skip
        table.add_column(column, justify="left" if column in ("file", "refine") else "right")
    failures: list[str] = []
    for stem, path in shared_files(args.files):
        graph = read_g2o(path)
        n_loops = int(np.sum(graph.kind == EdgeKind.LOOP))
        clean = {}
        start = time.perf_counter()
        clean["linear"] = chi2(graph, solve(graph, refine="linear").poses)
        t_solve = time.perf_counter() - start
        for refine in args.refine:
            if refine not in clean:
                clean[refine] = chi2(graph, solve(graph, refine=refine).poses)
        for seed in args.seeds:
            count = round(args.fraction * n_loops)
            spoiled, injected = inject_false_loops(graph, count, seed, translation_half_width_m=box)
            start = time.perf_counter()
            report = detect_outliers(spoiled)
            t_detect = time.perf_counter() - start
            scores = evaluate_rejection(report, injected)
            kept = admitted_graph(spoiled, report)
            for refine in args.refine:
                c_clean = clean[refine]
                c_spoiled = chi2(graph, solve(spoiled, refine=refine).poses)
                c_rejected = chi2(graph, solve(kept, refine=refine).poses)
                table.add_row(
                    stem,
                    str(seed),
                    refine,
                    str(scores["injected"]),
                    str(scores["flagged"]),
                    str(scores["true_positives"]),
                    str(scores["false_positives"]),
                    f"{scores['recall']:.3f}",
                    f"{scores['precision']:.3f}",
                    f"{c_clean:.4g}",
                    f"{c_spoiled:.4g}",
                    f"{c_spoiled / c_clean:.3g}x",
                    f"{c_rejected:.4g}",
                    f"{c_rejected / c_clean:.3f}x",
                    f"{t_detect / t_solve:.2f}",
                )
                if c_rejected / c_clean > TARGET_CHI2_RATIO:
                    failures.append(
                        f"{stem} seed {seed} {refine}: χ² ratio {c_rejected / c_clean:.3f}"
                    )
                if c_spoiled / c_clean <= TARGET_CHI2_RATIO:
                    failures.append(f"{stem} seed {seed} {refine}: injection did not hurt")
            if scores["recall"] < TARGET_RECALL or scores["precision"] < TARGET_PRECISION:
                failures.append(
                    f"{stem} seed {seed}: recall {scores['recall']:.3f}, "
                    f"precision {scores['precision']:.3f}"
                )
    console = Console(width=220)  # the table is wide; keep it whole in logs too
    console.print(table)
    if args.ablations:
        console.print(_ablation_table(args.files, args.seeds, args.fraction, box))
    if failures:
        console.print("targets missed: " + "; ".join(failures))
        return 1
    console.print(
        f"targets met: recall ≥ {TARGET_RECALL}, precision ≥ {TARGET_PRECISION}, "
        f"χ² with rejection ≤ {TARGET_CHI2_RATIO}x clean, injection without rejection hurts"
    )
    return 0


ABLATIONS = {
    "default": {},
    "hops are single constraints (no runs, no extended search)": {
        "max_run_keyframes": 1,
        "extended_max_hops": 0,
    },
    "no extended search": {"extended_max_hops": 0},
    "no noise calibration": {"calibrate_noise": False},
    "one pass": {"passes": 1},
}


def _ablation_table(files: list[str], seeds: list[int], fraction: float, box: float | None):
    """Recall and precision with each reading of the module switched off (detection only)."""
    import numpy as np
    from rich.table import Table

    from linslam import EdgeKind, read_g2o
    from linslam.injection import inject_false_loops
    from linslam.outliers import OutlierOptions, detect_outliers, evaluate_rejection

    table = Table(title=f"ablations: recall / precision, mean (min) over seeds {seeds}")
    table.add_column("variant")
    graphs = {}
    for stem, path in shared_files(files, say=lambda _: None):
        graphs[stem] = read_g2o(path)
        table.add_column(f"{stem} recall", justify="right")
        table.add_column(f"{stem} precision", justify="right")
    for name, update in ABLATIONS.items():
        options = OutlierOptions(**update)
        row = [name]
        for graph in graphs.values():
            count = round(fraction * int(np.sum(graph.kind == EdgeKind.LOOP)))
            recall, precision = [], []
            for seed in seeds:
                spoiled, injected = inject_false_loops(
                    graph, count, seed, translation_half_width_m=box
                )
                scores = evaluate_rejection(detect_outliers(spoiled, options), injected)
                recall.append(scores["recall"])
                precision.append(scores["precision"])
            row += [f"{np.mean(v):.3f} ({np.min(v):.3f})" for v in (recall, precision)]
        table.add_row(*row)
    return table


if __name__ == "__main__":
    raise SystemExit(main())
