"""The simulation's event stream: rates, time order, consistency with the ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from sim_worlds import box_room

from sim.errors import SimError
from sim.world.events import Collision, GpsFix, GroundTruth, LidarScan, WheelOdometry
from sim.world.gps import geodetic_to_enu
from sim.world.simulation import Simulation

GPS_ON = {"enabled": True, "rate_hz": 2, "sigma_m": 1.0}


def _events(world, route=None, seed=0):
    with Simulation(world, route, seed) as sim:
        return sim, list(sim.run())


def _by_kind(events, kind):
    return [event for event in events if isinstance(event, kind)]


def test_events_come_in_time_order_at_their_rates():
    sim, events = _events(box_room(gps=GPS_ON))
    times = [event.t_s for event in events]
    assert times == sorted(times)
    duration = sim.duration_s
    assert len(_by_kind(events, GroundTruth)) == round(duration * 50) + 1
    assert len(_by_kind(events, WheelOdometry)) == round(duration * 50) + 1
    scans = _by_kind(events, LidarScan)
    assert len(scans) == int(duration * 10) + 1
    assert np.allclose(np.diff([scan.t_s for scan in scans]), 0.1)
    assert len(_by_kind(events, GpsFix)) == int(duration * 2) + 1
    assert not _by_kind(events, Collision)


def test_scans_and_fixes_are_taken_at_the_ground_truth_pose_of_their_time():
    world = box_room(gps=GPS_ON, lidar={"range_noise_sigma_m": 0.0})
    with Simulation(world) as sim:
        events = list(sim.run())
        truth = {event.t_s: event.pose for event in _by_kind(events, GroundTruth)}
        for scan in _by_kind(events, LidarScan)[::7]:
            pose = truth[scan.t_s]
            x, y, theta = sim.ground_truth_at(scan.t_s)
            assert np.allclose([x, y], pose[:2], atol=1e-12) and -np.pi <= theta < np.pi
            assert abs(np.angle(np.exp(1j * (theta - pose[2])))) < 1e-12
            assert np.allclose(scan.ranges_m, sim.lidar.true_ranges_m(pose), rtol=0, atol=1e-9)
            assert scan.angles_rad.shape == scan.ranges_m.shape == (720,)
    origin = world.gps_origin
    for fix in _by_kind(events, GpsFix):
        east, north, _ = geodetic_to_enu(fix.lat_deg, fix.lon_deg, fix.alt_m, origin)
        assert np.hypot(east - truth[fix.t_s][0], north - truth[fix.t_s][1]) < 5.0 * fix.sigma_m


def test_ground_truth_between_steps_is_interpolated_and_outside_the_run_refused():
    with Simulation(box_room()) as sim:
        a, b = sim.ground_truth_at(1.00), sim.ground_truth_at(1.02)
        assert np.allclose(sim.ground_truth_at(1.01), 0.5 * (a + b))
        with pytest.raises(SimError, match="outside the run"):
            sim.ground_truth_at(sim.duration_s + 1.0)


def test_a_collision_is_the_last_event_and_the_robot_stays_clear_of_the_wall():
    walls = [*box_room().geometry.model_dump()["walls"], {"start": [5.0, 0.0], "end": [5.0, 6.0]}]
    route = {"start": [2.0, 2.0], "segments": [{"type": "goto", "to": [8.0, 2.0]}]}
    _, events = _events(box_room(geometry={"walls": walls}, routes={"r": route}))
    assert isinstance(events[-1], Collision) and events[-1].obstacle == "walls[4]"
    assert events[-1].pose[0] < 5.0 - 0.1 - 0.3
    assert events[-1].t_s > events[-2].t_s


def test_simulations_side_by_side_do_not_disturb_each_other():
    world_a = box_room(gps=GPS_ON)
    world_b = box_room(geometry={"boxes": [{"center": [5.0, 3.0], "size_m": [1.0, 1.0]}]})
    _, alone = _events(world_a, seed=4)
    with Simulation(world_a, seed=4) as sim_a, Simulation(world_b, seed=4) as sim_b:
        interleaved = []
        for event_a, _event_b in zip(sim_a.run(), sim_b.run(), strict=False):
            interleaved.append(event_a)
    scans_alone = [e.ranges_m for e in _by_kind(alone, LidarScan)]
    scans_together = [e.ranges_m for e in _by_kind(interleaved, LidarScan)]
    assert len(scans_together) > 10
    assert all(np.array_equal(a, b) for a, b in zip(scans_alone, scans_together, strict=False))


def test_each_sensor_has_its_own_random_stream():
    _, with_gps = _events(box_room(gps=GPS_ON), seed=2)
    _, without = _events(box_room(), seed=2)
    scans = [[e.ranges_m for e in _by_kind(run, LidarScan)] for run in (with_gps, without)]
    assert all(np.array_equal(a, b) for a, b in zip(*scans, strict=True))


def test_a_closed_simulation_refuses_to_run():
    sim = Simulation(box_room())
    sim.close()
    sim.close()
    with pytest.raises(SimError, match="closed"):
        next(sim.run())


def test_an_unknown_route_names_the_known_ones():
    with pytest.raises(SimError, match="no route 'nope'; it has: short"):
        Simulation(box_room(), route="nope")


def test_rays_never_hit_the_robot_itself():
    """The robot body has no collision shape: in an empty world every beam is out of range."""
    _, events = _events(box_room(geometry={}, lidar={"max_range_m": 5.0}))
    scans = _by_kind(events, LidarScan)
    assert len(scans) > 100 and all(np.all(np.isinf(scan.ranges_m)) for scan in scans)


def test_event_headings_are_wrapped():
    _, events = _events(box_room())
    headings = [e.pose[2] for e in events if isinstance(e, GroundTruth | WheelOdometry)]
    assert min(headings) >= -np.pi and max(headings) < np.pi
    assert max(np.abs(headings)) > 3.0  # the route faces west at times
