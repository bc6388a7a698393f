"""Baselines: chained odometry and GTSAM LM / LAGO / iSAM2 on synthetic and real graphs."""

from __future__ import annotations

import time

import numpy as np
import pytest
from shared_data import data_file

from linslam.cost import chi2
from linslam.errors import GraphError
from linslam.graph import PoseGraph
from linslam.se2 import SE2, align_batch, between_batch, compose_batch, wrap_angle
from sim.harness import baselines


def _random_information(rng: np.random.Generator, m: int) -> np.ndarray:
    """Full (non-diagonal) SPD information matrices, σ about 5 cm and 0.02 rad."""
    A = rng.normal(scale=0.3, size=(m, 3, 3)) + np.eye(3)
    scale = np.diag([1 / 0.05, 1 / 0.05, 1 / 0.02])
    root = A @ scale
    return np.einsum("mji,mjk->mik", root, root)


def _truth(rng: np.random.Generator, n: int) -> np.ndarray:
    steps = np.column_stack([rng.uniform(0.5, 1.5, n - 1), rng.normal(0, 0.2, n - 1),
                             rng.normal(0, 0.6, n - 1)])  # fmt: skip
    poses = np.zeros((n, 3))
    for a in range(1, n):
        poses[a] = compose_batch(poses[a - 1], steps[a - 1])
    # A first pose away from identity, so "in the first keyframe's frame" is exercised.
    return align_batch(poses, SE2(3.0, -2.0, 0.7))


def _graph(
    rng: np.random.Generator,
    true_poses: np.ndarray,
    *,
    loops: int = 12,
    noise: float = 0.0,
    drop_odometry: tuple[int, ...] = (),
) -> PoseGraph:
    n = len(true_poses)
    i = list(range(n - 1))
    k = list(range(1, n))
    for _ in range(loops):
        a, b = sorted(rng.choice(n, size=2, replace=False))
        if b - a > 1:
            # Store some loops backwards (k < i), as g2o files do.
            i, k = ([*i, a], [*k, b]) if rng.random() < 0.5 else ([*i, b], [*k, a])
    keep = [e for e in range(len(i)) if not (k[e] - i[e] == 1 and i[e] in drop_odometry)]
    i, k = np.array(i)[keep], np.array(k)[keep]
    T_ik = between_batch(true_poses[i], true_poses[k])
    T_ik = T_ik + noise * rng.normal(size=T_ik.shape) * np.array([1.0, 1.0, 0.4])
    T_ik[:, 2] = wrap_angle(T_ik[:, 2])
    return PoseGraph.from_edges(None, i, k, T_ik, information=_random_information(rng, len(i)))


def _in_first_frame(poses: np.ndarray) -> np.ndarray:
    return align_batch(poses, SE2.from_array(poses[0]).inverse())


def _pose_error(a: np.ndarray, b: np.ndarray) -> float:
    d = a - b
    d[:, 2] = wrap_angle(d[:, 2])
    return float(np.abs(d).max())


@pytest.fixture
def noise_free():
    rng = np.random.default_rng(7)
    truth = _truth(rng, 40)
    return _graph(rng, truth), _in_first_frame(truth)


@pytest.fixture
def noisy_with_truth():
    rng = np.random.default_rng(11)
    truth = _truth(rng, 40)
    return _graph(rng, truth, noise=0.03), _in_first_frame(truth)


@pytest.fixture
def noisy(noisy_with_truth):
    return noisy_with_truth[0]


# --- odometry -----------------------------------------------------------------------------


def test_odometry_poses_equal_the_chained_truth(noise_free):
    graph, truth = noise_free
    poses = baselines.odometry_poses(graph)
    assert np.allclose(poses[0], 0.0)
    assert _pose_error(poses, truth) < 1e-9
    timed = baselines.odometry_baseline(graph)
    assert timed.name == "odometry" and np.array_equal(timed.poses, poses)


