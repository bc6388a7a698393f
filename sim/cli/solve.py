"""`linslam solve`: solve a g2o pose graph with the linear back-end."""

from __future__ import annotations

from sim.cli import app


@app.command()
def solve() -> None:
    """(placeholder until the solver lands)"""
