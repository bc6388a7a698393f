"""Routes: waypoints reached, rotations in place, limits respected, collisions stop the robot."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from sim_worlds import box_room

from sim.world.config import RobotConfig, WheelOdometryConfig
from sim.world.geometry2d import ObstacleMap
from sim.world.robot import integrate_arcs
from sim.world.routes import plan_route
from sim.world.wheel_odometry import integrate_wheel_odometry


def _plan(world, route="short"):
    return plan_route(
        world.routes[route], world.robot, world.sim_rate_hz, ObstacleMap(world.geometry.obstacles())
    )


def _route_world(segments, start=(2.0, 2.0), heading_deg=0.0, **sections):
    route = {"start": list(start), "heading_deg": heading_deg, "segments": segments}
    return box_room(routes={"r": route}, **sections)


def test_goto_reaches_each_waypoint_and_stops_there():
    waypoints = [(7.0, 2.0), (7.5, 5.0), (1.0, 5.5), (2.0, 2.0)]
    world = _route_world([{"type": "goto", "to": list(w)} for w in waypoints])
    trajectory = _plan(world, "r")
    xy, rate = trajectory.poses[:, :2], world.sim_rate_hz
    for waypoint in waypoints:
        arrival = int(np.argmin(np.hypot(*(xy - waypoint).T)))
        assert np.hypot(*(xy[arrival] - waypoint)) < 1e-9
        # it stops there: the next step is a turn on the spot or a start from rest
        assert (
            trajectory.step_distance_m[arrival + 1 :][:1].sum() * rate
            <= world.robot.max_accel_mps2 / rate + 1e-12
        )
    assert np.hypot(*(xy[-1] - waypoints[-1])) < 1e-9


@pytest.mark.parametrize("angle_deg", [90.0, -180.0, 360.0, 725.0])
def test_rotate_turns_by_the_angle_and_keeps_the_position(angle_deg):
    world = _route_world(
        [{"type": "rotate", "angle_deg": angle_deg}], start=(3.3, 2.7), heading_deg=20
    )
    poses = _plan(world, "r").poses
    assert np.max(np.hypot(*(poses[:, :2] - [3.3, 2.7]).T)) < 1e-3
    assert np.all(poses[:, :2] == [3.3, 2.7])  # not merely below a millimetre: untouched
    assert poses[-1, 2] - poses[0, 2] == pytest.approx(math.radians(angle_deg), abs=1e-12)


def test_motion_stays_within_speed_turn_rate_and_acceleration_limits():
    robot = {"max_speed_mps": 1.1, "max_turn_rate_radps": 0.6, "max_accel_mps2": 0.8}
    world = box_room(
        robot=robot, routes=box_room().routes and {"short": box_room().routes["short"]}
    )
    trajectory = _plan(world)
    rate = world.sim_rate_hz
    speed = trajectory.step_distance_m * rate
    turn_rate = trajectory.step_turn_rad * rate
    assert speed.max() <= 1.1 + 1e-12 and np.abs(turn_rate).max() <= 0.6 + 1e-12
    assert speed.max() == pytest.approx(1.1) and np.abs(turn_rate).max() == pytest.approx(0.6)
    # accelerating is capped exactly; the last braking step may reach twice the cap (one step)
    accel = np.diff(speed) * rate
    assert accel.max() <= 0.8 + 1e-9 and accel.min() >= -2 * 0.8 - 1e-9
    assert np.all((trajectory.step_distance_m == 0) | (trajectory.step_turn_rad == 0))


def test_wait_and_repeat_unroll_into_time():
    segments = [
        {
            "type": "repeat",
            "times": 3,
            "segments": [{"type": "goto", "to": [6.0, 2.0]}, {"type": "goto", "to": [2.0, 2.0]}],
        },
        {"type": "wait", "seconds": 2.0},
    ]
    trajectory = _plan(_route_world(segments), "r")
    xy = trajectory.poses[:, :2]
    arrivals_east = np.flatnonzero(
        np.diff((np.hypot(*(xy - [6.0, 2.0]).T) < 1e-9).astype(int)) == 1
    )
    assert len(arrivals_east) == 3
    assert np.all(trajectory.poses[-100:] == trajectory.poses[-1])  # the 2 s wait at 50 Hz


def test_a_route_through_a_wall_stops_the_robot_before_it_touches():
    world = _route_world(
        [{"type": "goto", "to": [8.0, 2.0]}],
        geometry={
            "walls": [
                *box_room().geometry.model_dump()["walls"],
                {"start": [5.0, 0.0], "end": [5.0, 6.0]},
            ]
        },
    )
    trajectory = _plan(world, "r")
    assert trajectory.collision is not None and trajectory.collision.obstacle == "walls[4]"
    last_x = trajectory.poses[-1, 0]
    assert 5.0 - 0.1 - world.robot.radius_m - 0.03 < last_x < 5.0 - 0.1 - world.robot.radius_m


def test_integrate_arcs_is_exact_on_a_circle():
    # 100 steps around a circle of radius 2: back to the start, heading +2π
    steps = np.full(100, 2 * math.pi * 2.0 / 100)
    turns = np.full(100, 2 * math.pi / 100)
    poses = integrate_arcs(np.array([1.0, 0.0, math.pi / 2]), steps, turns)
    assert np.allclose(poses[-1], [1.0, 0.0, math.pi / 2 + 2 * math.pi], atol=1e-12)
    assert np.allclose(np.hypot(poses[:, 0] + 1.0, poses[:, 1]), 2.0, atol=1e-12)


def test_noise_free_wheel_odometry_equals_the_ground_truth():
    trajectory = _plan(box_room())
    quiet = WheelOdometryConfig(wheel_noise_per_sqrt_m=0.0)
    odometry = integrate_wheel_odometry(
        quiet,
        0.4,
        trajectory.poses[0],
        trajectory.step_distance_m,
        trajectory.step_turn_rad,
        np.random.default_rng(0),
    )
    assert np.max(np.abs(odometry - trajectory.poses)) < 1e-9


def test_wheel_odometry_drifts_with_its_noise_and_calibration_errors():
    trajectory = _plan(box_room())
    args = (0.4, trajectory.poses[0], trajectory.step_distance_m, trajectory.step_turn_rad)
    scaled = WheelOdometryConfig(
        wheel_noise_per_sqrt_m=0.0, scale_error_left=0.01, scale_error_right=0.01
    )
    odometry = integrate_wheel_odometry(scaled, *args, np.random.default_rng(0))
    true_length = np.abs(trajectory.step_distance_m).sum()
    measured_length = np.hypot(*np.diff(odometry[:, :2], axis=0).T).sum()
    assert measured_length == pytest.approx(1.01 * true_length, rel=1e-6)
    noisy = WheelOdometryConfig(wheel_noise_per_sqrt_m=0.01)
    runs = [integrate_wheel_odometry(noisy, *args, np.random.default_rng(s)) for s in range(2)]
    assert not np.allclose(runs[0], runs[1])
    end_error = np.hypot(*(runs[0][-1, :2] - trajectory.poses[-1, :2]))
    assert 1e-4 < end_error < 1.0


def test_a_wheel_radius_difference_turns_a_straight_drive_at_a_constant_rate():
    """The campus drift route's robot (`worlds/campus.yaml`): wheels ±0.1 % off in radius make
    dead reckoning turn by (e_r - e_l) / b per metre driven, the same sign on every seed:
    the systematic heading drift of UMBmark's E_d, exact here without the random walk."""
    trajectory = _plan(_route_world([{"type": "goto", "to": [8.0, 2.0]}]), "r")
    calibrated_off = WheelOdometryConfig(
        wheel_noise_per_sqrt_m=0.0, scale_error_left=-0.001, scale_error_right=0.001
    )
    odometry = integrate_wheel_odometry(
        calibrated_off,
        0.5,
        trajectory.poses[0],
        trajectory.step_distance_m,
        trajectory.step_turn_rad,
        np.random.default_rng(0),
    )
    driven = np.abs(trajectory.step_distance_m).sum()
    assert driven == pytest.approx(6.0, abs=0.01)
    assert odometry[-1, 2] - trajectory.poses[-1, 2] == pytest.approx(
        0.002 / 0.5 * driven, rel=1e-6
    )
    # the mean of the two wheels is calibrated: the distance driven is the true one
    measured = np.hypot(*np.diff(odometry[:, :2], axis=0).T).sum()
    assert measured == pytest.approx(driven, rel=1e-6)


def test_the_campus_drift_route_drives_a_robot_with_the_wheel_radius_difference():
    from sim.world.config import load_world

    world = load_world(Path(__file__).resolve().parents[1] / "worlds" / "campus.yaml")
    wheel = world.for_route("drift").wheel_odometry
    assert wheel.scale_error_right - wheel.scale_error_left == pytest.approx(0.002)
    assert world.for_route("long_loop").wheel_odometry.scale_error_left == 0.0


def test_default_robot_turns_at_most_0_7_rad_per_second():
    assert RobotConfig().max_turn_rate_radps <= 0.7
