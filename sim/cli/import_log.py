"""`linslam import LOG --out DIR`: a recorded log (CARMEN) as a log folder other tools read."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def import_log(
    log: Annotated[Path, typer.Argument(help="a CARMEN .log/.log.gz (or a log folder)")],
    out: Annotated[Path, typer.Option("--out", help="the log folder to write (must be empty)")],
    overwrite: Annotated[
        bool, typer.Option("--overwrite/--no-overwrite", help="replace a non-empty --out")
    ] = False,
) -> None:
    """Write scans.npz, wheel_odometry.tum (the honest wheel prior) and ground_truth.tum
    (a corrected log's reference), as `linslam simulate` does."""
    from frontends.log_folder import write_log_folder
    from frontends.recorded import read_recorded_log

    recorded = read_recorded_log(log)
    write_log_folder(recorded, out, overwrite=overwrite)
    typer.echo(
        f"{recorded.scans} scans of {recorded.angles_rad.size} beams, "
        f"reference: {'yes' if recorded.truth_poses is not None else 'no'}"
        + "".join(f"\nwarning: {w}" for w in recorded.warnings),
        err=True,
    )
    typer.echo(str(out))


import_log.__name__ = "import"  # the command's name (`import` is a Python keyword)
