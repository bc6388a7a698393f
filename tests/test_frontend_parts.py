"""Front-end parts that need no scans: config, keyframes, noise model, candidates, injection."""

import math
from pathlib import Path

import numpy as np
import pytest

from frontends.config import (
    FalseLoopConfig,
    FrontEndConfig,
    KeyframeConfig,
    LoopClosureConfig,
    UncertaintyConfig,
    load_frontend_config,
)
from frontends.false_loops import FalseLoopInjector, LoopClosure
from frontends.keyframes import Keyframer
from frontends.loop_closure import find_loop_candidates
from frontends.odometry import scan_confidence, scan_to_points
from frontends.pipeline import OdometryOnlyBackEnd
from frontends.uncertainty import OdometryNoiseModel, calibrate_odometry_noise
from linslam.errors import InputError
from linslam.graph import EdgeKind
from linslam.se2 import SE2, compose_batch


def test_config_refuses_unknown_keys_and_names_them(tmp_path):
    path = tmp_path / "fe.yaml"
    path.write_text("odometry:\n  voxel_size: 0.3\n")
    with pytest.raises(InputError, match=r"odometry\.voxel_size"):
        load_frontend_config(path)


def test_config_refuses_min_range_above_max_range():
    with pytest.raises(ValueError, match="min_range_m"):
        FrontEndConfig.model_validate({"odometry": {"min_range_m": 5.0, "max_range_m": 4.0}})


def test_config_round_trips_through_yaml(tmp_path):
    import yaml

    config = FrontEndConfig.model_validate({"keyframes": {"distance_m": 0.7}})
    path = tmp_path / "fe.yaml"
    path.write_text(yaml.safe_dump(config.model_dump()))
    assert load_frontend_config(path) == config


def test_keyframer_fires_on_distance_and_on_turn_but_not_on_small_motion():
    keyframer = Keyframer(KeyframeConfig(distance_m=0.5, turn_deg=15.0))
    assert keyframer.is_keyframe(SE2(0.0, 0.0, 0.0))
    assert not keyframer.is_keyframe(SE2(0.3, 0.0, math.radians(10.0)))
    assert keyframer.is_keyframe(SE2(0.51, 0.0, 0.0))
    # an in-place turn: a keyframe with no translation (a coincident node, §2.3)
    assert keyframer.is_keyframe(SE2(0.51, 0.0, math.radians(16.0)))
    assert not keyframer.is_keyframe(SE2(0.51, 0.0, math.radians(30.0)))


def test_noise_model_grows_with_distance_and_turn_and_inflates_the_weak_direction():
    model = OdometryNoiseModel(UncertaintyConfig())
    still = model.covariance(np.array([0.0, 0.0, 0.0]))
    moved = model.covariance(np.array([1.0, 0.0, 0.0]))
    turned = model.covariance(np.array([0.0, 0.0, 1.0]))
    assert moved[0, 0] > still[0, 0] and moved[2, 2] > still[2, 2]
    assert turned[2, 2] > still[2, 2]
    assert np.all(np.linalg.eigvalsh(still) > 0)
    corridor = model.covariance(np.array([1.0, 0.0, 0.0]), 0.001, np.array([1.0, 0.0]))
    assert corridor[0, 0] > 100 * moved[0, 0]
    assert corridor[1, 1] == pytest.approx(moved[1, 1])


def test_calibration_recovers_the_noise_of_a_random_walk():
    rng = np.random.default_rng(3)
    truth_model = UncertaintyConfig(
        var_xy_per_m=1e-4, var_xy_floor_m2=4e-6, var_theta_per_m=2e-6, var_theta_per_rad=5e-5
    )
    model = OdometryNoiseModel(truth_model)
    steps = np.column_stack(
        [rng.uniform(0, 0.6, 4000), np.zeros(4000), rng.choice([0.0, 0.3], 4000)]
    )
    noisy = np.array([s + rng.multivariate_normal(np.zeros(3), model.covariance(s)) for s in steps])
    truth = np.zeros((len(steps) + 1, 3))
    odom = np.zeros((len(steps) + 1, 3))
    for n in range(len(steps)):
        truth[n + 1] = compose_batch(truth[n], steps[n])
        odom[n + 1] = compose_batch(odom[n], noisy[n])
    fit = calibrate_odometry_noise(odom, truth)
    assert fit.config.var_xy_per_m == pytest.approx(1e-4, rel=0.2)
    assert fit.config.var_theta_per_rad == pytest.approx(5e-5, rel=0.2)
    assert fit.nees == pytest.approx(1.0, abs=0.1)


