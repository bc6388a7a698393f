"""Scale: every stage on 10^3 … 10^6 keyframes of every synthetic family, beside GTSAM.

    .venv/bin/python -m benchmarks.scale [--families grid spread default]
        [--sizes 1000 10000 100000 1000000] [--limit-s 600] [--gn-max 100000]
        [--online-max 100000] [--distributed-max 100000] [--stream-limit-s 600]
        [--distributed-s 60] [--methods ...] [--out docs/scale] [--merge]

For every family (`linslam.synthetic.world_graph`, seed 0, noisy) and size, each method
runs in its own subprocess on the same seeded graph (so peak memory is its own, and a
method that runs past `--limit-s` seconds or out of memory is stopped without stopping the
rest). Seconds under `REPEAT_BELOW_S` are the median of `REPEATS` runs (linslam, GTSAM LM).

- linslam `solve(refine="linear")`: seconds and χ² of the seed and linear stages, peak RSS,
  nnz(L) and seconds of every factorisation (`linslam.sparse.recorded_factorizations`; the
  time spent counting nnz(L) is subtracted from the stages); and in a run of its own (so a
  slow polish never costs the linear figures) `refine="gauss-newton"` up to `--gn-max`;
- GTSAM LM from chained odometry (optimisation seconds, χ², RSS);
- the online stream (`linslam.online.stream_graph`) and GTSAM iSAM2 on the same stream, up
  to `--online-max` keyframes: total seconds, median / p99 / max ms per keyframe;
- the appendix's distributed iteration ("momentum") on the seed's system, up to
  `--distributed-max` keyframes, rounds capped to about `--distributed-s` seconds: rounds,
  seconds, converged, relative difference to the direct solve.

A method is not tried on a larger size once it ran past its limit on a smaller one, or
when even linear growth from the last size would take it past the limit.
Writes `OUT.json` (every figure) and `OUT.png` (seconds against keyframes, log-log, one
panel per family), and prints the table with the fitted exponents
`log(t2/t1) / log(N2/N1)` between sizes. Peak RSS is sampled every 20 ms (psutil).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

FAMILIES = ("grid", "spread", "default")
SIZES = (1000, 10_000, 100_000, 1_000_000)
#: Methods in the order they run for each graph.
METHODS = ("linslam", "gauss_newton", "gtsam_lm", "online", "isam2", "distributed")
CURVE_LABELS = (
    ("gtsam_lm", "GTSAM LM"),
    ("online", "linslam online stream"),
    ("isam2", "GTSAM iSAM2 stream"),
    ("distributed", "distributed (momentum)"),
)
#: Runs under this many seconds are repeated and their median kept (linslam, GTSAM LM):
#: at 10^3 keyframes one sample varied 2-3x with the load of a shared machine.
REPEAT_BELOW_S, REPEATS = 5.0, 5
#: The targets of issue #15 on the grid family.
TARGET_LINEAR_S, TARGET_LINEAR_GB, TARGET_EXPONENT, TARGET_LM_RATIO = 60.0, 8.0, 1.3, 0.2


class _PeakMemory:
    """Samples this process's RSS in a thread; `mark()` starts a new span's peak."""

    def __init__(self, every_s: float = 0.02):
        import psutil

        self._process = psutil.Process()
        self._every = every_s
        self._peaks = [self._process.memory_info().rss]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._every):
            self._peaks[-1] = max(self._peaks[-1], self._process.memory_info().rss)

    def mark(self) -> None:
        rss = self._process.memory_info().rss
        self._peaks[-1] = max(self._peaks[-1], rss)
        self._peaks.append(rss)

    def stop(self) -> list[float]:
        self._stop.set()
        self._thread.join()
        self._peaks[-1] = max(self._peaks[-1], self._process.memory_info().rss)
        return [p / 1e9 for p in self._peaks]


def _run_case(family: str, size: int, method: str, limit_s: float) -> dict:
    """One method on one graph, in this (child) process: the figures as a dict."""
    import numpy as np

    from linslam import chi2
    from linslam.synthetic import world_graph

    _warm_up(method)
    start = time.perf_counter()
    graph = world_graph(family, size, seed=0, noise=True).graph  # type: ignore[arg-type]
    out: dict = {"keyframes": graph.num_nodes, "constraints": graph.num_edges}
    out["generate_s"] = time.perf_counter() - start
    memory = _PeakMemory()
    if method in ("linslam", "gauss_newton"):
        from linslam import solve
        from linslam.sparse import recorded_factorizations

        refine = "linear" if method == "linslam" else "gauss-newton"
        with recorded_factorizations() as records:
            solution = solve(graph, refine=refine)
        peaks = memory.stop()
        counting = {"similarity": 0.0, "linear": 0.0, "gauss-newton": 0.0}
        for r in records:
            stage = (
                "gauss-newton" if r.what in ("Gauss-Newton", "Levenberg-Marquardt")
                else "similarity" if r.what.startswith("similarity") else "linear"
            )  # fmt: skip
            counting[stage] += r.counting_seconds
        counting["seed"] = counting.pop("similarity")
        out["stages"] = {
            s.name: {"seconds": s.seconds - counting.get(s.name, 0.0), "chi2": s.chi2}
            for s in solution.stages
        }
        if sum(st["seconds"] for st in out["stages"].values()) < REPEAT_BELOW_S:
            # Small graphs: the seconds are the median of plain runs (no counting factor
            # disturbing the caches, no single noisy sample on a shared machine).
            runs = [solve(graph, refine=refine).stages for _ in range(REPEATS)]
            for index, name in enumerate(out["stages"]):
                seconds = [stages[index].seconds for stages in runs]
                out["stages"][name]["seconds"] = float(np.median(seconds))
            out["runs"] = REPEATS
        out["peak_rss_gb"] = max(peaks)
        out["factorizations"] = [
            {
                "what": r.what, "size": r.size, "nnz_lower": r.nnz_lower,
                "nnz_factor": r.nnz_factor, "ordering": r.ordering,
                "analysis_s": r.analysis_seconds, "numeric_s": r.numeric_seconds,
            }
            for r in records
        ]  # fmt: skip
    elif method == "gtsam_lm":
        from sim.harness.baselines import gtsam_lm_from_odometry

        result = gtsam_lm_from_odometry(graph)
        out.update(seconds=result.seconds, build_s=result.build_seconds)
        if result.seconds < REPEAT_BELOW_S:  # as for linslam: the median of plain runs
            runs = [result] + [gtsam_lm_from_odometry(graph) for _ in range(REPEATS - 1)]
            out.update(
                seconds=float(np.median([r.seconds for r in runs])),
                build_s=float(np.median([r.build_seconds for r in runs])),
                runs=REPEATS,
            )
        out["chi2"] = chi2(graph, result.poses)
        out["peak_rss_gb"] = max(memory.stop())
    elif method in ("online", "isam2"):
        if method == "online":
            from linslam.online import stream_graph

            result = stream_graph(graph, refine="linear")
            final = result.poses
            out.update(
                solves=result.stats.solves, deferred=result.stats.deferred,
                max_defer_bound=result.stats.max_defer_bound,
                joint_corrections=result.stats.joint_corrections,
                heading_rebuilds=result.stats.heading_rebuilds,
            )  # fmt: skip
        else:
            from sim.harness.baselines import gtsam_isam2_stream

            result = gtsam_isam2_stream(graph)
            final = result.poses
        ms = np.asarray(result.update_ms)
        out.update(
            seconds=result.seconds, median_ms=float(np.median(ms)),
            p99_ms=float(np.percentile(ms, 99)), max_ms=float(ms.max()),
            chi2=chi2(graph, final),
        )  # fmt: skip
        out["peak_rss_gb"] = max(memory.stop())
    elif method == "distributed":
        from linslam.distributed import solve_shape_distributed
        from linslam.similarity import build_similarity_system, solve_shape
        from linslam.structure import grow_spanning_tree, merge_coincident

        reduced = merge_coincident(graph, grow_spanning_tree(graph))
        system = build_similarity_system(reduced, graph.node_ids)
        tic = time.perf_counter()
        direct = solve_shape(system)
        out["direct_s"] = time.perf_counter() - tic
        # Rounds capped so the run stays within the limit: the last size's rate says how many.
        result = solve_shape_distributed(
            system, tol=1e-8, method="momentum", max_iterations=_rounds_within(limit_s, size)
        )
        out.update(
            seconds=result.seconds, iterations=result.iterations,
            message_rounds=result.message_rounds, converged=result.converged,
            relative_difference=float(
                np.abs(result.phi - direct).max() / np.abs(direct).max()
            ),
        )  # fmt: skip
        out["peak_rss_gb"] = max(memory.stop())
    return out


def _warm_up(method: str) -> None:
    """Run the method once on a tiny graph, so no measured run pays for imports."""
    from linslam.synthetic import world_graph

    tiny = world_graph("grid", 200, seed=1).graph
    if method in ("linslam", "gauss_newton", "distributed"):
        from linslam import solve

        solve(tiny, refine="gauss-newton")
    elif method == "gtsam_lm":
        from sim.harness.baselines import gtsam_lm_from_odometry

        gtsam_lm_from_odometry(tiny)
    elif method == "online":
        from linslam.online import stream_graph

        stream_graph(tiny)
    elif method == "isam2":
        from sim.harness.baselines import gtsam_isam2_stream

        gtsam_isam2_stream(tiny)


def _rounds_within(limit_s: float, size: int) -> int:
    """Momentum iterations that fit in about the limit: ~0.2 µs per set per iteration,
    measured on grid graphs of 10^3 keyframes (the iteration is sparse products)."""
    return max(100, int(limit_s / (2e-7 * size)))


def _child(argv: list[str]) -> int:
    family, size, method, limit = argv
    try:
        result = _run_case(family, int(size), method, float(limit))
    except MemoryError:
        result = {"error": "out of memory"}
    except Exception as error:  # a failure is a figure of the run, not the end of it
        result = {"error": f"{type(error).__name__}: {error}"}
    print("RESULT " + json.dumps(result), flush=True)
    return 0


def _spawn(family: str, size: int, method: str, limit_s: float) -> dict:
    command = [sys.executable, "-m", "benchmarks.scale", "--child", family, str(size), method,
               str(limit_s)]  # fmt: skip
    start = time.perf_counter()
    try:
        done = subprocess.run(
            command, capture_output=True, text=True, timeout=limit_s + 120, check=False
        )  # the margin covers generating the graph
    except subprocess.TimeoutExpired:
        return {"error": f"stopped after {limit_s:.0f} s", "timeout": True}
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    if not lines:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        killed = done.returncode < 0
        return {"error": "killed (out of memory?)" if killed else tail}
    result = json.loads(lines[-1][len("RESULT ") :])
    result["wall_s"] = time.perf_counter() - start
    seconds = _seconds(method, result)
    if seconds is not None and seconds > limit_s:
        result["timeout"] = True
    return result


def _seconds(method: str, result: dict) -> float | None:
    """The time plotted and fitted for a method (linslam: its `linear` stage total)."""
    if "error" in result:
        return None
    if method == "linslam":
        stages = result["stages"]
        return stages["seed"]["seconds"] + stages.get("linear", {"seconds": 0.0})["seconds"]
    if method == "gauss_newton":
        return result["stages"]["gauss-newton"]["seconds"]
    return result.get("seconds")


def exponent(n1: int, t1: float | None, n2: int, t2: float | None) -> float | None:
    """The power `a` of `t ∝ N^a` through two measurements."""
    if t1 is None or t2 is None or t1 <= 0 or t2 <= 0:
        return None
    return math.log(t2 / t1) / math.log(n2 / n1)


def _series(results: dict, family: str) -> dict[str, dict[int, float]]:
    """Seconds per curve and size: the linslam stages one by one, and the other methods."""
    curves: dict[str, dict[int, float]] = {}
    for size_key, by_method in results[family].items():
        n = int(size_key)
        linslam = by_method.get("linslam", {})
        for stage, figures in linslam.get("stages", {}).items():
            curves.setdefault(f"linslam {stage} stage", {})[n] = figures["seconds"]
        gn = by_method.get("gauss_newton", {})
        if "stages" in gn:
            curves.setdefault("linslam gauss-newton stage", {})[n] = _seconds("gauss_newton", gn)
        if "stages" in linslam:
            curves.setdefault("linslam refine=linear (seed + linear)", {})[n] = _seconds(
                "linslam", linslam
            )
        for method, label in CURVE_LABELS:
            seconds = _seconds(method, by_method.get(method, {"error": ""}))
            if seconds is not None and not by_method[method].get("timeout"):
                curves.setdefault(label, {})[n] = seconds
    return curves


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = list(results)
    fig, axes = plt.subplots(1, len(families), figsize=(6 * len(families), 5), squeeze=False)
    for ax, family in zip(axes[0], families, strict=True):
        for label, points in sorted(_series(results, family).items()):
            sizes = sorted(points)
            style = "--" if "GTSAM" in label else "-"
            ax.loglog(sizes, [points[n] for n in sizes], style, marker="o", label=label)
        ax.set_title(f"{family} world")
        ax.set_xlabel("keyframes")
        ax.set_ylabel("seconds")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)


def _table(results: dict) -> list[str]:
    """Markdown rows: one per family and size."""
    header = (
        "| family | keyframes | constraints | seed s | linear s | refine=linear s (exp.) | "
        "peak RSS GB | nnz(L) seed / heading / position | GN s | GTSAM LM s | linear / LM | "
        "χ² linear / LM / GN | online s (p99 ms) | iSAM2 s (p99 ms) | distributed rounds, s |"
    )
    rows = [header, "|" + "---|" * (header.count("|") - 1)]
    for family in results:
        previous: tuple[int, float | None] | None = None
        for size_key, m in results[family].items():
            n = int(size_key)
            lin = m.get("linslam", {})
            if "stages" not in lin:
                rows.append(f"| {family} | {n:,} | | {lin.get('error', '–')} |" + " |" * 11)
                continue
            st = lin["stages"]
            total = _seconds("linslam", lin)
            exp = "" if previous is None else exponent(previous[0], previous[1], n, total)
            exp_text = "" if exp in ("", None) else f" (N^{exp:.2f})"
            previous = (n, total)
            nnz = {f["what"]: f["nnz_factor"] for f in lin["factorizations"]}
            nnz_text = " / ".join(
                f"{nnz[w] / 1e6:.2f}M" if w in nnz else "–"
                for w in ("similarity (seed §2)", "heading", "position")
            )
            lm = m.get("gtsam_lm", {})
            lm_s = _seconds("gtsam_lm", lm) if not lm.get("timeout") else None
            lm_text = f"{lm_s:.2f}" if lm_s is not None else lm.get("error", "–")
            ratio = f"{total / lm_s:.3f}" if lm_s else "–"
            gn_run = m.get("gauss_newton", {})
            gn = gn_run.get("stages", {}).get("gauss-newton")
            chis = [st.get("linear", {}).get("chi2"), lm.get("chi2"), gn and gn["chi2"]]
            chi_text = " / ".join("–" if c is None else f"{c:.4g}" for c in chis)

            def stream(method: str, m=m) -> str:
                r = m.get(method)
                if r is None:
                    return "–"
                if "error" in r or r.get("timeout"):
                    return r.get("error", "stopped")
                return f"{r['seconds']:.2f} ({r['p99_ms']:.1f})"

            d = m.get("distributed")
            if d is None:
                d_text = "–"
            elif "error" in d:
                d_text = d["error"]
            else:
                status = "" if d["converged"] else ", not converged"
                d_text = f"{d['iterations']:,}, {d['seconds']:.1f}{status}"
            linear_s = st.get("linear", {}).get("seconds", float("nan"))
            gn_text = gn_run.get("error", "–") if gn is None else f"{gn['seconds']:.2f}"
            rows.append(
                f"| {family} | {n:,} | {lin['constraints']:,} | {st['seed']['seconds']:.3f} | "
                f"{linear_s:.3f} | {total:.3f}{exp_text} | "
                f"{lin['peak_rss_gb']:.2f} | {nnz_text} | "
                f"{gn_text} | {lm_text} | {ratio} | "
                f"{chi_text} | {stream('online')} | {stream('isam2')} | {d_text} |"
            )
    return rows


def _stream_table(results: dict) -> list[str]:
    """Markdown rows of the online stream against iSAM2 (same run): one per family and size,
    with the exponent of the stream's total between consecutive sizes."""
    header = (
        "| family | keyframes | online s (exp.) | median / p99 / max ms | solves | "
        "iSAM2 s | iSAM2 median / p99 / max ms | online / iSAM2 total | p99 ratio |"
    )
    rows = [header, "|" + "---|" * (header.count("|") - 1)]
    for family in results:
        previous = None
        for size_key, m in results[family].items():
            n = int(size_key)
            on, isam = m.get("online"), m.get("isam2")
            if on is None and isam is None:
                continue

            def figures(r) -> tuple[str, str, float | None]:
                if r is None:
                    return "–", "–", None
                if "error" in r or r.get("timeout"):
                    return r.get("error", "stopped"), "", None
                per = f"{r['median_ms']:.3f} / {r['p99_ms']:.2f} / {r['max_ms']:.1f}"
                return f"{r['seconds']:.2f}", per, r["seconds"]

            on_s, on_per, on_total = figures(on)
            is_s, is_per, is_total = figures(isam)
            exp = "" if previous is None or on_total is None else exponent(*previous, n, on_total)
            if on_total is not None:
                on_s += "" if exp in ("", None) else f" (N^{exp:.2f})"
                previous = (n, on_total)
            ratio = f"{on_total / is_total:.3f}" if on_total and is_total else "–"
            p99 = f"{on['p99_ms'] / isam['p99_ms']:.3f}" if on_total and is_total else "–"
            solves = str(on.get("solves", "")) if on_total else ""
            rows.append(
                f"| {family} | {n:,} | {on_s} | {on_per} | {solves} | {is_s} | {is_per} | "
                f"{ratio} | {p99} |"
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return _child(argv[1:])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", nargs="+", default=list(FAMILIES))
    parser.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    parser.add_argument("--limit-s", type=float, default=600.0, help="per method and graph")
    parser.add_argument("--stream-limit-s", type=float, default=600.0, help="online, iSAM2")
    parser.add_argument("--distributed-s", type=float, default=60.0, help="its round budget")
    parser.add_argument("--gn-max", type=int, default=100_000, help="Gauss-Newton up to N")
    parser.add_argument("--online-max", type=int, default=100_000, help="streams up to N")
    parser.add_argument("--distributed-max", type=int, default=100_000)
    parser.add_argument("--default-max", type=int, default=100_000, help="default world up to")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--out", type=Path, default=Path("docs/scale"))
    parser.add_argument(
        "--merge", action="store_true",
        help="start from OUT.json and replace only the figures of the methods run now",
    )  # fmt: skip
    args = parser.parse_args(argv)

    results: dict = {}
    if args.merge and args.out.with_suffix(".json").exists():
        results = json.loads(args.out.with_suffix(".json").read_text())
    for family in args.families:
        results.setdefault(family, {})
        stopped: set[str] = set()
        last_seconds: dict[str, tuple[int, float]] = {}
        for size in sorted(args.sizes):
            if family == "default" and size > args.default_max:
                continue
            by_method: dict = results[family].setdefault(str(size), {})
            for method in args.methods:
                if method in ("online", "isam2") and size > args.online_max:
                    continue
                if method == "distributed" and size > args.distributed_max:
                    continue
                if method in stopped:
                    by_method[method] = {"error": "not tried: past the limit at a smaller size"}
                    continue
                if method == "gauss_newton" and size > args.gn_max:
                    continue
                limit = {"online": args.stream_limit_s, "isam2": args.stream_limit_s,
                         "distributed": args.distributed_s}.get(method, args.limit_s)  # fmt: skip
                last = last_seconds.get(method)
                capped = method == "distributed"  # its rounds are capped to fit the limit
                if last is not None and not capped and last[1] * size / last[0] > limit:
                    # Even linear growth from the last size would pass the limit: skip it.
                    by_method[method] = {"error": f"not tried: > {limit:.0f} s predicted"}
                    stopped.add(method)
                    continue
                result = _spawn(family, size, method, limit)
                by_method[method] = result
                if result.get("timeout") or "error" in result:
                    stopped.add(method)
                elif _seconds(method, result) is not None:
                    last_seconds[method] = (size, _seconds(method, result))
                seconds = _seconds(method, result)
                shown = result.get("error") or f"{seconds:.3f} s"
                rss = result.get("peak_rss_gb")
                print(
                    f"{family:8s} {size:>9,} {method:12s} {shown}"
                    + ("" if rss is None else f", peak RSS {rss:.2f} GB"),
                    flush=True,
                )
            _write(results, args.out)  # after every graph: a long run is never lost
    rows = _table(results)
    print("\n".join(rows))
    print("\n".join(_stream_table(results)))
    _verdicts(results)
    return 0


def _write(results: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.json")
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(out.with_suffix(".json"))
    _plot(results, out.with_suffix(".png"))


def _verdicts(results: dict) -> None:
    """The issue's targets, checked on what this run measured."""
    grid = results.get("grid", {})
    lines = []
    for size_key, m in grid.items():
        lin = m.get("linslam", {})
        total = _seconds("linslam", lin) if "stages" in lin else None
        if total is None:
            continue
        st = lin["stages"]
        seed_ratio = st["seed"]["seconds"] / st["linear"]["seconds"] if "linear" in st else None
        lm = m.get("gtsam_lm", {})
        lm_s = None if lm.get("timeout") else _seconds("gtsam_lm", lm)
        ratio = "–" if not lm_s else f"{total / lm_s:.3f} (target ≤ {TARGET_LM_RATIO})"
        lines.append(
            f"grid {int(size_key):,}: refine=linear {total:.2f} s, {lin['peak_rss_gb']:.2f} GB; "
            f"seed/linear stage {seed_ratio:.2f} (target ≤ 1.0); linear/LM {ratio}"
        )
    sizes = sorted(int(s) for s in grid if "stages" in grid[s].get("linslam", {}))
    if len(sizes) >= 2 and sizes[0] <= 10_000 <= sizes[-1]:
        lo = min(s for s in sizes if s >= 10_000)
        hi = sizes[-1]
        e = exponent(lo, _seconds("linslam", grid[str(lo)]["linslam"]), hi,
                     _seconds("linslam", grid[str(hi)]["linslam"]))  # fmt: skip
        if e is not None:
            lines.append(f"grid growth {lo:,} -> {hi:,}: N^{e:.2f} (target ≤ N^{TARGET_EXPONENT})")
    print("\n".join(lines))


if __name__ == "__main__":
    raise SystemExit(main())
