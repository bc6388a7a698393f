"""The auxiliary-pose odometry model (`linslam.auxiliary`): a chain whose steps err as a
scan-to-map registration's do (a per-keyframe error against the map, plus a slow drift)."""

import numpy as np
import pytest

from frontends.uncertainty import auxiliary_odometry, drift_variance
from linslam import GpsMeasurements, InputError, PoseGraph, solve
from linslam.auxiliary import split_step_covariance, with_auxiliary_poses
from linslam.se2 import between_batch, compose_batch
from sim.harness.metrics import align_to_reference

#: per-keyframe registration error (x, y, θ) and the map's drift per step: the campus long
#: loop's order of magnitude (KISS-ICP steps err ~1 cm, their sums over 100 steps ~1.5 %
#: of what independent steps would)
SIGMA_REGISTRATION = np.array([0.01, 0.01, 0.001])
SIGMA_DRIFT = np.array([0.001, 0.001, 0.0001])
STEP_VARIANCE = np.diag(SIGMA_DRIFT**2 + 2.0 * SIGMA_REGISTRATION**2)
LONG_RUN_RATIO = SIGMA_DRIFT**2 / np.diag(STEP_VARIANCE)


def _chain(n: int, seed: int, noise: bool = True):
    """True poses of a slowly turning 0.5 m-step path, the odometry of a registration with
    errors `a_k` against a drifting map (`y_k = x_k ⊕ a_k`, steps `y_{k-1}⁻¹ y_k ⊕ w_k`),
    and 2 m GPS fixes at every fourth keyframe."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 3))
    step = np.array([0.5, 0.0, 1.8 * np.pi / n])
    for j in range(1, n):
        x[j] = compose_batch(x[j - 1], step)
    y = compose_batch(x, noise * rng.normal(0.0, 1.0, (n, 3)) * SIGMA_REGISTRATION)
    z = compose_batch(
        between_batch(y[:-1], y[1:]), noise * rng.normal(0.0, 1.0, (n - 1, 3)) * SIGMA_DRIFT
    )
    ids = np.arange(n)
    graph = PoseGraph.from_edges(
        ids, ids[:-1], ids[1:], z,
        information=np.repeat(np.linalg.inv(STEP_VARIANCE)[None], n - 1, axis=0),
    )  # fmt: skip
    fixed = np.arange(0, n, 4)
    fixes = x[fixed, :2] + noise * rng.normal(0.0, 2.0, (len(fixed), 2))
    return x, graph, GpsMeasurements(fixed, fixes, np.full(len(fixed), 2.0))


def _auxiliary(graph: PoseGraph):
    drift, registration = split_step_covariance(
        np.repeat(STEP_VARIANCE[None], graph.num_edges, axis=0), LONG_RUN_RATIO
    )
    return with_auxiliary_poses(graph, drift, registration)


def _aligned_ate(truth, poses) -> float:
    aligned = align_to_reference(truth, poses)
    return float(np.sqrt(np.mean(np.sum((aligned[:, :2] - truth[:, :2]) ** 2, axis=1))))


def test_split_keeps_each_steps_variance_and_the_long_runs():
    drift, registration = split_step_covariance(
        np.repeat(STEP_VARIANCE[None], 50, axis=0), LONG_RUN_RATIO
    )
    # a step errs by w + a_k - a_{k-1}: its own variance, to round-off (interior steps)
    marginal = drift[1:-1] + registration[1:-2] + registration[2:-1]
    np.testing.assert_allclose(marginal, np.repeat(STEP_VARIANCE[None], 48, 0), rtol=1e-12)
    # K steps: K Σ_w + 2 Σ_a, the drift's and not K times a step's
    K = 40
    span = K * drift[0] + registration[5] + registration[5 + K]
    np.testing.assert_allclose(
        np.diag(span), K * SIGMA_DRIFT**2 + 2.0 * SIGMA_REGISTRATION**2, rtol=1e-12
    )


def test_noise_free_chain_with_gps_is_exact_at_every_stage():
    truth, graph, gps = _chain(200, 0, noise=False)
    auxiliary = _auxiliary(graph)
    for refine, tolerance in (("none", 1e-6), ("linear", 1e-7), ("gauss-newton", 1e-7)):
        poses = auxiliary.keyframe_poses(solve(auxiliary.graph, refine=refine, gps=gps).poses)
        # measured 4.1e-8 (seed), 6.8e-9 (linear), 1.9e-9 (gauss-newton) m / rad
        assert np.abs(poses - truth).max() < tolerance, refine


def test_auxiliary_model_with_gps_keeps_local_accuracy_where_independent_steps_lose_it():
    independent, auxiliary, without_gps = [], [], []
    for seed in range(3):
        truth, graph, gps = _chain(600, seed)
        independent.append(_aligned_ate(truth, solve(graph, refine="linear", gps=gps).poses))
        model = _auxiliary(graph)
        with_gps = model.keyframe_poses(solve(model.graph, refine="linear", gps=gps).poses)
        auxiliary.append(_aligned_ate(truth, with_gps))
        without_gps.append(_aligned_ate(truth, solve(graph, refine="linear").poses))
    # measured (aligned ATE, mean of seeds 0-2): independent steps with GPS 0.263 m, the
    # auxiliary model with GPS 0.049 m (0.19x), odometry alone 0.039 m (GPS costs the
    # auxiliary model 1.26x here: 2 m fixes every 2 m against a drift of 0.1 %)
    assert np.mean(auxiliary) < 0.5 * np.mean(independent)
    assert np.mean(auxiliary) < 1.5 * np.mean(without_gps)


def test_bad_shapes_and_ratios_are_one_clear_error():
    _, graph, _ = _chain(10, 0)
    with pytest.raises(InputError, match="drift covariance per odometry constraint"):
        with_auxiliary_poses(graph, np.zeros((3, 3, 3)), np.zeros((10, 3, 3)))
    with pytest.raises(InputError, match="fraction in"):
        split_step_covariance(np.repeat(STEP_VARIANCE[None], 9, 0), np.array([0.0, 0.5, 0.5]))


@pytest.mark.parametrize(
    ("drift", "low", "high"),
    # measured (mean of 5 seeds x 3 axes): 0.0009, 0.088, 0.98
    [(0.0, 0.0, 0.003), (0.09, 0.06, 0.12), (1.0, 0.7, 1.3)],
)
def test_drift_variance_recovers_the_random_walk_under_the_registration_errors(drift, low, high):
    estimates = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        a = rng.normal(0.0, 1.0, (1001, 3))  # per-keyframe errors, variance 1
        steps = a[1:] - a[:-1] + rng.normal(0.0, np.sqrt(drift), (1000, 3))
        estimates.append(drift_variance(steps))
    assert low <= np.mean(estimates) <= high


def test_auxiliary_odometry_without_disagreements_is_the_chain_of_independent_steps():
    _, graph, gps = _chain(300, 1)
    independent = solve(graph, refine="linear", gps=gps).poses
    model = auxiliary_odometry(graph, [None] * graph.num_edges)
    poses = model.keyframe_poses(solve(model.graph, refine="linear", gps=gps).poses)
    # measured 3.0e-4 m apart: the ties claim a millionth of each step's variance
    assert np.abs(poses[:, :2] - independent[:, :2]).max() < 1e-3
    with pytest.raises(InputError, match="for the graph's 299 odometry constraints"):
        auxiliary_odometry(graph, [None] * 3)