def test_candidates_are_old_enough_near_the_estimate_and_nearest_first():
    config = LoopClosureConfig(radius_m=2.0, min_keyframe_gap=5, max_candidates=2)
    estimate = np.zeros((12, 3))
    estimate[:, 0] = [5.0, 1.5, 0.5, 9.0, 1.0, 3.0, 2.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    candidates = find_loop_candidates(estimate, 11, config)
    assert [i for i, _ in candidates] == [2, 4]
    assert find_loop_candidates(estimate, 4, config) == []


def test_odometry_only_backend_chains_and_ignores_the_first_transform():
    backend = OdometryOnlyBackEnd()
    assert backend.add_keyframe(SE2(9.0, 9.0, 1.0), np.eye(3)) == 0
    backend.add_keyframe(SE2(1.0, 0.0, math.pi / 2), np.eye(3))
    backend.add_keyframe(SE2(1.0, 0.0, 0.0), np.eye(3))
    backend.add_constraint(0, 2, SE2(1.0, 1.0, 0.0), np.eye(3), EdgeKind.LOOP)
    np.testing.assert_allclose(
        backend.estimate(), [[0, 0, 0], [1, 0, math.pi / 2], [1, 1, math.pi / 2]], atol=1e-12
    )
    assert len(backend.constraints) == 1


def test_false_closure_injection_is_labelled_wrong_and_seeded():
    estimate = np.column_stack([np.arange(50.0), np.zeros(50), np.zeros(50)])
    closure = LoopClosure(3, 40, SE2(0.1, 0.0, 0.0), np.eye(3) * 1e-3)

    def run(seed):
        injector = FalseLoopInjector(FalseLoopConfig(fraction=0.5, mode="mixed", seed=seed))
        return [out for _ in range(200) for out in injector.inject(closure, estimate)]

    sent = run(7)
    injected = [c for c in sent if c.injected is not None]
    assert 60 < len(injected) < 140
    assert {c.injected for c in injected} == {"corrupt", "add"}
    for c in injected:
        if c.injected == "corrupt":
            error = closure.T_ik.inverse() @ c.T_ik
            assert math.hypot(error.x, error.y) >= 2.0
        else:  # claims two far-apart keyframes nearly coincide
            assert abs(estimate[c.i, 0] - estimate[c.k, 0]) > 2.0
    assert [(c.i, c.T_ik) for c in sent] == [(c.i, c.T_ik) for c in run(7)]
    none = FalseLoopInjector(FalseLoopConfig(fraction=0.0)).inject(closure, estimate)
    assert none == [closure]


def test_scan_points_drop_invalid_beams_and_confidence_sees_a_corridor():
    angles = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    ranges = np.full(720, np.inf)
    # two parallel walls at y = ±1.5, seen out to 20 m: a featureless corridor
    s = np.sin(angles)
    with np.errstate(divide="ignore"):
        ranges = np.where(np.abs(s) > 1e-6, 1.5 / np.abs(s), np.inf)
    points = scan_to_points(ranges, angles, 0.1, 20.0)
    assert np.all(np.hypot(points[:, 0], points[:, 1]) < 20.0)
    assert len(points) < 720
    confidence, weak = scan_confidence(points)
    assert confidence < 0.01
    assert abs(weak[0]) == pytest.approx(1.0, abs=1e-3)  # along the corridor
    with pytest.raises(InputError, match="ranges"):
        scan_to_points(ranges[:10], angles, 0.1, 20.0)


def _room_scan(pose: SE2, rng: np.random.Generator, walls, noise_m: float = 0.01) -> np.ndarray:
    """Points of the given walls (world segments) seen from `pose`, in its frame, noisy."""
    points = []
    for (x0, y0), (x1, y1) in walls:
        t = np.linspace(0.0, 1.0, int(40 * math.hypot(x1 - x0, y1 - y0)))
        points.append(np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0)]))
    xy = pose.inverse() @ np.concatenate(points)
    return xy + rng.normal(0.0, noise_m, xy.shape)


def _registration_noise_run(
    walls, error_sigma, start, true_step, weak=None, weak_variance=None, steps=40
):
    """Feed `RegistrationNoise` odometry steps that are a true step plus known errors."""
    from frontends.point_to_line import line_map
    from frontends.uncertainty import RegistrationNoise

    rng = np.random.default_rng(0)
    noise = RegistrationNoise()
    pose = start
    covariances = []
    for _ in range(steps):
        previous = _room_scan(pose, rng, walls)
        pose = pose @ true_step
        new = _room_scan(pose, rng, walls)
        odometry = true_step @ SE2.from_xy_theta(*(rng.normal(0.0, error_sigma)))
        cov = noise.covariance(new, line_map(previous), odometry.as_array(), weak, weak_variance)
        if cov is not None:
            covariances.append(cov)
    return np.array(covariances)


