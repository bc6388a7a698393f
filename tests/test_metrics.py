"""ATE and RPE in SE(2) agree with evo's APE and RPE on the same trajectories."""

from __future__ import annotations

import math

import evo.core.metrics as evo_metrics
import evo.core.trajectory as evo_trajectory
import numpy as np
import pytest

from linslam.errors import InputError
from linslam.se2 import SE2, align_batch, between_batch, compose_batch
from sim.harness.metrics import (
    absolute_trajectory_error,
    relative_pose_error,
    rigid_alignment,
    translation_errors,
)


def _random_walk(rng: np.random.Generator, n: int) -> np.ndarray:
    steps = np.column_stack(
        [rng.uniform(0.2, 0.6, n), rng.normal(0, 0.05, n), rng.normal(0, 0.2, n)]
    )
    poses = np.zeros((n, 3))
    for k in range(1, n):
        poses[k] = compose_batch(poses[k - 1], steps[k])
    return poses


def _noisy(rng: np.random.Generator, poses: np.ndarray, sigma: float) -> np.ndarray:
    drift = np.cumsum(rng.normal(0, sigma, poses.shape), axis=0)
    return poses + drift


def _evo(poses: np.ndarray):
    n = len(poses)
    xyz = np.column_stack([poses[:, :2], np.zeros(n)])
    half = poses[:, 2] / 2
    quat_wxyz = np.column_stack([np.cos(half), np.zeros(n), np.zeros(n), np.sin(half)])
    return evo_trajectory.PoseTrajectory3D(xyz, quat_wxyz, np.arange(n, dtype=float))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ate_equals_evo_ape_translation_after_se3_alignment(seed):
    rng = np.random.default_rng(seed)
    truth = _random_walk(rng, 120)
    # an estimate in another frame, with drift
    estimate = align_batch(_noisy(rng, truth, 0.02), SE2.from_xy_theta(5.0, -3.0, 2.0))
    ref, est = _evo(truth), _evo(estimate)
    est.align(ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    ours = absolute_trajectory_error(truth, estimate)
    assert ours == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
    errors = translation_errors(truth, estimate)
    np.testing.assert_allclose(errors, ape.error, rtol=1e-9, atol=1e-12)


def test_ate_without_alignment_equals_evo_ape_unaligned():
    rng = np.random.default_rng(3)
    truth = _random_walk(rng, 80)
    estimate = _noisy(rng, truth, 0.05)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((_evo(truth), _evo(estimate)))
    ours = absolute_trajectory_error(truth, estimate, align=False)
    assert ours == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)


@pytest.mark.parametrize("delta", [1, 3])
def test_rpe_equals_evo_rpe_translation_and_rotation(delta):
    rng = np.random.default_rng(4)
    truth = _random_walk(rng, 100)
    estimate = _noisy(rng, truth, 0.03)
    for relation, ours_of in (
        (evo_metrics.PoseRelation.translation_part, lambda r: r.translation_m),
        (evo_metrics.PoseRelation.rotation_angle_deg, lambda r: r.rotation_deg),
    ):
        rpe = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames)
        rpe.process_data((_evo(truth), _evo(estimate)))
        ours = relative_pose_error(truth, estimate, delta=delta)
        stats = rpe.get_all_statistics()
        assert ours.pairs == len(rpe.error)
        assert ours_of(ours).rmse == pytest.approx(stats["rmse"], rel=1e-7)
        assert ours_of(ours).max == pytest.approx(stats["max"], rel=1e-7)
        assert ours_of(ours).median == pytest.approx(stats["median"], rel=1e-7)


def test_alignment_recovers_a_rigid_motion_exactly():
    rng = np.random.default_rng(5)
    truth = _random_walk(rng, 50)
    T = SE2.from_xy_theta(-2.0, 7.0, -2.5)
    moved = align_batch(truth, T.inverse())
    found = rigid_alignment(truth[:, :2], moved[:, :2])
    assert found.x == pytest.approx(T.x, abs=1e-9)
    assert found.y == pytest.approx(T.y, abs=1e-9)
    assert math.remainder(found.theta - T.theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert absolute_trajectory_error(truth, moved) == pytest.approx(0.0, abs=1e-9)
    # unaligned, the same estimate is far off
    assert absolute_trajectory_error(truth, moved, align=False) > 1.0


def test_rpe_ignores_the_frame_but_sees_a_kink_that_alignment_cannot_hide():
    rng = np.random.default_rng(6)
    truth = _random_walk(rng, 60)
    moved = align_batch(truth, SE2.from_xy_theta(3.0, 1.0, 1.0))
    assert relative_pose_error(truth, moved).translation_m.rmse == pytest.approx(0.0, abs=1e-9)
    # a 0.2 rad kink at keyframe 30: the rest of the trajectory swings about it
    after = between_batch(truth[30], truth[30:])
    kinked = truth.copy()
    kinked[30:] = compose_batch(compose_batch(truth[30], np.array([0.0, 0.0, 0.2])), after)
    assert relative_pose_error(truth, kinked).pairs == 59
    assert relative_pose_error(truth, kinked).rotation_deg.max == pytest.approx(
        math.degrees(0.2), rel=1e-6
    )
    assert absolute_trajectory_error(truth, kinked) > 0.1


def test_mismatched_or_empty_trajectories_are_refused():
    with pytest.raises(InputError, match="disagree in length"):
        absolute_trajectory_error(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(InputError, match="empty"):
        relative_pose_error(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(InputError, match="delta"):
        relative_pose_error(np.zeros((3, 3)), np.zeros((3, 3)), delta=0)