def test_odometry_bridges_a_broken_chain_through_loop_closures():
    rng = np.random.default_rng(3)
    truth = _truth(rng, 30)
    graph = _graph(rng, truth, loops=40, drop_odometry=(9, 20))
    assert not np.any((graph.edge_i == 9) & (graph.edge_k == 10))
    poses = baselines.odometry_poses(graph)
    assert _pose_error(poses, _in_first_frame(truth)) < 1e-9


def test_odometry_refuses_a_disconnected_graph_naming_the_unreachable_keyframes():
    graph = PoseGraph.from_edges(None, [0, 2], [1, 3], np.ones((2, 3)), variance=0.01)
    with pytest.raises(GraphError, match="not connected: keyframes 2, 3"):
        baselines.odometry_poses(graph)


def test_odometry_chains_noisy_steps_exactly_as_se2_composition(noisy):
    poses = baselines.odometry_poses(noisy)
    odo = (noisy.edge_k - noisy.edge_i) == 1
    steps = noisy.T_ik[odo][np.argsort(noisy.edge_i[odo])]
    chained = np.zeros((noisy.num_nodes, 3))
    for a in range(1, noisy.num_nodes):
        chained[a] = (SE2.from_array(chained[a - 1]) @ SE2.from_array(steps[a - 1])).as_array()
    assert _pose_error(poses, chained) < 1e-9


# --- GTSAM's cost conventions -------------------------------------------------------------


def test_gtsam_error_weights_the_heading_with_the_third_information_entry():
    # Pose2's tangent is (x, y, θ) like g2o's: a pure heading error is weighted by Ω[2, 2].
    info = np.diag([1.0, 4.0, 100.0])
    graph = PoseGraph.from_edges(None, [0], [1], [[1.0, 0.0, 0.0]], information=info[None])
    rotated = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1]])
    assert baselines.gtsam_error(graph, rotated) == pytest.approx(0.5 * 100.0 * 0.1**2, rel=1e-12)
    shifted = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.0]])
    assert baselines.gtsam_error(graph, shifted) == pytest.approx(0.5 * 4.0 * 0.2**2, rel=1e-12)
    # g2o's χ² agrees here (no rotation in the residual), without the ½.
    assert chi2(graph, shifted) == pytest.approx(4.0 * 0.2**2, rel=1e-12)


def test_gtsam_error_and_chi2_differ_at_large_residuals():
    # Log couples rotation into translation; g2o's (x, y, θ) coordinates do not.
    graph = PoseGraph.from_edges(None, [0], [1], [[1.0, 0.0, 0.0]], variance=1.0)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 1.5]])
    costs = baselines.costs_of(graph, poses)
    assert costs.chi2 == pytest.approx(0.5**2 + 1.5**2)
    # SE(2) Log: translation part V(θ)⁻¹ t, V = [[sin θ, -(1 - cos θ)], [1 - cos θ, sin θ]] / θ.
    theta, t = 1.5, np.array([0.0, 0.5])
    V = np.array([[np.sin(theta), np.cos(theta) - 1], [1 - np.cos(theta), np.sin(theta)]]) / theta
    v = np.linalg.solve(V, t)
    assert costs.gtsam_error == pytest.approx(0.5 * (v @ v + theta**2), rel=1e-12)
    assert abs(2 * costs.gtsam_error - costs.chi2) > 0.02 * costs.chi2


# --- GTSAM LM, LAGO, iSAM2 on synthetic graphs --------------------------------------------


def test_levenberg_marquardt_recovers_the_noise_free_truth(noise_free):
    graph, truth = noise_free
    rng = np.random.default_rng(5)
    start = truth + rng.normal(scale=[0.3, 0.3, 0.1], size=truth.shape)
    result = baselines.gtsam_levenberg_marquardt(graph, start)
    assert _pose_error(result.poses, truth) < 1e-6
    assert chi2(graph, result.poses) < 1e-10
    assert result.gtsam_error < 1e-10
    assert result.iterations >= 1 and result.seconds > 0