def test_registration_noise_measures_the_odometry_error_it_is_given():
    """Odometry steps off the truth by known σ (1 cm, 1 cm, 0.1°) in a room: the covariance is
    what the disagreement with the point-to-line fit shows, within the √(2/30) ≈ 26% of a
    30-sample variance (measured: σ 0.95 cm, 0.95 cm, 0.094°)."""
    room = [((0, 0), (10, 0)), ((10, 0), (10, 6)), ((10, 6), (0, 6)), ((0, 6), (0, 0))]
    sigma = np.array([0.01, 0.01, math.radians(0.1)])
    # a slow arc: the walls stay in view for all 40 steps
    covariances = _registration_noise_run(
        room, sigma, SE2(2.0, 1.5, 0.0), SE2(0.1, 0.0, math.radians(3.0))
    )
    assert len(covariances) == 40 - 9  # the model until 10 disagreements are in
    claimed = np.sqrt(np.diagonal(covariances[-1]))
    # σ of a 30-sample variance is off by ~13%
    np.testing.assert_allclose(claimed, sigma, rtol=0.3)


def test_registration_noise_is_at_least_the_fit_and_the_wheel_along_a_corridor():
    """An exact odometry in a corridor (two walls, ends out of sight): the heading and
    across-axis variance fall back to the fit's own σ_r² H⁻¹ (the bound of any estimate from
    these scans), the axis gets the wheel's variance given."""
    corridor = [((-50, 0), (50, 0)), ((-50, 2.4), (50, 2.4))]
    covariances = _registration_noise_run(
        corridor,
        np.zeros(3),
        SE2(-10.0, 1.2, 0.0),
        SE2(0.5, 0.0, 0.0),
        weak=np.array([1.0, 0.0]),
        weak_variance=0.02**2,
    )
    last = covariances[-1]
    # the weak direction in the new keyframe's frame is its x axis
    assert last[0, 0] == pytest.approx(0.02**2, rel=1e-6)
    # measured: 0.22 mm across and 6.6e-6 rad, the fit's bound (two 100 m walls)
    assert 7e-5 < math.sqrt(last[1, 1]) < 7e-4
    assert 2e-6 < math.sqrt(last[2, 2]) < 2e-5


def test_long_run_ratio_tells_cancelling_step_errors_from_independent_ones():
    """Step errors that are differences of per-keyframe errors (registration against a shared
    map) plus a small random walk: sums of K steps vary as 2A + K·B, not K·(2A + B). The ratio
    follows that; independent errors keep ≈ 1, fully cancelling ones reach the 1/K floor."""
    from frontends.uncertainty import LONG_RUN_SPAN, LONG_RUN_WINDOW, long_run_ratio

    rng = np.random.default_rng(5)
    n, k = LONG_RUN_WINDOW, LONG_RUN_SPAN
    white = long_run_ratio(rng.normal(size=(n, 3)))
    # independent errors: measured 0.94, 0.83, 1 here (the spread of 10 disjoint sums: the
    # lowest of 5 seeds 0.44)
    assert np.all(white > 0.3)
    a = rng.normal(size=(n + 1, 3))
    cancelling = long_run_ratio(a[1:] - a[:-1])
    np.testing.assert_allclose(cancelling, 1.0 / k, rtol=0.3)  # measured 0.010-0.011 (floor)
    A, B = 1.0, 0.05  # per-keyframe variance, random walk per step
    mixed = (a[1:] - a[:-1]) * np.sqrt(A) + rng.normal(size=(n, 3)) * np.sqrt(B)
    expected = (2 * A + k * B) / (k * (2 * A + B))  # 0.034
    ratio = long_run_ratio(mixed)
    # measured 0.030-0.053 here (0.025-0.063 over 5 seeds: the 10-sum estimate's spread)
    assert np.all((ratio > expected / 2.5) & (ratio < expected * 2.5)), ratio
    assert np.array_equal(long_run_ratio(rng.normal(size=(15, 3))), np.ones(3))  # too few


def test_a_worlds_run_takes_front_end_overrides_over_the_sensors_settings():
    from sim.harness.loop import _frontend_config
    from sim.harness.run_data import ExperimentConfig
    from sim.world.config import load_world

    path = str(Path(__file__).resolve().parents[1] / "worlds" / "office.yaml")
    world = load_world(path)
    config = ExperimentConfig(path)
    plain = _frontend_config(config, world, 1)
    changed = _frontend_config(config, world, 1, {"uncertainty": {"long_run": True}})
    assert not plain.uncertainty.long_run and changed.uncertainty.long_run
    assert changed.odometry.max_range_m == plain.odometry.max_range_m  # the sensor's, kept
