"""The console output of the harness's commands: rich tables on stderr, markup off.

Markup off: a column named `ATE [m]` would otherwise lose its unit (rich reads `[m]` as a
style tag).
"""

from __future__ import annotations


def results_console():
    """A rich Console on stderr that prints text as it is (no markup, no highlighting)."""
    from rich.console import Console

    return Console(stderr=True, markup=False, highlight=False)