def test_levenberg_marquardt_answers_in_the_first_keyframes_frame(noisy):
    odometry = baselines.odometry_poses(noisy)
    moved = align_batch(odometry, SE2(10.0, 5.0, 2.0))
    a = baselines.gtsam_levenberg_marquardt(noisy, odometry)
    b = baselines.gtsam_levenberg_marquardt(noisy, moved)
    assert np.allclose(a.poses[0], 0.0, atol=1e-12)
    assert _pose_error(a.poses, b.poses) < 1e-6


def test_lm_from_odometry_scores_better_than_the_truth_on_noisy_data(noisy_with_truth):
    graph, truth = noisy_with_truth
    result = baselines.gtsam_lm_from_odometry(graph)
    assert result.name == "gtsam-lm-odometry"
    # The maximum-likelihood estimate fits the noisy measurements better than the truth does.
    assert result.gtsam_error < baselines.gtsam_error(graph, truth)
    assert chi2(graph, result.poses) < 0.05 * chi2(graph, baselines.odometry_poses(graph))
    assert result.gtsam_error == pytest.approx(baselines.gtsam_error(graph, result.poses))


def test_lago_is_exact_on_noise_free_data(noise_free):
    graph, truth = noise_free
    result = baselines.gtsam_lago(graph)
    assert _pose_error(result.poses, truth) < 1e-6
    assert chi2(graph, result.poses) < 1e-8


def test_lago_copes_with_a_broken_odometry_chain():
    rng = np.random.default_rng(4)
    truth = _truth(rng, 30)
    graph = _graph(rng, truth, loops=40, drop_odometry=(12,))
    result = baselines.gtsam_lago(graph)  # falls back to GTSAM's minimum spanning tree
    assert _pose_error(result.poses, _in_first_frame(truth)) < 1e-6


def test_isam2_stream_ends_where_batch_lm_ends(noisy):
    batch = baselines.gtsam_lm_from_odometry(noisy)
    for factorization in ("cholesky", "qr"):
        stream = baselines.gtsam_isam2_stream(noisy, factorization=factorization)
        assert stream.factorization == factorization and not stream.restarted
        # iSAM2 relinearises lazily (only where a variable moved > 0.1), so it stops a little
        # short of batch LM: measured 1.7 mm and 5e-4 relative in GTSAM error here.
        assert _pose_error(stream.poses, batch.poses) < 5e-3
        assert stream.gtsam_error == pytest.approx(batch.gtsam_error, rel=2e-3)
        assert stream.gtsam_error >= batch.gtsam_error * (1 - 1e-9)
        assert len(stream.update_ms) == noisy.num_nodes
        assert stream.median_ms <= stream.p99_ms <= stream.max_ms


def test_isam2_stream_reads_back_each_newest_pose_as_it_arrives(noise_free):
    graph, truth = noise_free
    stream = baselines.gtsam_isam2_stream(graph)
    # Noise-free: every intermediate estimate already is the truth.
    assert _pose_error(stream.newest_poses, truth) < 1e-6
    assert _pose_error(stream.poses, truth) < 1e-6


def test_isam2_checkpoints_see_the_whole_estimate_and_leave_the_timing(noise_free):
    graph, truth = noise_free
    seen = []

    def slow_checkpoint(k, poses):
        assert _pose_error(poses, truth[: k + 1]) < 1e-6  # noise-free: already the truth
        seen.append(k)
        time.sleep(0.1)

    start = time.perf_counter()
    stream = baselines.gtsam_isam2_stream(graph, checkpoint=slow_checkpoint, checkpoint_every=10)
    wall = time.perf_counter() - start
    assert seen == [9, 19, 29, 39]
    assert stream.seconds <= wall - 0.4  # the checkpoints' time is not the stream's


