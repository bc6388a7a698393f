"""The front-end on recorded logs: derived settings, config merging, the wide loop search."""

import math

import numpy as np
import pytest
import yaml
from carmen_synthetic import cast, route, write_corrected_log

from frontends.carmen import read_carmen_log
from frontends.config import FrontEndConfig, merge_config, read_frontend_overrides
from frontends.correlative import correlative_search, likelihood_grid
from frontends.pipeline import FrontEnd, _ChainSums
from frontends.point_to_line import align_point_to_line, line_map
from frontends.sensor_profile import config_for_log, sensor_profile
from linslam.errors import InputError
from linslam.se2 import SE2, between_batch, compose_batch


@pytest.fixture(scope="module")
def room_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("room") / "room-corrected.log"
    return write_corrected_log(path, route(100, laps=1.5), odometry_noise=(0.02, 0.01))


def test_settings_come_from_the_log(room_log):
    log = read_carmen_log(room_log.path)
    profile = sensor_profile(log)
    ranges = log.ranges_m[np.isfinite(log.ranges_m)]
    assert profile.beams == 180
    assert profile.angular_resolution_rad == pytest.approx(math.radians(1.0))
    assert profile.range_p99_m == pytest.approx(np.percentile(ranges, 99))
    config, _ = config_for_log(log)
    assert config.odometry.max_range_m == pytest.approx(profile.range_p99_m)
    assert config.odometry.voxel_size_m == pytest.approx(profile.range_p99_m / 100)
    assert config.odometry.point_to_line and config.loop_closure.wide_search
    assert config.loop_closure.radius_m == pytest.approx(profile.range_median_m)


def test_a_user_config_overrides_only_what_it_names(room_log, tmp_path):
    log = read_carmen_log(room_log.path)
    derived, _ = config_for_log(log)
    path = tmp_path / "user.yaml"
    path.write_text(yaml.safe_dump({"keyframes": {"distance_m": 0.8}}))
    config, _ = config_for_log(log, read_frontend_overrides(path))
    assert config.keyframes.distance_m == 0.8
    assert config.odometry == derived.odometry  # the sensor-derived ranges stay
    assert config.loop_closure == derived.loop_closure
    path.write_text(yaml.safe_dump({"odometry": {"max_range": 3}}))
    with pytest.raises(InputError, match="max_range"):
        read_frontend_overrides(path)
    with pytest.raises(InputError, match="greater than 0"):
        merge_config(FrontEndConfig(), {"odometry": {"voxel_size_m": -1}})


def test_correlative_search_finds_a_pose_far_off_its_prior():
    angles = np.radians(np.arange(-90, 90, 1.0))
    map_pose, scan_pose = np.array([0.0, 0.0, 0.3]), np.array([1.2, -0.5, 0.5])

    def points(pose):
        r = cast(pose, angles, 30.0)
        ok = r < 30.0
        return np.column_stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok])])

    map_xy = SE2.from_array(map_pose) @ points(map_pose)
    truth = SE2.from_array(scan_pose)
    prior = truth @ SE2(1.5, -1.0, math.radians(20.0))  # 1.8 m and 20° off
    grid = likelihood_grid(map_xy, 0.1, 0.0)
    best = correlative_search(points(scan_pose), grid, prior, 3.0, math.radians(30.0))[0]
    off = truth.inverse() @ best.T
    assert math.hypot(off.x, off.y) < 0.15 and abs(off.theta) < math.radians(1.5)
    polished = align_point_to_line(points(scan_pose), line_map(map_xy), best.T)
    off = truth.inverse() @ polished.T
    # noise-free: the polish lands on the pose (measured 2e-4 m: normals of sampled corners)
    assert math.hypot(off.x, off.y) < 3e-3 and abs(off.theta) < 1e-3


def test_chain_sums_equal_first_order_compounding():
    rng = np.random.default_rng(3)
    steps = np.column_stack(
        [rng.uniform(0.2, 1.0, 40), rng.normal(0, 0.1, 40), rng.normal(0, 0.3, 40)]
    )
    poses = [np.zeros(3)]
    for s in steps:
        poses.append(compose_batch(poses[-1], s))
    covariances = [np.diag(rng.uniform(1e-4, 1e-3, 3)) for _ in steps]
    chain = _ChainSums()
    chain.add(SE2.from_array(poses[0]), None)
    for pose, cov in zip(poses[1:], covariances, strict=True):
        chain.add(SE2.from_array(pose), cov)
    i, k = 5, 33
    # direct: Jacobian of p_k (in the world) with respect to each step's (x, y, θ) error
    total = np.zeros((2, 2))
    for j in range(i + 1, k + 1):
        theta = poses[j - 1][2]
        R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        d = poses[k][:2] - poses[j][:2]
        J = np.column_stack([R, [-d[1], d[0]]])
        total += J @ covariances[j - 1] @ J.T
    np.testing.assert_allclose(chain._xy(i, k), total, rtol=1e-9, atol=1e-12)
    assert chain.covariance(i, k)[2, 2] == pytest.approx(sum(c[2, 2] for c in covariances[i:k]))
    assert chain.largest_xy_variance(k)[i] == pytest.approx(np.linalg.eigvalsh(total)[-1])


def test_two_laps_of_a_room_close_their_loops_against_the_reference(room_log):
    from linslam.online import GatedBackEnd
    from linslam.outliers import OutlierOptions
    from sim.harness.metrics import absolute_trajectory_error

    log = read_carmen_log(room_log.path)
    config, _ = config_for_log(log)
    backend = GatedBackEnd("linear", OutlierOptions())
    frontend = FrontEnd(config, backend)
    wheel = log.wheel_at_scans()
    for s, t_s in enumerate(log.scan_times_s):
        frontend.process_scan(float(t_s), log.ranges_m[s], log.angles_rad, wheel[s])
    backend.finish()
    truth = log.truth_poses[[kf.scan_index for kf in frontend.keyframes]]
    admitted = [c for c, r in zip(frontend.closures, backend.closures, strict=True) if r.in_solver]
    assert len(admitted) >= 24  # measured: 48 of 48 sent
    for closure in admitted:
        err = between_batch(
            between_batch(truth[closure.i], truth[closure.k]), closure.T_ik.as_array()
        )
        # measured: at most 3.3 mm and 0.012° (noise-free ranges)
        assert math.hypot(err[0], err[1]) < 0.01 and abs(err[2]) < math.radians(0.04)
    ate = absolute_trajectory_error(truth, backend.estimate())
    odometry = absolute_trajectory_error(truth, frontend.keyframe_odometry_poses)
    # measured: 0.0245 m, as the odometry's: the second half-lap sees the same exact scans
    # as the first, so its registrations repeat the first lap's errors and the closures,
    # exact as they are, agree with both
    assert ate < 0.075 and ate <= 1.01 * odometry
