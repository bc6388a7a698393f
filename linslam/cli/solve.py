"""`linslam solve`: solve a g2o pose graph with the linear back-end.

    linslam solve IN.g2o -o OUT.g2o [--refine none|linear|gauss-newton] [--eps M] [--json]
                  [--add-outliers N --seed S] [--reject-outliers]
    linslam solve IN.g2o --online [--json]   (stream keyframe by keyframe, linslam.online)

Prints a short summary (or one JSON object with `--json`). On any error, prints one line,
exits non-zero and writes nothing to OUT.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

#: `--add-outliers` at most this many times the graph's constraints: beyond it the false
#: closures are nearly the whole graph, and the count only costs memory.
MAX_OUTLIERS_PER_CONSTRAINT = 10


def check_output_file(path: Path) -> None:
    """Refuse an output path that cannot become a file (a folder, an unwritable place)."""
    import os

    from linslam.errors import InputError

    if path.is_dir():
        raise InputError("is a folder; give -o a file name", path)
    parent = path.parent if str(path.parent) else Path(".")
    existing = parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"{existing} is not a folder; -o cannot be written", path)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"cannot write into {existing}: permission denied", path)


def solve_summary(graph, solution, read_seconds: float) -> dict:
    """The JSON-ready summary of a solve (keys documented in the README)."""
    return {
        "file": graph.source,
        "nodes": graph.num_nodes,
        "edges": graph.num_edges,
        "coincident_sets": len(solution.coincident_sets),
        "coincident_keyframes": int(sum(len(s) for s in solution.coincident_sets)),
        "coincidence": coincidence_summary(graph, solution),
        "scale": solution.scale,
        "chi2": solution.chi2,
        "seconds": solution.seconds,
        "read_seconds": read_seconds,
        "stages": {stage.name: stage_summary(stage) for stage in solution.stages},
    }


def stage_summary(stage) -> dict:
    """χ² and seconds of a stage; iterations, stop reason and how it chose, where it did."""
    summary = {"seconds": stage.seconds, "chi2": stage.chi2}
    if stage.iterations is not None:
        summary |= {"iterations": stage.iterations, "stop_reason": stage.stop_reason}
    return stage.details | summary  # the stage's own χ² and seconds win over any detail


def coincidence_summary(graph, solution) -> dict | None:
    """The rule that formed the coincident sets (§2.3), and why each member joined."""
    c = solution.coincidence
    if c is None:
        return None
    ids = graph.node_ids
    sets = []
    for members in solution.coincident_sets:
        # Every member after the first joined because of these (the rule's inputs).
        joined = [
            {"keyframe": int(ids[j]), "step_m": float(c.step_m[j]),
             "mahalanobis2": float(c.mahalanobis2[j]), "offset_m": float(c.offset_m[j])}
            for j in members[1:]
        ]  # fmt: skip
        sets.append({"keyframes": [int(ids[j]) for j in members], "joined": joined})
    rule = (
        f"step d² < {c.chi2_threshold:.4g} (χ²(2) 99%) and within {c.cap_m:.4g} m of the "
        "set's first member"
        if c.rule == "significance"
        else f"step shorter than eps = {c.eps_m} m"
    )
    return {"rule": c.rule, "why": rule, "chi2_threshold": c.chi2_threshold,
            "cap_m": c.cap_m, "eps_m": c.eps_m, "sets": sets}  # fmt: skip


def outlier_summary(original, graph, solution, injected, rejection) -> dict:
    """Injected and flagged constraints, and the answer's χ² over the file's own edges."""
    import numpy as np

    from linslam import chi2
    from linslam.outliers import evaluate_rejection

    injected = np.zeros(graph.num_edges, bool) if injected is None else injected
    if rejection is not None:
        scores = evaluate_rejection(rejection, injected)
        scores["solved_edges"] = int(rejection.admitted_mask.sum())
    else:
        scores = {"injected": int(injected.sum()), "flagged": 0, "true_positives": 0}
        scores |= {"false_positives": 0, "solved_edges": graph.num_edges}
    scores["chi2_original_edges"] = chi2(original, solution.poses)
    return scores


def solve(
    graph_path: Annotated[Path, typer.Argument(metavar="IN.g2o", help="2D pose graph (g2o).")],
    output: Annotated[
        Path | None,
        typer.Option("-o", "--out", metavar="OUT.g2o", help="Write the solved graph here."),
    ] = None,
    refine: Annotated[
        str, typer.Option(help="Stages after the seed: none, linear or gauss-newton.")
    ] = "linear",
    eps: Annotated[
        float | None,
        typer.Option(
            metavar="M",
            help="Coincident-keyframe threshold in metres (default: a significance test "
            "of each step on its own covariance, capped by the motion).",
        ),
    ] = None,
    linearisations: Annotated[
        int,
        typer.Option(
            min=1,
            max=3,
            metavar="N",
            help="Linearisations of the linear stage's joint heading correction: 1 is the "
            "linear method; 2-3 re-linearise while χ² fails the noise model (a capped "
            "nonlinear step). Batch only.",
        ),
    ] = 1,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of a summary.")
    ] = False,
    add_outliers: Annotated[
        int, typer.Option(min=0, metavar="N", help="Inject N random false loop closures first.")
    ] = 0,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the injected outliers.")] = 0,
    reject_outliers: Annotated[
        bool, typer.Option("--reject-outliers", help="Test constraints by cycle consistency (§5).")
    ] = False,
    online: Annotated[
        bool,
        typer.Option("--online", help="Stream keyframe by keyframe through linslam.online."),
    ] = False,
) -> None:
    """Solve IN.g2o by the seed's linear method; write the poses to OUT.g2o."""
    import time

    from linslam import read_g2o
    from linslam import solve as solve_graph
    from linslam.formats import G2oReadReport, write_g2o

    if output is not None:
        check_output_file(output)  # before the work: a bad -o costs nothing
    start = time.perf_counter()
    report = G2oReadReport()
    graph = read_g2o(graph_path, report)
    read_seconds = time.perf_counter() - start
    original = graph
    injected = None
    if add_outliers > MAX_OUTLIERS_PER_CONSTRAINT * graph.num_edges:
        from linslam.errors import InputError

        raise InputError(
            f"--add-outliers {add_outliers}: at most {MAX_OUTLIERS_PER_CONSTRAINT} false "
            f"closures per constraint of the graph ({graph.num_edges} constraints)",
            graph_path,
        )
    if add_outliers:
        from linslam.injection import inject_false_loops

        graph, injected = inject_false_loops(graph, add_outliers, seed)
    solved_graph = graph
    rejection = None
    outlier_seconds = 0.0
    if reject_outliers:
        from linslam.outliers import admitted_graph, detect_outliers

        start = time.perf_counter()
        rejection = detect_outliers(graph)
        outlier_seconds = time.perf_counter() - start
        solved_graph = admitted_graph(graph, rejection)
    if online and linearisations != 1:
        from linslam.errors import InputError

        raise InputError("--linearisations applies to the batch solve, not to --online")
    if online:
        _solve_online(solved_graph, graph_path, output, refine, eps, as_json, read_seconds)
        return
    solution = solve_graph(
        solved_graph,
        refine=refine,
        eps=eps,
        linearisations=linearisations,  # type: ignore[arg-type]
    )
    if output is not None:  # every constraint is kept in the file, flagged ones included
        write_g2o(output, graph, solution.poses)
    summary = solve_summary(solved_graph, solution, read_seconds)
    summary["skipped_lines"] = dict(report.skipped_tags)
    if injected is not None or rejection is not None:
        summary["outliers"] = outlier_summary(original, graph, solution, injected, rejection)
        summary["outliers"]["seconds"] = outlier_seconds
    if as_json:
        typer.echo(json.dumps(summary))
        return
    typer.echo(
        f"{graph_path}: {graph.num_nodes} keyframes, {graph.num_edges} constraints, "
        f"{summary['coincident_sets']} coincident sets "
        f"({summary['coincident_keyframes']} keyframes)"
    )
    if report.skipped:
        typer.echo(f"  skipped {report.skipped} lines of unknown tags: {dict(report.skipped_tags)}")
    if "outliers" in summary:
        o = summary["outliers"]
        typer.echo(
            f"  outliers: {o['injected']} injected, {o['flagged']} flagged "
            f"({o['true_positives']} true, {o['false_positives']} false); "
            f"χ² over the file's edges {o['chi2_original_edges']:.6g}"
        )
    for stage in solution.stages:
        typer.echo(f"  {stage.name:<13} χ² {stage.chi2:14.6g}   {stage.seconds * 1e3:9.1f} ms")
    typer.echo(f"  total         χ² {solution.chi2:14.6g}   {solution.seconds * 1e3:9.1f} ms")
    if output is not None:
        typer.echo(f"  wrote {output}")


