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
        str,
        typer.Option(
            help="default (wander near the start, spin in place), spread (the same at "
            "constant density) or grid (a random route through a street grid).",
        ),
    ] = "default",
) -> None:
    """A synthetic pose graph (linslam.synthetic's worlds); ground truth beside it (.tum)."""
    import numpy as np

    from linslam.cli.solve import check_output_file
    from linslam.formats import write_g2o, write_tum
    from linslam.synthetic import world_graph

    truth_path = output.with_suffix(".truth.tum")
    for path in (output, truth_path):  # both or neither: check before writing either
        check_output_file(path)
    sample = world_graph(world, keyframes, seed=seed, noise=noise)  # type: ignore[arg-type]
    write_g2o(output, sample.graph, sample.true_poses)
    write_tum(truth_path, np.arange(keyframes, dtype=float), sample.true_poses)
    typer.echo(
        f"wrote {output} ({world} world, {sample.graph.num_nodes} keyframes, "
        f"{sample.graph.num_edges} constraints) and {truth_path}"
    )
