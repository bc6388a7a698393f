"""The front-end on recorded logs: derived settings, config merging, the wide loop search."""

import dataclasses
import math

import numpy as np
import pytest
import yaml
from carmen_synthetic import cast, route, write_corrected_log

from frontends.carmen import read_carmen_log
from frontends.config import FrontEndConfig, merge_config, read_frontend_overrides
from frontends.correlative import (
    CorrelativeGrid,
    correlative_search,
    exhaustive_search,
    score_placement,
)
from frontends.loop_closure import LoopClosureVerifier
from frontends.pipeline import FrontEnd
from frontends.point_to_line import align_point_to_line, line_map
from frontends.relative_uncertainty import RelativeUncertainty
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


_ANGLES = np.radians(np.arange(-90, 90, 1.0))


def _room_points(pose, angles=_ANGLES):
    r = cast(pose, angles, 30.0)
    ok = r < 30.0
    return np.column_stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok])])


def test_correlative_search_finds_a_pose_far_off_its_prior():
    map_pose, scan_pose = np.array([0.0, 0.0, 0.3]), np.array([1.2, -0.5, 0.5])
    map_xy = SE2.from_array(map_pose) @ _room_points(map_pose)
    truth = SE2.from_array(scan_pose)
    prior = truth @ SE2(1.5, -1.0, math.radians(20.0))  # 1.8 m and 20° off
    grid = CorrelativeGrid(map_xy, 0.1)
    best = correlative_search(_room_points(scan_pose), grid, prior, 3.0, math.radians(30.0))[0]
    off = truth.inverse() @ best.T
    # measured: 4 cm and 0.5°, within a cell and a rotation step
    assert math.hypot(off.x, off.y) < 0.15 and abs(off.theta) < math.radians(1.5)
    polished = align_point_to_line(_room_points(scan_pose), line_map(map_xy), best.T)
    off = truth.inverse() @ polished.T
    # noise-free: the polish lands on the pose (measured 2e-4 m: normals of sampled corners)
    assert math.hypot(off.x, off.y) < 3e-3 and abs(off.theta) < 1e-3


def test_branch_and_bound_scores_the_best_placement_of_the_whole_window():
    rng = np.random.default_rng(7)
    map_pose = np.array([0.5, 0.0, 0.0])
    map_xy = _room_points(map_pose) @ SE2.from_array(map_pose).as_matrix()[:2, :2].T + map_pose[:2]
    grid = CorrelativeGrid(map_xy, 0.2)
    for _ in range(6):
        pose = np.array([rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5)])
        scan = _room_points(pose) + rng.normal(0.0, 0.02, (180, 2))[: len(_room_points(pose))]
        prior = SE2.from_array(pose) @ SE2(rng.uniform(-1, 1), rng.uniform(-1, 1), 0.1)
        found = correlative_search(scan, grid, prior, 1.5, math.radians(10.0), peaks=3)
        every = exhaustive_search(scan, grid, prior, 1.5, math.radians(10.0))
        # exact: the same score as scoring every placement (ties may sit elsewhere)
        assert found[0].score == pytest.approx(every.score, abs=1e-12)
        assert all(p.score >= 0.8 * found[0].score for p in found)  # the aliases kept


def test_a_placement_is_scored_as_the_search_scores_it():
    map_pose, scan_pose = np.array([0.0, 0.0, 0.3]), np.array([1.2, -0.5, 0.5])
    grid = CorrelativeGrid(SE2.from_array(map_pose) @ _room_points(map_pose), 0.1)
    scan = _room_points(scan_pose)
    prior = SE2.from_array(scan_pose) @ SE2(0.4, -0.3, 0.1)
    for peak in correlative_search(scan, grid, prior, 1.0, math.radians(10.0), peaks=3):
        assert score_placement(scan, grid, peak.T) == pytest.approx(peak.score, abs=1e-12)
    assert score_placement(scan, grid, SE2(500.0, 0.0, 0.0)) == 0.0  # off the grid


