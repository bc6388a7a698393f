"""The 2D lidar: exact ray ranges, marked invalid beams, noise, dropouts, big batches."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sim_worlds import ROOM_X_M, ROOM_Y_M, box_room

from sim.world.config import LidarConfig
from sim.world.lidar import MAX_RAYS_PER_BATCH, Lidar
from sim.world.physics import PhysicsClient, build_world


def _lidar(world, **lidar) -> tuple[Lidar, object]:
    client = PhysicsClient()
    build_world(client, world.geometry.obstacles())
    return Lidar(client, LidarConfig(**lidar)), client


def _box_room_ranges(pose: np.ndarray, angles_base_rad: np.ndarray) -> np.ndarray:
    """Distances from (x, y) to the room's inner faces along each beam."""
    x, y, theta = pose
    c, s = np.cos(theta + angles_base_rad), np.sin(theta + angles_base_rad)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (ROOM_X_M - x) / c, np.where(c < 0, -x / c, np.inf))
        ty = np.where(s > 0, (ROOM_Y_M - y) / s, np.where(s < 0, -y / s, np.inf))
    return np.minimum(tx, ty)


@pytest.mark.parametrize("mount_yaw_deg", [0.0, 37.0])
def test_ranges_in_a_box_room_equal_the_analytic_distances(mount_yaw_deg):
    lidar, client = _lidar(
        box_room(), range_noise_sigma_m=0.0, mount_yaw_deg=mount_yaw_deg, min_range_m=0.0
    )
    rng = np.random.default_rng(0)
    for pose in ([3.3, 2.1, 0.0], [8.7, 5.2, 2.5], [0.5, 0.4, -1.9]):
        pose = np.array(pose)
        ranges = lidar.scan(pose, rng)
        expected = _box_room_ranges(pose, lidar.angles_rad)
        assert np.all(np.isfinite(ranges))
        assert np.max(np.abs(ranges - expected)) < 1e-6
    client.disconnect()


def test_a_full_circle_has_720_distinct_beams_and_a_fan_includes_its_edges():
    full = LidarConfig().angles_rad()
    assert len(full) == 720 and full[0] == -math.pi and full[-1] < math.pi - 1e-9
    fan = LidarConfig(beams=181, fov_deg=180, mount_yaw_deg=90).angles_rad()
    assert fan[0] == pytest.approx(0.0) and fan[-1] == pytest.approx(math.pi)


def test_beams_beyond_max_range_or_inside_min_range_are_marked_not_faked():
    lidar, client = _lidar(box_room(), range_noise_sigma_m=0.0, max_range_m=4.0, min_range_m=1.0)
    pose = np.array([0.6, 3.0, 0.0])  # west wall 0.6 m away, east wall 9.4 m away
    ranges = lidar.scan(pose, np.random.default_rng(0))
    expected = _box_room_ranges(pose, lidar.angles_rad)
    valid = (expected >= 1.0) & (expected < 4.0)
    assert 0 < valid.sum() < len(valid) - 100
    assert np.all(np.isinf(ranges[~valid]))
    assert np.max(np.abs(ranges[valid] - expected[valid])) < 1e-6
    client.disconnect()


def test_obstacles_below_the_lidar_are_not_seen():
    world = box_room(
        geometry={"boxes": [{"center": [5.0, 3.0], "size_m": [1.0, 1.0], "height_m": 0.3}]}
    )
    lidar, client = _lidar(world, range_noise_sigma_m=0.0, mount_height_m=0.5)
    assert np.all(np.isinf(lidar.scan(np.array([2.0, 3.0, 0.0]), np.random.default_rng(0))))
    client.disconnect()


def test_range_noise_has_the_configured_sigma_and_dropouts_their_rate():
    lidar, client = _lidar(box_room(), range_noise_sigma_m=0.05, dropout_probability=0.2)
    pose = np.array([4.0, 3.0, 0.3])
    expected = _box_room_ranges(pose, lidar.angles_rad)
    rng = np.random.default_rng(1)
    scans = np.array([lidar.scan(pose, rng) for _ in range(40)])
    dropped = np.isinf(scans)
    assert dropped.mean() == pytest.approx(0.2, abs=0.02)
    errors = (scans - expected)[~dropped]
    assert errors.std() == pytest.approx(0.05, rel=0.05)
    assert abs(errors.mean()) < 0.002
    client.disconnect()


def test_more_beams_than_one_pybullet_batch_are_cast_in_several():
    beams = MAX_RAYS_PER_BATCH + 1000
    lidar, client = _lidar(box_room(), beams=beams, range_noise_sigma_m=0.0)
    pose = np.array([5.0, 3.0, 0.1])
    ranges = lidar.scan(pose, np.random.default_rng(0))
    assert ranges.shape == (beams,)
    assert np.max(np.abs(ranges - _box_room_ranges(pose, lidar.angles_rad))) < 1e-6
    client.disconnect()


def test_a_world_too_big_for_one_pybullet_mesh_is_split_and_entirely_visible():
    trees = {
        "center": [0.0, 0.0],
        "radius_m": 0.3,
        "grid": {"count": [1000, 1], "step_m": [2.0, 0]},
    }
    world = box_room(
        geometry={"cylinders": [trees]},
        routes={"r": {"start": [1, 5], "segments": [{"type": "wait", "seconds": 1}]}},
    )
    client = PhysicsClient()
    bodies = build_world(client, world.geometry.obstacles())
    assert len(bodies) == 2
    for x in (0.0, 1000.0, 1998.0):  # first, middle, last tree
        hit = client.rayTestBatch([[x, 5.0, 0.5]], [[x, -5.0, 0.5]])[0]
        # the trunk is a polygon inscribed in the circle, within 5 mm of it
        assert hit[0] in bodies and hit[2] * 10.0 == pytest.approx(5.0 - 0.3, abs=0.005)
    client.disconnect()
