"""Online back-end against GTSAM iSAM2, keyframe by keyframe, same run, with the issue's targets.

    .venv/bin/python -m benchmarks.online_stream [--files city10000 manhattan] [--limit N]
        [--max-extra 48 ...] [--lag-tolerance 0.05 ...] [--correction-max 8 ...]
        [--reweight-max-extra 3 ...] [--checkpoints K] [--repeat R] [--no-isam2]
        [--isotropic]

Both get the same stream (keyframes in order, each constraint as soon as both of its ends
exist). iSAM2 (GTSAM's default parameters: relinearisation threshold 0.1, skip 10): one
`update` per keyframe with its new factors, newest pose read back
(`sim.harness.baselines.gtsam_isam2_stream`). linslam: `linslam.online.stream_graph`, the whole
trajectory held after every keyframe (read back lazily: the poses that changed), refine
"linear", closures waiting within `defer_tolerance` between solves.

Targets (issue 3): total time <= 1/3 of iSAM2's, p99 <= iSAM2's, final χ² <= 1.6x the
reference optimum.

**Intermediate accuracy** (`--checkpoints K`, default 250): neither method's estimate after
keyframe k is the optimum of the graph so far. iSAM2 relinearises only variables that moved
more than its threshold; linslam's anisotropic position weights lag the headings, by as
much as raises the position objective by at most `lag_tolerance` (a bound the back-end
checks at every solve). After every K-th keyframe both whole estimates are scored by g2o χ² on
the graph so far, against that graph's optimum (linslam's Gauss-Newton batch solve, which
reaches the reference optima); "worst χ²/opt" is the largest ratio over the checkpoints, and
the row "batch linear" is the floor of the linear method itself (the exact linear solve of
each graph so far). Checkpoint work is left out of every time.

**Timing** (`--repeat R`, default 3): the first pass of every method is the checkpointed
one (checkpoint time excluded); further passes run without checkpoints. Passes of all
methods are interleaved, since the load of a shared machine drifts over minutes, and each
method is reported by its median pass; "work" shows the range over its passes.

Several `--max-extra` values compare the low-rank budget between factor rebuilds, several
`--lag-tolerance` values the allowed lag of the anisotropic weights, `--correction-max` and
`--reweight-max-extra` how lag is removed (`OnlineBackEnd`'s options of the same names); every
combination is one method. `--isotropic` streams the same graph with every translation
information made isotropic (what the anisotropic position stage costs). The linslam rows
also show the final estimate's largest difference to the batch solve (relative to the
extent).
"""

from __future__ import annotations

import argparse
import itertools
from functools import partial

import numpy as np

from benchmarks.shared_data import shared_files
from sim.harness.baselines import REFERENCE_CHI2_OPTIMA

FACTORIZATION = {"city10000": "cholesky", "manhattan": "qr"}


def first_keyframes(graph, limit: int | None):
    """The subgraph of the first `limit` keyframes (all of it when None)."""
    return graph if limit is None else graph.first_keyframes(limit)


def isotropic(graph):
    """The same graph with every translation information replaced by the multiple of the
    identity with its mean eigenvalue, and no translation-heading coupling: what the
    anisotropic position stage costs, on the same stream."""
    from linslam.graph import PoseGraph

    info = graph.information.copy()
    mean = 0.5 * (info[:, 0, 0] + info[:, 1, 1])
    info[:, :2, :] = info[:, :, :2] = 0.0
    info[:, 0, 0] = info[:, 1, 1] = mean
    return PoseGraph.from_edges(
        graph.node_ids, graph.edge_i, graph.edge_k, graph.T_ik, information=info, kind=graph.kind
    )


