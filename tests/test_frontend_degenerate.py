"""The hard cases for lidar odometry: a fast spin in place and a featureless corridor.

Both must neither crash nor diverge: the odometry stays within 0.2 m and 3° of the truth, and
the front-end says where it is unsure (low scan confidence, inflated covariance).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from frontends.config import FrontEndConfig
from frontends.offline import evaluate_log, interpolate_poses, sensor_log_from_events
from frontends.uncertainty import odometry_errors
from sim.world.config import load_world, world_from_dict
from sim.world.simulation import Simulation

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def _office_spin_world():
    """The office with a 360° spin in the corridor, started and stopped abruptly (angular
    acceleration 100 rad/s², 36° per scan): KISS-ICP's constant-velocity prediction loses
    track there (measured with the old 30 m lidar from 18° per scan; the office's 12 m lidar
    still kept track at 18°)."""
    data = yaml.safe_load((WORLDS / "office.yaml").read_text())
    data["robot"].update(
        {"max_turn_rate_radps": math.radians(360.0), "max_angular_accel_radps2": 100.0}
    )
    data["routes"] = {
        "spin": {
            "start": [25, 15],
            "heading_deg": 90,
            "segments": [{"type": "rotate", "angle_deg": 360}],
        }
    }
    return world_from_dict(data, "office.yaml + spin", "office_spin")


@pytest.fixture(scope="module")
def spin_log():
    with Simulation(_office_spin_world(), route="spin", seed=0) as sim:
        return sensor_log_from_events(sim.run())


@pytest.fixture(scope="module")
def corridor_log():
    with Simulation(load_world(WORLDS / "corridor.yaml"), route="through", seed=0) as sim:
        return sensor_log_from_events(sim.run())


def _within_bounds(metrics: dict) -> bool:
    return (
        metrics["odometry_max_translation_error_m"] <= 0.2
        and metrics["odometry_max_heading_error_deg"] <= 3.0
    )


def test_spin_in_place_at_36deg_per_scan_keeps_track_with_the_wheel_guess(spin_log):
    turns = np.degrees(np.abs(np.diff(np.unwrap(spin_log.truth_poses[::5, 2]))))
    assert turns.max() >= 35.0  # the regression really turns ~36° between scans
    result = evaluate_log(spin_log, FrontEndConfig())
    assert _within_bounds(result.metrics)
    # a keyframe per scan (36° > 15°), all coincident with the first (§2.3)
    poses = result.frontend.keyframe_odometry_poses
    assert len(poses) >= 10
    assert np.hypot(*(poses[:, :2] - poses[0, :2]).T).max() < 0.05


def test_spin_in_place_steps_are_coincident_and_their_covariance_is_not_overconfident(spin_log):
    """Each 36° step of the spin is a coincident keyframe pair whose reported covariance
    (heading σ grows with the turn) covers its actual error against the truth."""
    frontend = evaluate_log(spin_log, FrontEndConfig()).frontend
    truth = interpolate_poses(
        spin_log.truth_times_s, spin_log.truth_poses, frontend.keyframe_times_s
    )
    _, errors = odometry_errors(frontend.keyframe_odometry_poses, truth)
    covariances = [o.covariance for o in frontend.odometry_constraints]
    nees = [e @ np.linalg.solve(c, e) / 3 for e, c in zip(errors, covariances, strict=True)]
    assert np.mean(nees) < 3.0  # measured 0.27
    heading = [e[2] ** 2 / c[2, 2] for e, c in zip(errors, covariances, strict=True)]
    assert np.mean(heading) < 1.0  # measured 0.14: the heading σ covers the spin's error
    for o in frontend.odometry_constraints:
        assert math.hypot(o.T_ik.x, o.T_ik.y) < 0.05


def test_spin_in_place_loses_track_with_constant_velocity_prediction(spin_log):
    """The trap the wheel guess fixes: KISS-ICP's own prediction at 36° per scan from rest."""
    config = FrontEndConfig.model_validate({"odometry": {"initial_guess": "constant_velocity"}})
    assert not _within_bounds(evaluate_log(spin_log, config).metrics)


def test_featureless_corridor_is_reported_degenerate_and_odometry_stays_on_track(corridor_log):
    result = evaluate_log(corridor_log, FrontEndConfig())
    m = result.metrics
    assert m["low_confidence_scans"] >= 0.5 * m["scans"]
    assert _within_bounds(m)
    # along the corridor (x) the scans see nothing: the motion there is the wheel's, and so
    # is the keyframes' variance (`FrontEnd`: the wheel's per-axis σ over the step's scans)
    frontend = result.frontend
    threshold = frontend.config.odometry.degenerate_confidence
    low = [
        k - 1
        for k, keyframe in enumerate(frontend.keyframes)
        if k > 0 and keyframe.confidence < threshold
    ]
    assert len(low) >= 20
    truth = interpolate_poses(
        corridor_log.truth_times_s, corridor_log.truth_poses, frontend.keyframe_times_s
    )
    _, errors = odometry_errors(frontend.keyframe_odometry_poses, truth)
    along = [errors[j, 0] ** 2 / frontend.odometry_constraints[j].covariance[0, 0] for j in low]
    assert 0.15 < np.mean(along) < 1.5  # measured 0.48: neither blind nor overconfident


def test_scans_with_nothing_in_range_dead_reckon_on_the_wheels_without_crashing():
    """An open field (one wall, 50 m away: beyond the lidar's 30 m): no beam returns."""
    world = world_from_dict(
        {
            "gps_origin": {"lat_deg": 48.0, "lon_deg": 11.0},
            "geometry": {"walls": [{"start": [-50, -60], "end": [-50, 60]}]},
            "routes": {"drive": {"start": [0, 0], "segments": [{"type": "goto", "to": [5, 0]}]}},
        },
        "open field",
        "open_field",
    )
    with Simulation(world, route="drive", seed=0) as sim:
        log = sensor_log_from_events(sim.run())
    assert np.isinf(log.ranges_m).all()
    m = evaluate_log(log, FrontEndConfig()).metrics
    assert m["low_confidence_scans"] == m["scans"]
    assert m["keyframes"] >= 9
    assert _within_bounds(m)
