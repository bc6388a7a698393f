"""The real data sets of ../shared/data and their reference optima (DESIGN.md)."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"

#: g2o χ² at the optimum, polished to convergence from several starts (DESIGN.md).
REFERENCE_CHI2 = {"intel": 45.0047, "manhattan": 3549.04, "city10000": 511.985, "kitti_00": 98.322}


def data_file(name: str) -> Path:
    """Path of a shared data set, skipping the test with a clear reason when it is absent."""
    path = DATA_DIR / f"{name}.g2o"
    if not path.exists():
        pytest.skip(f"{path} is absent: the shared data sets are not beside this clone")
    return path