def _corridor(length_m=30.0, width_m=2.0, spacing_m=0.05):
    """Two long walls and the doorframes every 3 m that give the axis its weak information."""
    x = np.arange(0.0, length_m, spacing_m)
    walls = [np.column_stack([x, np.full_like(x, y)]) for y in (-width_m / 2, width_m / 2)]
    frames = [
        np.column_stack([np.full(6, d), -width_m / 2 - np.linspace(0.0, 0.25, 6)])
        for d in np.arange(1.5, length_m, 3.0)
    ]
    return np.concatenate(walls + frames)


def test_a_second_minimum_is_told_apart_by_the_closures_own_covariance():
    # along a corridor a closure claims centimetres; its next minimum half a metre along
    # the axis (a fixed 0.5 m would call 0.49 m the same) is a different pose by that claim
    world = _corridor()
    lines = line_map(world)
    scan = world[(world[:, 0] > 9.0) & (world[:, 0] < 15.0)] - [12.0, 0.0]
    scan = scan + np.random.default_rng(5).normal(0.0, 0.01, scan.shape)  # 1 cm range noise
    truth = SE2(12.0, 0.0, 0.0)
    best = align_point_to_line(scan, lines, truth)
    assert best.converged
    verifier = LoopClosureVerifier(FrontEndConfig().loop_closure, 30.0)
    sigma_axis = math.sqrt(verifier._covariance(best.covariance())[0, 0])
    assert sigma_axis < 0.035  # measured 0.012 m: 0.49 m is ~40σ, far beyond χ²₃'s 4.03σ
    shifted = align_point_to_line(scan, lines, truth @ SE2(0.49, 0.0, 0.0), iterations=0)
    same = align_point_to_line(scan, lines, truth @ SE2(0.5 * sigma_axis, 0.0, 0.0), iterations=0)
    assert verifier._distinct(best, dataclasses.replace(best, T=shifted.T))
    assert not verifier._distinct(best, dataclasses.replace(best, T=same.T))


def _chain_poses(steps):
    poses = [np.zeros(3)]
    for s in steps:
        poses.append(compose_batch(poses[-1], s))
    return np.array(poses)


def test_chain_uncertainty_sums_each_steps_largest_direction_and_lever_arm():
    rng = np.random.default_rng(3)
    steps = np.column_stack(
        [rng.uniform(0.2, 1.0, 40), rng.normal(0, 0.1, 40), rng.normal(0, 0.3, 40)]
    )
    poses = _chain_poses(steps)
    covariances = [np.diag(rng.uniform(1e-4, 1e-3, 3)) for _ in steps]
    uncertainty = RelativeUncertainty()
    for cov in covariances:
        uncertainty.add_step(cov)
    i, k = 5, 33
    s2, v = uncertainty.chain(poses[:, :2], k)
    # direct: Jacobian of p_k (in the world) with respect to each step's (x, y, θ) error
    total, bound = np.zeros((2, 2)), 0.0
    for j in range(i + 1, k + 1):
        theta = poses[j - 1][2]
        R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        d = poses[k][:2] - poses[j][:2]
        J = np.column_stack([R, [-d[1], d[0]]])
        total += J @ covariances[j - 1] @ J.T
        bound += covariances[j - 1][:2, :2].max() + covariances[j - 1][2, 2] * (d @ d)
    assert s2[i] == pytest.approx(bound, rel=1e-12)
    assert np.linalg.eigvalsh(total)[-1] <= s2[i]  # an upper bound of the exact largest
    assert v[i] == pytest.approx(sum(c[2, 2] for c in covariances[i:k]))
    assert s2[k] == 0.0 and v[k] == 0.0