def test_isam2_stream_refuses_a_keyframe_with_no_earlier_neighbour():
    graph = PoseGraph.from_edges(None, [0, 2], [2, 1], np.ones((2, 3)), variance=0.01)
    with pytest.raises(GraphError, match="keyframes 1 have no constraint to an earlier"):
        baselines.gtsam_isam2_stream(graph)


def test_isam2_stream_refuses_an_unknown_factorization(noisy):
    with pytest.raises(ValueError, match="cholesky, qr or auto"):
        baselines.gtsam_isam2_stream(noisy, factorization="lu")


# --- intel.g2o ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def intel():
    from linslam.formats import read_g2o

    return read_g2o(data_file("intel"))


INTEL_G2O_OPTIMUM = 45.0047  # DESIGN.md: g2o χ² at g2o's own optimum


def test_lm_from_odometry_reaches_gtsams_optimum_on_intel(intel):
    from linslam.solver import solve

    result = baselines.gtsam_lm_from_odometry(intel)
    costs = baselines.costs_of(intel, result.poses)
    g2o_optimum = baselines.costs_of(intel, solve(intel, refine="gauss-newton").poses)
    # Each optimum is the better one on its own cost: GTSAM's minimises Log residuals, so it
    # scores a hair above g2o's optimum in g2o's χ² (measured 45.00483 against 45.00470,
    # 3e-6 relative; bound 1e-5), and at most g2o's optimum in GTSAM's error.
    assert g2o_optimum.chi2 < costs.chi2 < INTEL_G2O_OPTIMUM * (1 + 1e-5)
    assert costs.gtsam_error <= g2o_optimum.gtsam_error * (1 + 1e-12)
    assert result.gtsam_error == pytest.approx(costs.gtsam_error, rel=1e-12)


def test_lago_lands_near_the_optimum_on_intel(intel):
    result = baselines.gtsam_lago(intel)
    # Measured χ² 46.217: LAGO is one linear pass with diagonal noise, within 3% of optimal.
    assert INTEL_G2O_OPTIMUM < chi2(intel, result.poses) < 1.03 * INTEL_G2O_OPTIMUM


def test_isam2_stream_tracks_the_optimum_on_intel(intel):
    stream = baselines.gtsam_isam2_stream(intel)
    assert stream.factorization == "cholesky" and not stream.restarted
    # Measured χ² 45.040: iSAM2 relinearises lazily (threshold 0.1), so slightly above LM.
    assert INTEL_G2O_OPTIMUM < chi2(intel, stream.poses) < 1.002 * INTEL_G2O_OPTIMUM


def test_gtsam_baselines_refuse_a_disconnected_graph_before_calling_gtsam():
    graph = PoseGraph.from_edges(None, [0, 1, 3], [1, 2, 4], np.ones((3, 3)), variance=0.01)
    with pytest.raises(GraphError, match="keyframes 3, 4 cannot be reached"):
        baselines.gtsam_lago(graph)  # GTSAM alone would raise IndexError: map::at
    with pytest.raises(GraphError, match="not connected"):
        baselines.gtsam_levenberg_marquardt(graph, np.zeros((5, 3)))
    with pytest.raises(GraphError, match="no constraint to an earlier"):
        baselines.gtsam_isam2_stream(graph)


def test_isam2_stream_falls_back_to_qr_where_cholesky_finds_manhattan_indeterminate():
    from linslam.formats import read_g2o

    full = read_g2o(data_file("manhattan"))
    # Cholesky fails at keyframe 727 (measured); the first 800 keyframes keep the test short.
    keep = (full.edge_i < 800) & (full.edge_k < 800)
    graph = PoseGraph.from_edges(
        full.node_ids[:800],
        full.node_ids[full.edge_i[keep]],
        full.node_ids[full.edge_k[keep]],
        full.T_ik[keep],
        information=full.information[keep],
    )
    stream = baselines.gtsam_isam2_stream(graph)
    assert stream.factorization == "qr" and stream.restarted
    assert len(stream.update_ms) == 800
    batch = baselines.gtsam_lm_from_odometry(graph)
    # Measured GTSAM error 380.0 against batch LM's 346.6: on manhattan iSAM2's lazy
    # relinearisation (threshold 0.1) stops ~10% above the batch optimum.
    assert batch.gtsam_error < stream.gtsam_error < 1.2 * batch.gtsam_error


