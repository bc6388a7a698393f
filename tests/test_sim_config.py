"""World files: the shipped worlds load and meet the issue's demands; bad files fail clearly."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from sim.errors import ConfigError
from sim.world.config import load_world, world_from_dict, world_to_yaml
from sim.world.geometry2d import ObstacleMap
from sim.world.routes import plan_route

WORLDS = Path(__file__).resolve().parents[1] / "worlds"
MINIMAL = """
gps_origin: {lat_deg: 47.0, lon_deg: 8.0}
geometry:
  walls:
    - {start: [0, 0], end: [10, 0]}
routes:
  r:
    start: [2, 2]
    segments:
      - {type: goto, to: [5, 2]}
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return path


def _in_place_turns_rad(poses: np.ndarray) -> list[float]:
    """Total heading change of each run of steps where the position does not move."""
    turns, current = [], 0.0
    for previous, pose in itertools.pairwise(poses):
        if np.all(pose[:2] == previous[:2]) and pose[2] != previous[2]:
            current += pose[2] - previous[2]
        elif current:
            turns.append(current)
            current = 0.0
    return [*turns, current] if current else turns


def _plan(world, route):
    return plan_route(
        world.routes[route], world.robot, world.sim_rate_hz, ObstacleMap(world.geometry.obstacles())
    )


def _revisits(xy: np.ndarray, rate_hz: int, after_s: float = 30.0, within_m: float = 1.0) -> bool:
    """Whether the robot comes within `within_m` of where it was at least `after_s` before."""
    gap = round(after_s * rate_hz)
    return any(
        np.min(np.hypot(*(xy[: k - gap] - xy[k]).T)) < within_m
        for k in range(gap + 1, len(xy), rate_hz)
    )


@pytest.mark.parametrize("name", ["office", "warehouse", "campus", "corridor"])
def test_each_world_has_a_collision_free_route_that_turns_in_place_and_revisits(name):
    world = load_world(WORLDS / f"{name}.yaml")
    qualifying = []
    for route in world.routes:
        trajectory = _plan(world, route)
        assert trajectory.collision is None, f"{name}/{route}: {trajectory.collision}"
        turns = _in_place_turns_rad(trajectory.poses)
        big_turns = [turn for turn in turns if abs(turn) >= math.pi / 2 - 1e-9]
        if len(big_turns) >= 2 and _revisits(trajectory.poses[:, :2], world.sim_rate_hz):
            qualifying.append(route)
    assert qualifying, f"{name}: no route turns in place twice by >= 90° and revisits a place"


def test_office_default_route_is_a_short_loop_and_campus_has_a_long_one_with_gps():
    office = load_world(WORLDS / "office.yaml")
    assert office.default_route == "loop" and not office.gps.enabled
    assert 60.0 <= _plan(office, "loop").duration_s <= 120.0
    campus = load_world(WORLDS / "campus.yaml")
    assert campus.gps.enabled
    lengths = {r: np.abs(_plan(campus, r).step_distance_m).sum() for r in campus.routes}
    assert max(lengths.values()) >= 1000.0 and min(lengths.values()) < 200.0


def test_defaults_keep_the_heading_change_per_scan_below_4_5_degrees():
    world = load_world(WORLDS / "office.yaml")
    per_scan_deg = math.degrees(world.robot.max_turn_rate_radps / world.lidar.rate_hz)
    assert per_scan_deg <= 4.5
    assert world.lidar.beams == 720 and world.lidar.fov_deg == 360