class Checkpoints:
    """χ² of whole intermediate estimates against the optimum of the graph so far."""

    def __init__(self, graph, every: int) -> None:
        self.graph = graph
        self.every = every
        self._optimum: dict[int, float] = {}
        self._linear: dict[int, float] = {}

    def subgraph(self, k: int):
        return self.graph.first_keyframes(k + 1)

    def optimum(self, k: int) -> float:
        from linslam import chi2, solve

        if k not in self._optimum:
            sub = self.subgraph(k)
            self._optimum[k] = chi2(sub, solve(sub, refine="gauss-newton").poses)
        return self._optimum[k]

    def ratio(self, k: int, poses) -> float:
        from linslam import chi2

        return chi2(self.subgraph(k), poses) / self.optimum(k)

    def recorder(self):
        """A `checkpoint` callback and the list of ratios it fills."""
        ratios: list[float] = []
        return (lambda k, poses: ratios.append(self.ratio(k, poses))), ratios

    def batch_linear_ratios(self) -> list[float]:
        from linslam import solve

        n = self.graph.num_nodes
        ks = range(self.every - 1, n, self.every)
        return [self.ratio(k, solve(self.subgraph(k), refine="linear").poses) for k in ks]


def median_pass(results):
    """The pass of median total time (its per-keyframe figures go with it)."""
    return sorted(results, key=lambda r: r.seconds)[len(results) // 2]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", nargs="+", default=["city10000", "manhattan"])
    parser.add_argument("--limit", type=int, default=None, help="stream only N keyframes")
    parser.add_argument("--max-extra", type=int, nargs="+", default=[48])
    parser.add_argument("--lag-tolerance", type=float, nargs="+", default=[None],
                        help="lag_tolerance values (default: the back-end's)")  # fmt: skip
    parser.add_argument("--correction-max", type=int, nargs="+", default=[None],
                        help="correction_max values (default: the back-end's)")  # fmt: skip
    parser.add_argument("--reweight-max-extra", type=int, nargs="+", default=[None],
                        help="reweight_max_extra values (default: the back-end's)")  # fmt: skip
    parser.add_argument("--checkpoints", type=int, default=250,
                        help="score whole estimates every K keyframes (0: off)")  # fmt: skip
    parser.add_argument("--repeat", type=int, default=3,
                        help="timing passes per method, interleaved; median reported")  # fmt: skip
    parser.add_argument("--no-isam2", action="store_true", help="skip iSAM2 (no ratios)")
    parser.add_argument("--isotropic", action="store_true",
                        help="make every translation information isotropic first")  # fmt: skip
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    from linslam import chi2, read_g2o, solve
    from linslam.online import stream_graph

    console = Console(width=220)
    table = Table(title="keyframe-by-keyframe stream: linslam online vs GTSAM iSAM2 (same run)")
    columns = ("file", "method", "N", "median ms", "p99 ms", "max ms", "total s", "χ²",
               "χ²/opt", "worst χ²/opt so far", "total/iSAM2", "p99/iSAM2", "vs batch",
               "work")  # fmt: skip
    for column in columns:
        left = column in ("file", "method", "work")
        table.add_column(column, justify="left" if left else "right")

    def worst(ratios: list[float]) -> str:
        return f"{max(ratios):.3f}" if ratios else ""

    def spread(results) -> str:
        seconds = sorted(r.seconds for r in results)
        return f"passes {seconds[0]:.2f}-{seconds[-1]:.2f} s" if len(seconds) > 1 else ""

    for stem, path in shared_files(args.files, say=console.print):
        graph = first_keyframes(read_g2o(path), args.limit)
        if args.isotropic:
            graph = isotropic(graph)
        reference = args.limit is None and not args.isotropic
        optimum = REFERENCE_CHI2_OPTIMA.get(stem) if reference else None
        checkpoints = Checkpoints(graph, args.checkpoints)
        every = args.checkpoints

        # name -> run(checkpoint=..., checkpoint_every=...) -> a stream result
        methods = {}
        if not args.no_isam2:
            from sim.harness.baselines import gtsam_isam2_stream

            factorization = FACTORIZATION.get(stem, "auto")
            methods["iSAM2"] = partial(gtsam_isam2_stream, graph, factorization=factorization)
        grid = itertools.product(
            args.max_extra, args.lag_tolerance, args.correction_max, args.reweight_max_extra
        )
        for max_extra, tolerance, correction_max, reweight_max_extra in grid:
            options, label = {"max_extra": max_extra}, [f"{max_extra}"]
            chosen = (
                ("lag_tolerance", tolerance, "lag"),
                ("correction_max", correction_max, "corrections"),
                ("reweight_max_extra", reweight_max_extra, "reweight"),
            )
            for key, value, name in chosen:
                if value is not None:
                    options[key] = value
                    label.append(f"{name} {value:g}")
            methods[", ".join(label)] = partial(stream_graph, graph, refine="linear", **options)

        # Accuracy: one pass with checkpoints. Timing: `--repeat` passes, methods interleaved
        # (the machine's load drifts over minutes), each reported by its median-time pass.
        worst_ratio, passes = {}, {name: [] for name in methods}
        for name, run in methods.items():
            console.print(f"{stem}: {name}, {graph.num_nodes} keyframes, checkpoints …")
            record, ratios = checkpoints.recorder()
            passes[name].append(run(checkpoint=record, checkpoint_every=every))
            worst_ratio[name] = worst(ratios)
        for round_ in range(1, args.repeat):
            for name, run in methods.items():
                console.print(f"{stem}: {name}, timing pass {round_ + 1}/{args.repeat} …")
                passes[name].append(run())
        timed = {name: median_pass(p) for name, p in passes.items()}

        isam = timed.get("iSAM2")
        if isam is not None:
            value = chi2(graph, isam.poses)
            table.add_row(
                stem, f"GTSAM iSAM2 ({isam.factorization})", str(graph.num_nodes),
                f"{isam.median_ms:.3f}", f"{isam.p99_ms:.2f}", f"{isam.max_ms:.1f}",
                f"{isam.seconds:.2f}", f"{value:.6g}",
                f"{value / optimum:.3f}" if optimum else "", worst_ratio["iSAM2"], "1", "1",
                "", spread(passes["iSAM2"]),
            )  # fmt: skip
        batch = solve(graph, refine="linear").poses
        if every > 0:
            table.add_row(
                stem, "batch linear (each graph so far)", str(graph.num_nodes), "", "", "", "",
                f"{chi2(graph, batch):.6g}",
                f"{chi2(graph, batch) / optimum:.3f}" if optimum else "",
                worst(checkpoints.batch_linear_ratios()), "", "", "", "",
            )  # fmt: skip
        extent = np.ptp(batch[:, :2], axis=0).max()
        for name, result in timed.items():
            if name == "iSAM2":
                continue
            difference = np.abs(result.poses[:, :2] - batch[:, :2]).max() / extent
            s = result.stats
            work = (
                f"{spread(passes[name])}; {s.solves} solves, {s.propagations} propagations, "
                f"rebuilds {s.heading_rebuilds}+{s.position_rebuilds}, reweights "
                f"{s.position_reweights}, PCG {s.pcg_iterations}"
            )
            table.add_row(
                stem, f"linslam online ({name})", str(graph.num_nodes),
                f"{result.median_ms:.3f}", f"{result.p99_ms:.2f}", f"{result.max_ms:.1f}",
                f"{result.seconds:.2f}", f"{result.chi2:.6g}",
                f"{result.chi2 / optimum:.3f}" if optimum else "", worst_ratio[name],
                f"{result.seconds / isam.seconds:.3f}" if isam else "",
                f"{result.p99_ms / isam.p99_ms:.3f}" if isam else "",
                f"{difference:.1e}", work,
            )  # fmt: skip
    console.print(table)
    console.print(
        "targets: total/iSAM2 <= 0.333, p99/iSAM2 <= 1, χ²/opt <= 1.6; "
        "intermediate estimates scored every "
        + (f"{args.checkpoints} keyframes" if args.checkpoints else "- (off)")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