# --- GTSAM with GPS -----------------------------------------------------------------------


def _fixes(truth: np.ndarray, every: int, sigma: float, rng: np.random.Generator | None):
    from linslam.gps import GpsMeasurements

    keyframes = np.arange(0, len(truth), every)
    enu = truth[keyframes, :2]
    if rng is not None:
        enu = enu + rng.normal(0.0, sigma, enu.shape)
    return GpsMeasurements(keyframes, enu, np.full(len(keyframes), sigma))


def test_gtsam_with_gps_recovers_the_noise_free_truth_in_enu():
    rng = np.random.default_rng(7)
    truth = _truth(rng, 40)  # first pose away from identity: the fixes set the frame
    graph = _graph(rng, truth)
    gps = _fixes(truth, 4, 0.5, None)
    for result in (
        baselines.gtsam_lm_gps(graph, gps),
        baselines.gtsam_isam2_stream(graph, gps=gps),
    ):
        assert _pose_error(result.poses, truth) < 1e-9, result.name  # measured ~1e-14


def test_gtsam_lm_with_gps_solves_linslams_problem_each_on_its_own_cost(noisy_with_truth):
    """The same maximum-likelihood problem (odometry, closures, one translation prior per fix
    with its σ): each optimum is the other's up to the cost definitions (Pose2 logarithm or
    g2o's error, DESIGN.md): each scores best on its own, linslam's polish started at
    GTSAM's answer ends at its own, and both are as far from the truth; iSAM2 with GPS ends
    near LM with GPS."""
    from linslam import solve
    from linslam.gps import GpsOptions
    from linslam.levenberg_marquardt import gps_chi2
    from linslam.refine import gauss_newton

    rng = np.random.default_rng(3)
    graph, truth = noisy_with_truth
    truth = align_batch(truth, SE2(40.0, -25.0, 1.1))  # ENU away from the first keyframe
    gps = _fixes(truth, 3, 0.5, rng)
    lm = baselines.gtsam_lm_gps(graph, gps).poses
    isam = baselines.gtsam_isam2_stream(graph, gps=gps).poses
    ours = solve(graph, refine="gauss-newton", gps=gps, gps_options=GpsOptions(gate_chi2=None))

    def g2o_cost(p):
        return chi2(graph, p) + gps_chi2(gps, p)

    def gtsam_cost(p):
        factors = baselines._between_factors(graph)
        factors.push_back(baselines._gps_priors(gps))
        return factors.error(baselines._values_of(p))

    assert g2o_cost(ours.poses) < g2o_cost(lm) and gtsam_cost(lm) < gtsam_cost(ours.poses)
    polished, _ = gauss_newton(graph, lm, anchor=None, gps=gps, max_iterations=200)
    assert np.abs(polished[:, :2] - ours.poses[:, :2]).max() < 1e-4  # measured 4.6e-6 m

    def ate(p):
        return np.sqrt(np.mean(np.sum((p[:, :2] - truth[:, :2]) ** 2, axis=1)))

    assert ate(lm) < 0.3  # metres: the fixes (σ 0.5 m) put it in ENU; measured 0.247
    assert abs(ate(ours.poses) - ate(lm)) < 0.1 * ate(lm)
    assert np.abs(isam[:, :2] - lm[:, :2]).max() < 0.1 * ate(lm)  # measured 3 %


def test_gtsam_lm_with_gps_refuses_fewer_than_two_fixes(noisy_with_truth):
    graph, truth = noisy_with_truth
    with pytest.raises(GraphError, match="two or more keyframes"):
        baselines.gtsam_lm_gps(graph, _fixes(truth[:1], 4, 0.5, None))