def test_the_resolved_config_reads_back_as_the_same_world():
    world = load_world(WORLDS / "campus.yaml")
    again = world_from_dict(yaml.safe_load(world_to_yaml(world)), "<resolved>")
    assert again == world


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        (
            "start: [2, 2]",
            "start: [2, 2]\n    speed: 3",
            "routes.r: unknown key 'speed' (allowed here:",
        ),
        (
            "gps_origin: {lat_deg: 47.0",
            "gps_origin: {lat_deg: north",
            "gps_origin.lat_deg: Input should be a valid number",
        ),
        (
            "{type: goto, to: [5, 2]}",
            "{type: jump, to: [5, 2]}",
            "routes.r.segments[0]: Input tag 'jump'",
        ),
        (
            "{type: goto, to: [5, 2]}",
            "{type: goto, to: [5, 0.05]}",
            "routes.r.segments[0].to: the waypoint (5.0, 0.05) is inside walls[0]",
        ),
        (
            "{type: goto, to: [5, 2]}",
            "{type: goto, to: [5, 0.3]}",
            "routes.r.segments[0].to: the waypoint (5.0, 0.3) is 0.200 m from walls[0]",
        ),
        (
            "{type: goto, to: [5, 2]}",
            "{type: repeat, times: 2, segments: [{type: goto, to: [5, 0]}]}",
            "routes.r.segments[0].segments[0].to: the waypoint",
        ),
        (
            "{type: goto, to: [5, 2]}",
            "{type: goto, to: [5]}",
            "routes.r.segments[0].to: expected a pair [x, y]; value 2 is missing",
        ),
        (
            "routes:",
            "lidar: {min_range_m: 5, max_range_m: 4}\nroutes:",
            "lidar: min_range_m 5.0 must be below max_range_m 4.0",
        ),
        ("gps_origin: {lat_deg: 47.0, lon_deg: 8.0}", "", "gps_origin: a required key is missing"),
        (
            "routes:",
            "gps: {rate_hz: 3}\nroutes:",
            "gps.rate_hz: 3 Hz does not divide the simulation rate 50 Hz",
        ),
        (
            "routes:",
            "gps: {rate_hz: 20}\nroutes:",
            "gps.rate_hz: Input should be less than or equal to 10",
        ),
        (
            "routes:",
            "lidar: {range_noise_sigma_m: -0.1}\nroutes:",
            "lidar.range_noise_sigma_m: Input should be greater than or equal to 0",
        ),
        (
            "routes:",
            "robot: {max_speed_mps: .inf}\nroutes:",
            "robot.max_speed_mps: Input should be a finite number",
        ),
        (
            "  walls:",
            "  polygons:\n    - points: [[0, 0], [1, 1], [1, 0], [0, 1]]\n  walls:",
            "geometry.polygons[0]: the polygon's edges 0 and 2 cross",
        ),
        (
            "start: [2, 2]",
            "start: [2, 2]\n    sensors: {lidar: {range_m: 20}}",
            "routes.r.sensors.lidar: unknown key 'range_m' (allowed here: beams,",
        ),
        (
            "start: [2, 2]",
            "start: [2, 2]\n    sensors: {lidar: {max_range_m: 0.05}}",
            "routes.r.sensors.lidar: min_range_m 0.1 must be below max_range_m 0.05",
        ),
        (
            "start: [2, 2]",
            "start: [2, 2]\n    sensors: {lidar: {beams: many}}",
            "routes.r.sensors.lidar.beams: Input should be a valid integer",
        ),
        (
            "start: [2, 2]",
            "start: [2, 2]\n    sensors: {lidar: {rate_hz: 7}}",
            "routes.r.sensors.lidar.rate_hz: 7 Hz does not divide the simulation rate 50 Hz",
        ),
        (
            "start: [2, 2]",
            "start: [2, 2]\n    sensors: {gps: {sigma_m: 5}}",
            "routes.r.sensors: unknown key 'gps' (allowed here: lidar, wheel_odometry)",
        ),
    ],
)
def test_a_bad_world_file_names_the_file_the_key_path_and_the_reason(tmp_path, old, new, expected):
    assert old in MINIMAL
    path = _write(tmp_path, MINIMAL.replace(old, new, 1))
    with pytest.raises(ConfigError) as error:
        load_world(path)
    assert str(error.value).startswith(f"{path}: ")
    assert expected in str(error.value)


def test_a_minimal_world_fills_in_the_defaults(tmp_path):
    world = load_world(_write(tmp_path, MINIMAL))
    assert world.name == "bad" and world.lidar.beams == 720 and world.gps.sigma_m == 2.0


def test_unreadable_or_malformed_files_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read the world file"):
        load_world(tmp_path / "missing.yaml")
    with pytest.raises(
        ConfigError, match=r"not valid YAML \(line 3, column 1\): expected ',' or ']'"
    ):
        load_world(_write(tmp_path, "routes:\n  - [unclosed\n"))
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_world(_write(tmp_path, "- 1\n- 2\n"))


def test_the_example_in_the_worlds_readme_is_a_valid_world_that_drives_clear():
    text = (WORLDS / "README.md").read_text()
    example = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    world = world_from_dict(yaml.safe_load(example), "worlds/README.md", "example")
    trajectory = _plan(world, "square")
    assert trajectory.collision is None and trajectory.duration_s > 30
    assert len(world.geometry.obstacles()) == 4 + 3 + 1 + 1


def test_a_route_overrides_only_the_sensor_keys_it_names_and_only_on_that_route():
    campus = load_world(WORLDS / "campus.yaml")
    drift = campus.for_route("drift")
    assert (drift.lidar.max_range_m, drift.lidar.beams) == (25.0, 360)
    assert drift.lidar.range_noise_sigma_m == campus.lidar.range_noise_sigma_m  # not named
    # the wheels' radius difference is named; their random walk is the world's
    assert (drift.wheel_odometry.scale_error_left, drift.wheel_odometry.scale_error_right) == (
        -0.001,
        0.001,
    )
    assert (
        drift.wheel_odometry.wheel_noise_per_sqrt_m == campus.wheel_odometry.wheel_noise_per_sqrt_m
    )
    assert campus.wheel_odometry.scale_error_left == 0.0
    assert campus.lidar.max_range_m == 80.0 and campus.for_route("short") is campus
    assert drift.for_route("drift") == drift  # idempotent
    with pytest.raises(ConfigError, match="has no route 'nowhere'; it has: long_loop"):
        campus.for_route("nowhere")
