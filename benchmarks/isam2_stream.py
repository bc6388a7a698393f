"""Online speed: GTSAM iSAM2 fed keyframe by keyframe, and linslam's online back-end, same run.

    .venv/bin/python -m benchmarks.isam2_stream [--files city10000 manhattan] [--limit N]

Both receive the same stream: keyframes in order, each constraint as soon as both of its ends
exist, an estimate read back after every keyframe (`sim.baselines.gtsam_isam2_stream`). The
table gives per-keyframe time (median, p99, max, ms), total seconds and the final g2o χ²; the
linslam rows add the ratios to iSAM2's total and p99. iSAM2 uses Cholesky on city10000 and QR
on manhattan (Cholesky reports an indeterminate system there at keyframe 727).

Reference figures on this machine (colleague's run, quiet machine): city10000 median 3.6 ms,
p99 27 ms, total 59 s; manhattan (QR) median 0.23 ms, total 7.7 s. Slow: about a minute for
city10000; `--limit` streams only the first N keyframes (the subgraph they span).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
FACTORIZATION = {"city10000": "cholesky", "manhattan": "qr"}


def _first_keyframes(graph, limit: int | None):
    """The subgraph of the first `limit` keyframes (all of it when None)."""
    if limit is None or limit >= graph.num_nodes:
        return graph
    from linslam.graph import PoseGraph

    keep = (graph.edge_i < limit) & (graph.edge_k < limit)
    ids = graph.node_ids
    return PoseGraph.from_edges(
        ids[:limit],
        ids[graph.edge_i[keep]],
        ids[graph.edge_k[keep]],
        graph.T_ik[keep],
        information=graph.information[keep],
        kind=graph.kind[keep],
    )


def _stream_linslam_online(graph) -> tuple[np.ndarray, np.ndarray, float] | str:
    """Feed linslam's `OnlineBackEnd` the same stream; (poses, per-keyframe ms, s) or why not.

    Uses `linslam.online.stream_graph` (the online module's own driver: `add_keyframe` with
    the odometry, the keyframe's other constraints, then `estimate()`, timed per keyframe).
    """
    try:
        from linslam.online import stream_graph
    except ImportError as error:
        return f"skipped, linslam.online.stream_graph is not available yet ({error})"
    try:
        result = stream_graph(graph, refine="linear")
    except Exception as error:  # a bug in the online back-end must not hide iSAM2's figures
        return f"FAILED with {type(error).__name__}: {error}"
    return result.poses, result.update_ms, result.seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", nargs="+", default=["city10000", "manhattan"])
    parser.add_argument("--limit", type=int, default=None, help="stream only N keyframes")
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    from linslam import chi2, read_g2o
    from sim.baselines import gtsam_isam2_stream

    console = Console(width=160)  # a log file is not a terminal: never truncate the table
    table = Table(title="keyframe-by-keyframe stream: GTSAM iSAM2 vs linslam online")
    for column in ("file", "method", "N", "median ms", "p99 ms", "max ms", "total s", "χ²",
                   "total / iSAM2", "p99 / iSAM2"):  # fmt: skip
        table.add_column(column, justify="left" if column in ("file", "method") else "right")
    notes = []
    for stem in args.files:
        path = DATA / f"{stem}.g2o"
        if not path.exists():
            notes.append(f"skip {stem}: {path} is absent")
            continue
        graph = _first_keyframes(read_g2o(path), args.limit)
        factorization = FACTORIZATION.get(stem, "auto")
        console.print(
            f"{stem}: iSAM2 ({factorization}), {graph.num_nodes} keyframes …", style="dim"
        )
        isam = gtsam_isam2_stream(graph, factorization=factorization)
        method = f"GTSAM iSAM2 ({isam.factorization}{', restarted' if isam.restarted else ''})"
        table.add_row(
            stem, method, str(graph.num_nodes), f"{isam.median_ms:.3f}", f"{isam.p99_ms:.2f}",
            f"{isam.max_ms:.1f}", f"{isam.seconds:.2f}", f"{chi2(graph, isam.poses):.6g}", "1", "1",
        )  # fmt: skip
        console.print(f"{stem}: linslam online …", style="dim")
        online = _stream_linslam_online(graph)
        if isinstance(online, str):
            notes.append(f"linslam online on {stem}: {online}")
            continue
        poses, update_ms, seconds = online
        p99 = float(np.percentile(update_ms, 99))
        table.add_row(
            stem, "linslam online", str(graph.num_nodes), f"{np.median(update_ms):.3f}",
            f"{p99:.2f}", f"{update_ms.max():.1f}", f"{seconds:.2f}",
            f"{chi2(graph, poses):.6g}", f"{seconds / isam.seconds:.3f}",
            f"{p99 / isam.p99_ms:.3f}",
        )  # fmt: skip
    console.print(table)
    for note in notes:
        console.print(note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
