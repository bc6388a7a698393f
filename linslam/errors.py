"""Errors of the back-end library: one root, one subclass per kind of failure.

Every message says what was wrong, where (file and line, or node ids) and what to do,
so that the CLI can print it as one line.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


class LinslamError(Exception):
    """Root of every error linslam raises on purpose."""


class InputError(LinslamError):
    """A file or value that cannot be read: malformed, non-finite, inconsistent."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + message)


class GraphError(LinslamError):
    """A pose graph the method cannot solve: disconnected, not localizable, degenerate."""

    def __init__(self, message: str, nodes: Iterable[int] = ()):
        self.nodes = tuple(int(n) for n in nodes)
        super().__init__(message)


class SolverError(LinslamError):
    """A numerical failure inside a solve that the input checks did not foresee."""


def format_node_list(nodes: Iterable[int], limit: int = 8) -> str:
    """`1, 2, 3 and 5 more` — node ids for a one-line message."""
    nodes = [int(n) for n in nodes]
    shown = ", ".join(str(n) for n in nodes[:limit])
    rest = len(nodes) - limit
    return shown + (f" and {rest} more" if rest > 0 else "")
