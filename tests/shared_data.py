"""The real data sets of ../shared/data and their reference optima (DESIGN.md).

They are the only checks against the reference optima, so a missing file fails its test
(CI sets `CI=true`; there it always fails). Outside CI, a clone without the data beside it
may say so explicitly with `LINSLAM_SKIP_MISSING_DATA=1`: the tests are then skipped,
with the reason.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"

#: g2o χ² at the optimum, polished to convergence from several starts (DESIGN.md).
REFERENCE_CHI2 = {"intel": 45.0047, "manhattan": 3549.04, "city10000": 511.985, "kitti_00": 98.322}


def _truthy(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def data_file(name: str) -> Path:
    """Path of a shared data set; a missing one fails the test (see the module docstring)."""
    path = DATA_DIR / f"{name}.g2o"
    if path.exists():
        return path
    reason = f"{path} is absent: the shared data sets are not beside this clone"
    if _truthy("LINSLAM_SKIP_MISSING_DATA") and not _truthy("CI"):
        pytest.skip(f"{reason} (LINSLAM_SKIP_MISSING_DATA=1)")
    pytest.fail(f"{reason}; put ../shared/data beside the clone", pytrace=False)
