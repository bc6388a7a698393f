"""Loop closure among the warehouse's identical aisles: false accepts stay rare."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from frontends.config import FrontEndConfig
from frontends.offline import evaluate_log, sensor_log_from_events
from frontends.pipeline import OdometryOnlyBackEnd
from linslam.se2 import SE2
from sim.world.config import load_world
from sim.world.simulation import Simulation

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


@pytest.fixture(scope="module")
def warehouse_log():
    with Simulation(load_world(WORLDS / "warehouse.yaml"), route="aisles", seed=0) as sim:
        return sensor_log_from_events(sim.run())


class _DriftingBackEnd(OdometryOnlyBackEnd):
    """An estimate that drifts 5° per 100 m and 1 % in scale: loop candidates then start
    from a prior off by up to a metre and several degrees, as they would with a poor odometry."""

    def add_keyframe(self, T_prev_new: SE2, covariance: np.ndarray) -> int:
        d = math.hypot(T_prev_new.x, T_prev_new.y)
        drifted = SE2.from_xy_theta(
            1.01 * T_prev_new.x, 1.01 * T_prev_new.y, T_prev_new.theta + math.radians(0.05) * d
        )
        return super().add_keyframe(drifted, covariance)


def test_warehouse_false_accepts_are_at_most_2pct_of_accepted(warehouse_log):
    loops = evaluate_log(warehouse_log, FrontEndConfig()).metrics["loops"]
    assert loops["accepted"] >= 50
    assert loops["false_accepted"] <= 0.02 * loops["accepted"]
    assert loops["closed_revisits"] >= 0.5 * loops["true_revisits"]


def test_warehouse_wide_search_from_a_drifting_estimate_still_rejects_aliased_aisles(warehouse_log):
    """A 6 m radius reaches the neighbouring aisles (4 m apart): those candidates must be
    verified or rejected, not aliased onto the wrong aisle."""
    config = FrontEndConfig.model_validate({"loop_closure": {"radius_m": 6.0, "max_candidates": 6}})
    result = evaluate_log(warehouse_log, config, backend=_DriftingBackEnd())
    loops = result.metrics["loops"]
    assert loops["candidates"] > 400
    assert loops["rejected_by"]["inliers"] + loops["rejected_by"]["prior"] > 100
    assert loops["accepted"] >= 100
    assert loops["false_accepted"] <= 0.02 * loops["accepted"]
