"""`linslam synth`: write a synthetic pose graph with known ground truth (g2o + TUM)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

#: The largest graph `synth` writes: about 1 GB of g2o text, far past any benchmark here.
MAX_KEYFRAMES = 10_000_000


def synth(
    output: Annotated[Path, typer.Argument(metavar="OUT.g2o", help="Where to write the graph.")],
    keyframes: Annotated[
        int, typer.Option(min=3, max=MAX_KEYFRAMES, help="Number of keyframes.")
    ] = 500,
    seed: Annotated[int, typer.Option(min=0, help="Random seed.")] = 0,
    noise: Annotated[
        bool, typer.Option("--noise/--no-noise", help="Add measurement noise.")
    ] = True,
    world: Annotated[
        str | None,
        typer.Option(
            help="default (wander near the start, spin in place), spread (the same at "
            "constant density) or grid (a random route through a street grid); with "
            "--stress, the base world of anisotropic, heading-noise and broken-chain.",
            show_default="default",
        ),
    ] = None,
    stress: Annotated[
        str | None,
        typer.Option(
            metavar="FAMILY",
            help="A stress family (linslam.stress): correlated, rotated, anisotropic, "
            "heading-noise, broken-chain, relabelled or spread.",
        ),
    ] = None,
    heading_sigma: Annotated[
        float, typer.Option(metavar="RAD", help="heading-noise: σ of every heading.")
    ] = 0.3,
    breaks: Annotated[
        int, typer.Option(min=0, help="broken-chain: odometry constraints removed.")
    ] = 1,
    anisotropy: Annotated[
        float, typer.Option(metavar="RATIO", help="anisotropic: largest information ratio.")
    ] = 1e4,
    correlation: Annotated[
        float, typer.Option(metavar="RHO", help="correlated/rotated: correlation coefficient.")
    ] = 0.95,
) -> None:
    """A synthetic pose graph (linslam.synthetic's worlds, or a linslam.stress family);
    ground truth beside it (.tum, stamped with the keyframe ids)."""
    from linslam.cli.solve import check_output_file
    from linslam.formats import write_g2o, write_tum
    from linslam.stress import stress_graph
    from linslam.synthetic import world_graph

    truth_path = output.with_suffix(".truth.tum")
    for path in (output, truth_path):  # both or neither: check before writing either
        check_output_file(path)
    if stress is None:
        world = world or "default"
        sample = world_graph(world, keyframes, seed=seed, noise=noise)  # type: ignore[arg-type]
        what = f"{world} world"
    else:
        sample = stress_graph(
            stress, keyframes, seed, heading_sigma_rad=heading_sigma, breaks=breaks,  # type: ignore[arg-type]
            ratio=anisotropy, correlation=correlation, world=world, noise=noise,  # type: ignore[arg-type]
        )  # fmt: skip
        what = f"{stress} stress graph"
    write_g2o(output, sample.graph, sample.true_poses)
    write_tum(truth_path, sample.graph.node_ids.astype(float), sample.true_poses)
    typer.echo(
        f"wrote {output} ({what}, {sample.graph.num_nodes} keyframes, "
        f"{sample.graph.num_edges} constraints) and {truth_path}"
    )
