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
    # measured 0.27: covers the error, and not by more than ~10x (a claim that large would
    # make the spin's keyframes weightless against the closures)
    assert 0.09 < np.mean(nees) < 3.0
    heading = [e[2] ** 2 / c[2, 2] for e, c in zip(errors, covariances, strict=True)]
    assert 0.045 < np.mean(heading) < 1.0  # measured 0.14: the heading σ covers the spin's error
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


def test_a_blind_stretch_claims_the_wheels_heading_error_and_its_return_takes_it_back():
    """Out of a walled yard onto an open stretch (nothing within the 8 m lidar) and back into
    view of the yard: the blind steps dead-reckon on wheels whose radii differ by 0.2 % (the
    campus drift route's robot), so their claimed heading σ is the wheel's, not the
    registration's; the first step that sees again registers onto the yard's map from before
    and takes the stretch's heading error back, so it claims the stretch's variance too. The
    blind steps' and the return's heading errors stay within their claimed σ (NEES per step)."""
    world = world_from_dict(
        {
            "gps_origin": {"lat_deg": 48.0, "lon_deg": 11.0},
            "geometry": {
                "walls": [
                    {"start": [-4, -3], "end": [4, -3]},
                    {"start": [-4, 3], "end": [4, 3]},
                    {"start": [-4, -3], "end": [-4, 3]},
                ],
                "boxes": [{"center": [2.0, 1.5], "size_m": [0.6, 0.6]}],
            },
            "lidar": {"beams": 360, "max_range_m": 8.0, "range_noise_sigma_m": 0.02},
            "wheel_odometry": {"scale_error_left": -0.001, "scale_error_right": 0.001},
            "routes": {
                "out_and_back": {
                    "start": [-3, 0],
                    "segments": [
                        {"type": "goto", "to": [15, 0]},
                        {"type": "goto", "to": [1, 0]},
                    ],
                }
            },
        },
        "yard and open stretch",
        "yard",
    )
    with Simulation(world, route="out_and_back", seed=0) as sim:
        log = sensor_log_from_events(sim.run())
    # what the odometry dead-reckons: scans with fewer than 10 beams in range
    in_range = np.isfinite(log.ranges_m) & (log.ranges_m < 8.0)
    blind_scans = in_range.sum(axis=1) < 10
    assert blind_scans.sum() >= 45  # measured 135 of 338
    frontend = evaluate_log(log, FrontEndConfig()).frontend
    times = np.array([kf.t_s for kf in frontend.keyframes])
    truth = interpolate_poses(log.truth_times_s, log.truth_poses, times)
    _, errors = odometry_errors(frontend.keyframe_odometry_poses, truth)
    sigma_theta = np.sqrt([c.covariance[2, 2] for c in frontend.odometry_constraints])
    scan_blind = dict(zip(log.scan_times_s, blind_scans, strict=True))
    step_blind = np.array([scan_blind[t] for t in times[1:]])
    in_yard = truth[1:, 0] < 2.0
    in_yard[0] = False  # the first step, from the standstill
    yard_sigma = np.median(sigma_theta[in_yard])
    # the blind steps claim the wheel's heading error: several times the registration's
    # (measured 9.0 against 1.8 mrad)
    assert np.median(sigma_theta[step_blind]) > 2.5 * yard_sigma
    nees_theta = (errors[:, 2] / sigma_theta) ** 2
    returns = np.flatnonzero(~step_blind[1:] & step_blind[:-1]) + 1  # first sighted steps
    # measured 0.33: the wheel's σ covers the blind steps' error, and not by more than ~10x
    assert 0.1 < nees_theta[step_blind].mean() < 1.0
    assert len(returns) >= 1
    # the return's error is the stretch's taken back (measured 23 mrad, 12x the yard's σ),
    # and it claims it (NEES measured 0.24)
    assert np.all(np.abs(errors[returns, 2]) > 4.0 * yard_sigma)
    assert np.all(nees_theta[returns] < 1.0)


def test_a_blind_stretch_is_warned_once_not_per_scan(caplog):
    """campus/drift has stretches of ~100 scans with nothing in range: one line each."""
    from frontends.config import OdometryConfig
    from frontends.odometry import KissOdometry

    odometry = KissOdometry(OdometryConfig())
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    room = np.column_stack([4.0 * np.cos(angles), 3.0 * np.sin(angles), np.zeros(360)])
    blind = np.zeros((0, 3))
    with caplog.at_level("WARNING", logger="frontends.odometry"):
        for points in [room, blind, blind, blind, room, room, blind, blind]:
            odometry.register_scan(points)
    warned = [r for r in caplog.records if "valid beams" in r.getMessage()]
    assert [r.getMessage().split()[1] for r in warned] == ["1", "6"]  # the stretches' first scans
