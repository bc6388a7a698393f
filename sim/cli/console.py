"""The console of the harness's commands: rich tables on stderr (markup off), and the one
`--progress/--no-progress` option they share.

Markup off: a column named `ATE [m]` would otherwise lose its unit (rich reads `[m]` as a
style tag).
"""

from __future__ import annotations

from typing import Annotated

import typer

#: `--progress/--no-progress` (default on), the same in every long command.
ProgressOption = Annotated[
    bool,
    typer.Option(
        "--progress/--no-progress",
        help="Progress on stderr (a bar on a terminal, a line per 10 % otherwise).",
    ),
]


def results_console():
    """A rich Console on stderr that prints text as it is (no markup, no highlighting)."""
    from rich.console import Console

    return Console(stderr=True, markup=False, highlight=False)
