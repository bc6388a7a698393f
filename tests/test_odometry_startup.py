"""The odometry's start-up on a sparse lidar: KISS-ICP alone bends the first steps, the
start-up polish does not.

KISS-ICP registers point-to-point onto its local map; at the start that map is a few scans,
whose points along a surface are as sparse as one scan's, so each beam pairs with its own
earlier hit and the motion is under-read (campus/drift, a 25 m, 1° lidar). The polish
(`odometry.startup_polish`) registers point-to-line until its map holds `line_map_scans`
scans and rebuilds KISS-ICP's map at the polished poses, so no transient is left for
KISS-ICP to return to.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from frontends.config import FrontEndConfig
from frontends.odometry import KissOdometry, scan_to_points
from sim.harness.startup import first_scans, worst_startup_errors

WORLDS = Path(__file__).resolve().parents[1] / "worlds"
_SCANS = 40  # 4 s: the transient is over by 1.2 s, the polish hands over after ~3 s


@pytest.fixture(scope="module")
def drift_start():
    """The first scans of campus/drift, seed 0, and the world's lidar."""
    return first_scans(WORLDS / "campus.yaml", "drift", 0, _SCANS)


def test_startup_polish_is_opt_in():
    """Off by default: on, the office ablation test's run with 20 % false closures lets one
    through the outlier module (`docs/decisions.md`)."""
    assert not FrontEndConfig().odometry.startup_polish


def test_kiss_icp_alone_bends_the_first_steps_of_a_sparse_lidar(drift_start):
    position, heading = worst_startup_errors(*drift_start, startup_polish=False)
    # measured 0.207 m, 8.9 mrad: the transient the polish removes (shows the test can fail)
    assert position > 0.1
    assert heading > 4e-3


def test_the_startup_polish_removes_the_transient(drift_start):
    position, heading = worst_startup_errors(*drift_start, startup_polish=True)
    # measured 0.013 m, 1.2 mrad over the first 40 scans
    assert position < 0.039
    assert heading < 3.6e-3


def test_the_startup_polish_ends(drift_start):
    """After the start-up the odometry is KISS-ICP's again: the polish map is full and the
    start-up's scans are dropped."""

    log, lidar = drift_start
    config = FrontEndConfig().for_sensor(lidar.min_range_m, lidar.max_range_m).odometry
    odometry = KissOdometry(config.model_copy(update={"startup_polish": True}))
    polishing, held = [], []
    for ranges in log.ranges_m:
        odometry.register_scan(
            scan_to_points(ranges, log.angles_rad, config.min_range_m, config.max_range_m)
        )
        polishing.append(odometry._polishing())
        held.append(len(odometry._startup_scans))
    assert polishing[0] and not polishing[-1]
    assert odometry._startup_scans == []
    # the rebuild holds only the scans the polish's map kept (bounded however long it lasts)
    assert max(held) <= config.line_map_scans