def test_a_closure_ties_the_newest_keyframe_to_the_place_it_closed():
    # a 60-keyframe loop around a 10 m square: keyframe 59 back beside keyframe 0
    n = 60
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    xy = np.column_stack([5 * np.cos(t), 5 * np.sin(t)])
    step = np.diag([1e-4, 1e-4, 1e-5])
    closure = np.diag([4e-6, 4e-6, 1e-7])
    uncertainty = RelativeUncertainty()
    for _ in range(n - 1):
        uncertainty.add_step(step)
    chain_s2, _ = uncertainty.chain(xy)
    uncertainty.add_closure(1, 57, closure)
    s2, v = uncertainty.to_newest(xy)
    lever = np.sum((xy - xy[59]) ** 2, axis=1)
    # keyframe 0: back along the chain to 57, the closure, one step back to 0
    via = (
        2 * 1e-4
        + 1e-5 * (lever[58] + lever[59])  # steps 58, 59
        + 4e-6
        + 1e-7 * max(lever[1], lever[57])  # the closure
        + 1e-4
        + 1e-5 * lever[1]  # step 1 (between 0 and 1)
    )
    assert s2[0] == pytest.approx(via, rel=1e-9)
    assert s2[0] < 0.02 * chain_s2[0]  # the chain alone: around the whole square
    assert v[0] == pytest.approx(3 * 1e-5 + 1e-7)
    assert np.all(s2 <= chain_s2 + 1e-15)
    # a closure the gate has not admitted ties nothing
    np.testing.assert_allclose(uncertainty.to_newest(xy, np.array([False]))[0], chain_s2)


def test_relative_uncertainty_bounds_the_exact_marginal_of_a_graph_with_loops():
    """Against the first-order marginal covariance of a pose graph (three laps of a circle,
    closures between the laps): an upper bound at every keyframe, and not a loose one."""
    rng = np.random.default_rng(11)
    per_lap, laps = 24, 3
    n = per_lap * laps
    t = 2 * math.pi * np.arange(n) / per_lap
    truth = np.column_stack([4 * np.cos(t), 4 * np.sin(t), t + math.pi / 2])
    steps = between_batch(truth[:-1], truth[1:])
    step_cov = [np.diag([*rng.uniform(2e-4, 6e-4, 2), rng.uniform(1e-5, 4e-5)]) for _ in steps]
    closures = [(j, j + per_lap) for j in range(2, n - per_lap, 5)]
    closure_cov = np.diag([1e-5, 1e-5, 1e-6])
    uncertainty = RelativeUncertainty()
    for cov in step_cov:
        uncertainty.add_step(cov)
    for i, k in closures:
        uncertainty.add_closure(i, k, closure_cov)
    s2, v = uncertainty.to_newest(truth[:, :2])
    # the exact first-order marginal: information of every factor at the truth (residual
    # [R_aᵀ(p_b - p_a), θ_b - θ_a] minus the measurement, covariance in a's frame), keyframe
    # i held fixed, the covariance of the newest keyframe's pose
    edges = [(j, j + 1, c) for j, c in enumerate(step_cov)]
    edges += [(i, k, closure_cov) for i, k in closures]
    information = np.zeros((3 * n, 3 * n))
    for a, b, cov in edges:
        J = np.zeros((3, 3 * n))
        J[:, 3 * a : 3 * a + 3], J[:, 3 * b : 3 * b + 3] = _between_jacobians(truth[a], truth[b])
        information += J.T @ np.linalg.inv(cov) @ J
    for i in range(0, n - 1, 7):
        free = np.setdiff1d(np.arange(3 * n), np.arange(3 * i, 3 * i + 3))
        covariance = np.linalg.inv(information[np.ix_(free, free)])[-3:, -3:]
        exact_xy = np.linalg.eigvalsh(covariance[:2, :2])[-1]
        assert exact_xy <= s2[i] * (1 + 1e-9) and covariance[2, 2] <= v[i] * (1 + 1e-9)
        # measured: the bound is 1.1-4.8x the exact variance (paths fused, λ_max summed)
        assert s2[i] < 8.0 * exact_xy and v[i] < 8.0 * covariance[2, 2]


def _between_jacobians(pose_a, pose_b):
    """∂r/∂pose_a and ∂r/∂pose_b (world-frame x, y, θ) of r = [R_aᵀ(p_b - p_a), θ_b - θ_a]."""
    c, s = math.cos(pose_a[2]), math.sin(pose_a[2])
    Rt = np.array([[c, s], [-s, c]])
    d = pose_b[:2] - pose_a[:2]
    A, B = np.zeros((3, 3)), np.zeros((3, 3))
    A[:2, :2], B[:2, :2] = -Rt, Rt
    A[:2, 2] = -Rt @ np.array([-d[1], d[0]])
    A[2, 2], B[2, 2] = -1.0, 1.0
    return A, B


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
