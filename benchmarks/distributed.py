"""The seed's distributed iteration (appendix) against the direct solve, same system, same run.

    .venv/bin/python -m benchmarks.distributed [--sizes 20 80 200] [--files intel]
        [--methods seed jacobi momentum] [--max-iterations 300000] [--tol 1e-8]

For each noisy synthetic graph (`synthetic_graph(n, seed=0, noise=True)`) and each shared data
set (../shared/data, skipped when absent) the similarity system is built once; `solve_shape`
(sparse Cholesky) is timed (median of 5, after a warm-up) and every distributed method runs
once. The table gives rounds, neighbour exchanges, seconds, the time ratio against the direct
solve, the relative difference to the direct solution, and, where the system is small enough
for a dense eigen-decomposition, the condition numbers of the normal matrix H (which governs
"seed": ~κ rounds) and of the Jacobi-scaled M⁻¹H ("jacobi"; "momentum" needs ~√κ). The full
default run takes several minutes: the seed and Jacobi forms run to the round cap.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from benchmarks.shared_data import shared_files

DENSE_LIMIT = 800  # unknowns up to which κ is computed densely


def _condition_numbers(system) -> tuple[float, float] | None:
    """κ(H) and κ(M⁻¹H) of the free unknowns, or None when too large for a dense solve."""
    from linslam.distributed import NodeNetwork

    net = NodeNetwork(system)
    if net.free.sum() > DENSE_LIMIT:
        return None
    B = net.B[:, net.free].toarray()
    H = B.conj().T @ B
    G = net.num_groups
    M_inv = np.zeros((2 * G, 2 * G), complex)
    for g in range(G):
        M_inv[2 * g : 2 * g + 2, 2 * g : 2 * g + 2] = net._M_inv[g]
    M_inv = M_inv[np.ix_(net.free, net.free)]
    plain = np.linalg.eigvalsh(H)
    scaled = np.linalg.eigvals(M_inv @ H).real
    return float(plain[-1] / plain[0]), float(scaled.max() / scaled.min())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[20, 80, 200, 500])
    parser.add_argument("--files", nargs="*", default=["intel"], help="data set stems")
    parser.add_argument("--methods", nargs="+", default=["seed", "jacobi", "momentum"])
    parser.add_argument("--max-iterations", type=int, default=300_000)
    parser.add_argument("--tol", type=float, default=1e-8, help="estimated relative error")
    args = parser.parse_args(argv)

    from rich.console import Console
    from rich.table import Table

    from linslam import read_g2o
    from linslam.distributed import solve_shape_distributed
    from linslam.similarity import build_similarity_system, solve_shape
    from linslam.structure import grow_spanning_tree, merge_coincident
    from linslam.synthetic import synthetic_graph

    cases = [(f"synthetic n={n}", synthetic_graph(n, seed=0, noise=True).graph) for n in args.sizes]
    for stem, path in shared_files(args.files):
        cases.append((stem, read_g2o(path)))

    table = Table(
        title=f"distributed iteration vs direct solve_shape (tol {args.tol:g} on the estimated "
        f"relative error, at most {args.max_iterations} rounds)"
    )
    for column in ("graph", "sets G", "rows", "κ(H)", "κ(M⁻¹H)", "method", "rounds", "exchanges",
                   "converged", "est. err", "rel. diff", "seconds", "direct s",
                   "time / direct"):  # fmt: skip
        table.add_column(column, justify="left" if column in ("graph", "method") else "right")
    for name, graph in cases:
        reduced = merge_coincident(graph, grow_spanning_tree(graph))
        system = build_similarity_system(reduced, graph.node_ids)
        solve_shape(system)  # warm-up: the first call also imports the sparse back-end
        direct_times = []
        for _ in range(5):
            start = time.perf_counter()
            phi = solve_shape(system)
            direct_times.append(time.perf_counter() - start)
        direct = statistics.median(direct_times)
        kappa = _condition_numbers(system)
        for method in args.methods:
            result = solve_shape_distributed(
                system, tol=args.tol, method=method, max_iterations=args.max_iterations
            )
            difference = np.linalg.norm(result.phi - phi) / np.linalg.norm(phi)
            table.add_row(
                name,
                str(system.num_groups),
                str(system.L.shape[0]),
                "—" if kappa is None else f"{kappa[0]:.2g}",
                "—" if kappa is None else f"{kappa[1]:.2g}",
                method,
                str(result.iterations),
                str(result.message_rounds),
                "yes" if result.converged else "no",
                f"{result.estimated_error:.1e}",
                f"{difference:.1e}",
                f"{result.seconds:.2f}",
                f"{direct:.4f}",
                f"{result.seconds / direct:.0f}",
            )
            print(f"done {name} {method}: {result.iterations} rounds", flush=True)
    Console(width=200).print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
