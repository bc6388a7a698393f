"""Online estimate with GPS: incremental (warm-started PCG) against a batch solve per keyframe.

    .venv/bin/python -m benchmarks.online_gps [--keyframes 300 1000] [--fix-every 5]

A synthetic graph (`linslam.synthetic`, loops on a quarter of the keyframes) is streamed
keyframe by keyframe with a GPS fix (σ 0.5 m) every `--fix-every` keyframes. After every
keyframe the whole estimate is read back from `OnlineBackEnd` (incremental,
`linslam.online.gps`) and, in the same run, computed by `linslam.solve(graph so far,
gps=...)`, which is what the back-end did before. Reported: the time of each, their ratio,
the largest difference between the two estimates over the stream, and the incremental
stages' work.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, nargs="+", default=[300, 1000])
    parser.add_argument("--fix-every", type=int, default=5)
    args = parser.parse_args(argv)

    import pymap3d
    from rich.console import Console
    from rich.table import Table

    from linslam import SE2, solve
    from linslam.gps import GeodeticOrigin
    from linslam.online import OnlineBackEnd, stream_order
    from linslam.synthetic import synthetic_graph

    console = Console(width=160)
    table = Table(title="online estimate with GPS: incremental vs batch per keyframe (same run)")
    for column in ("N", "fixes", "incremental s", "batch s", "incremental/batch",
                   "max |online - batch| m", "work"):  # fmt: skip
        table.add_column(column, justify="right" if column != "work" else "left")
    origin = GeodeticOrigin(47.3769, 8.5417, 408.0)
    for n_keyframes in args.keyframes:
        sample = synthetic_graph(n_keyframes, seed=21, noise=True, max_loops=n_keyframes // 4)
        graph, truth = sample.graph, sample.true_poses
        fixes = np.arange(0, graph.num_nodes, args.fix_every)
        rng = np.random.default_rng(0)
        enu = truth[fixes, :2] + rng.normal(size=(len(fixes), 2)) * 0.5
        lat, lon, _ = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], 0.0, *vars(origin).values())
        odometry, arrivals = stream_order(graph)
        cov = graph.covariance()
        backend = OnlineBackEnd(gps_origin=origin)
        online_s = batch_s = difference = 0.0
        console.print(f"{n_keyframes} keyframes …")
        for n in range(graph.num_nodes):
            e = odometry[n]
            backend.add_keyframe(
                SE2() if n == 0 else SE2.from_array(graph.T_ik[e]), np.eye(3) if n == 0 else cov[e]
            )
            for e in arrivals[n]:
                backend.add_constraint(
                    int(graph.edge_i[e]), int(graph.edge_k[e]), SE2.from_array(graph.T_ik[e]),
                    cov[e],
                )  # fmt: skip
            for f in np.flatnonzero(fixes == n):
                backend.add_gps(n, lat[f], lon[f], 0.5)
            tic = time.perf_counter()
            online = backend.estimate()
            online_s += time.perf_counter() - tic
            gps = backend.gps_measurements()
            if gps is None or len(gps) < 2:
                continue
            tic = time.perf_counter()
            batch = solve(backend.graph(), gps=gps).poses
            batch_s += time.perf_counter() - tic
            difference = max(difference, float(np.abs(online[:, :2] - batch[:, :2]).max()))
        s = backend.gps_stats
        table.add_row(
            str(n_keyframes), str(len(fixes)), f"{online_s:.2f}", f"{batch_s:.2f}",
            f"{online_s / batch_s:.3f}", f"{difference:.1e}",
            f"{s.solves} PCG solves, {s.pcg_iterations} iterations, "
            f"{s.refactorisations} refactorisations",
        )  # fmt: skip
    console.print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