def _solve_online(graph, graph_path, output, refine, eps, as_json, read_seconds) -> None:
    from linslam.formats import write_g2o
    from linslam.online import stream_graph

    result = stream_graph(graph, refine=refine, eps=eps)
    if output is not None:  # a FIX line holds its keyframe where the file put it
        write_g2o(output, graph, graph.held_at_fixed(result.poses))
    summary = {
        "file": graph.source,
        "nodes": graph.num_nodes,
        "edges": graph.num_edges,
        "online": True,
        "refine": refine,
        "chi2": result.chi2,
        "seconds": result.seconds,
        "read_seconds": read_seconds,
        "update_ms": {"median": result.median_ms, "p99": result.p99_ms, "max": result.max_ms},
        # Anisotropic information: the largest bound, over the stream, on how much the lagged
        # weights raised an intermediate estimate's position objective (fraction).
        "lag_bound_max": result.stats.max_lag_bound,
    }
    if as_json:
        typer.echo(json.dumps(summary))
        return
    typer.echo(
        f"{graph_path}: {graph.num_nodes} keyframes streamed online, χ² {result.chi2:.6g}, "
        f"{result.seconds:.2f} s; per keyframe median {result.median_ms:.3f} ms, "
        f"p99 {result.p99_ms:.2f} ms, max {result.max_ms:.1f} ms"
    )
    if output is not None:
        typer.echo(f"  wrote {output}")
