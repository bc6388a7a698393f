"""The stress corpus: seeded, consistent graphs, and the back-end holding on every family.

The large instances (10,000+ keyframes, the M3500-like family at full size) run in
`python -m benchmarks.stress`; here each family is small enough for the timed suite. The
optimum of each graph is linslam's Levenberg-Marquardt started at the ground truth (GTSAM,
which the benchmark uses, is not a core dependency).
"""

import numpy as np
import pytest
from test_synthetic import same_graph

from linslam import chi2, solve
from linslam.levenberg_marquardt import levenberg_marquardt
from linslam.refine import express_in_frame_of
from linslam.se2 import wrap_angle
from linslam.stress import (
    STRESS_FAMILIES,
    anisotropic_information,
    break_chain,
    correlated_information,
    stress_graph,
)

SIZES = {"correlated": 500, "rotated": 500, "anisotropic": 800, "heading-noise": 800,
         "broken-chain": 800, "relabelled": 600, "spread": 1500}  # fmt: skip


@pytest.mark.parametrize("family", STRESS_FAMILIES)
def test_every_family_is_seeded_and_consistent_with_its_noise_model(family):
    n = 300
    a, b = stress_graph(family, n, seed=2), stress_graph(family, n, seed=2)
    assert same_graph(a.graph, b.graph) and np.array_equal(a.true_poses, b.true_poses)
    assert not same_graph(a.graph, stress_graph(family, n, seed=3).graph)
    # Measurements drawn from the truth under the graph's own information: the truth's χ²
    # is a χ²(3M) draw (mean 3M, σ √(6M)); 5σ bounds it for every seed.
    m = a.graph.num_edges
    assert abs(chi2(a.graph, a.true_poses) - 3 * m) < 5 * np.sqrt(6 * m)
    exact = stress_graph(family, n, seed=2, noise=False)
    assert chi2(exact.graph, exact.true_poses) < 1e-16 * m


@pytest.mark.parametrize("family", STRESS_FAMILIES)
def test_every_family_without_noise_is_solved_exactly(family):
    sample = stress_graph(family, 300, seed=1, noise=False)
    solution = solve(sample.graph, refine="linear")
    truth = express_in_frame_of(sample.true_poses, 0)
    extent = np.ptp(truth[:, :2], axis=0).max()
    assert np.abs(solution.poses[:, :2] - truth[:, :2]).max() < 1e-8 * extent
    assert np.abs(wrap_angle(solution.poses[:, 2] - truth[:, 2])).max() < 1e-8


def test_the_information_transformations_have_the_shapes_asked_for():
    rng = np.random.default_rng(0)
    info = correlated_information(50, rng, sigma_weak_m=0.15, correlation=0.95)
    cov = np.linalg.inv(info[:, :2, :2])
    rho = cov[:, 0, 1] / np.sqrt(cov[:, 0, 0] * cov[:, 1, 1])
    np.testing.assert_allclose(rho, 0.95)
    np.testing.assert_allclose(np.sqrt(np.linalg.eigvalsh(cov)[:, 1]), 0.15)
    aniso = np.linalg.eigvalsh(anisotropic_information(200, rng, ratio=1e4)[:, :2, :2])
    ratio = aniso[:, 1] / aniso[:, 0]
    assert ratio.max() == pytest.approx(1e4) and ratio.min() >= 1.0 - 1e-9


def test_breaking_the_chain_keeps_the_graph_connected():
    sample = stress_graph("broken-chain", 600, seed=0, breaks=7)
    graph = sample.graph
    consecutive = np.abs(graph.edge_k - graph.edge_i) == 1
    chain = np.zeros(600, dtype=bool)
    chain[np.maximum(graph.edge_i, graph.edge_k)[consecutive]] = True
    assert np.sum(~chain[1:]) == 7  # seven keyframes without an edge to their predecessor
    full = stress_graph("broken-chain", 600, seed=0, breaks=0).graph
    assert full.num_edges - graph.num_edges == 7
    assert break_chain(full, 10_000, np.random.default_rng(0)).num_edges < full.num_edges


def optimum(sample) -> float:
    polished, report = levenberg_marquardt(sample.graph, sample.true_poses)
    assert report.converged
    return chi2(sample.graph, polished)


#: (family, options, linear bound): the bound sits within 3x of the measured excess over
#: the optimum (the measured ratio in the comment), never above the issue's 1.5x. The
#: "was" figures are the linear stage before issue 11, on the benchmark's larger graphs.
CASES = [
    ("correlated", {}, 1.0005),  # 1.00016 (the 3σ rule and the seed's integers: 2875x)
    ("rotated", {}, 1.0002),  # 1.00007 (was 2230x)
    ("anisotropic", {}, 1.006),  # 1.0019 (was 42x)
    ("relabelled", {}, 1.00003),  # 1.00001 (was 30x)
    ("broken-chain", {"breaks": 5}, 1.00001),  # 1.000002
    ("spread", {}, 1.00003),  # 1.0000075 (was 7.5x at 10,000 keyframes)
    ("heading-noise", {"heading_sigma_rad": 0.1}, 1.035),  # 1.0112 (was 1.73x)
    # 1.436 with the linear method's one linearisation of the joint correction (was 10.6x);
    # re-linearised (below) 1.026
    ("heading-noise", {"heading_sigma_rad": 0.3}, 1.5),
]


CASE_IDS = [f"{family}{options.get('heading_sigma_rad', '')}" for family, options, _ in CASES]


@pytest.mark.parametrize(("family", "options", "linear_bound"), CASES, ids=CASE_IDS)
def test_linear_and_gauss_newton_hold_on_every_family(family, options, linear_bound):
    sample = stress_graph(family, SIZES[family], seed=0, **options)
    best = optimum(sample)
    solution = solve(sample.graph, refine="gauss-newton")
    stages = {stage.name: stage for stage in solution.stages}
    assert stages["linear"].chi2 <= linear_bound * best
    assert stages["gauss-newton"].chi2 <= 1.001 * best
    assert stages["gauss-newton"].stop_reason == "converged"


def test_relinearising_the_joint_correction_is_opt_in_and_reaches_the_optimum():
    """`linearisations=3` re-linearises the joint correction while the answer fails the
    noise model's χ² test: no longer the linear method, but what one nonlinear step buys."""
    sample = stress_graph("heading-noise", SIZES["heading-noise"], seed=0, heading_sigma_rad=0.3)
    best = optimum(sample)
    linear = solve(sample.graph)
    again = solve(sample.graph, linearisations=3)
    [one] = [s for s in linear.stages if s.name == "linear"]
    [three] = [s for s in again.stages if s.name == "linear"]
    assert one.details["correction_linearisations"] == 1  # the default is the linear method
    assert three.details["correction_linearisations"] > 1
    assert three.chi2 <= 1.08 * best  # measured 1.026 (one linearisation: 1.436)
    assert three.chi2 < one.chi2


def test_heading_marginals_in_the_position_weights_lose_to_the_joint_correction():
    """LAGO weights the positions by the heading estimate's uncertainty: `R(θ_i) t_ik` gets
    the extra covariance `σ²_θi J Jᵀ`, `J = R'(θ_i) t_ik`. With the exact marginals of the
    linear stage's headings (keyframe 0 held) that is worse than the stage's own positions:
    the marginals grow with the distance from the anchor while the heading errors they stand
    for are correlated, which the joint correction (the same linear model with the full
    heading covariance, sparse) keeps. Measured χ² on the test grid, heading σ 0.3 rad:
    seed 0 5309 against 3840, seed 1 7940 against 5213 (docs/decisions.md)."""
    from linslam.pose_system import PosePattern, PositionPattern
    from linslam.refine import poses_from
    from linslam.solver import linear_stage, solve_seed

    for seed, measured in ((0, 5309.4 / 3840.3), (1, 7940.2 / 5213.4)):
        graph = stress_graph("heading-noise", SIZES["heading-noise"], seed, heading_sigma_rad=0.3)
        graph = graph.graph
        linear = linear_stage(graph, solve_seed(graph).poses)
        theta = linear.poses[:, 2]
        i, k, T = graph.edge_i, graph.edge_k, graph.T_ik
        # The joint correction's normal matrix at `theta` (refine.joint_heading_correction).
        c, s = np.cos(T[:, 2]), np.sin(T[:, 2])
        Rt = np.column_stack([c * T[:, 0] + s * T[:, 1], -s * T[:, 0] + c * T[:, 1]])
        e = np.column_stack([-Rt, wrap_angle(theta[k] - theta[i] - T[:, 2])])
        pattern = PosePattern(graph, 0)
        values, _ = pattern.assemble(
            -(theta[i] + T[:, 2]), Rt[:, ::-1] * [1, -1], graph.information, e
        )
        H = np.zeros((pattern.num_free, pattern.num_free))
        np.add.at(H, (pattern.blocks.rows, pattern.blocks.cols), values)
        H = H + np.tril(H, -1).T
        variance = np.zeros(graph.num_nodes)
        variance[1:] = np.diag(np.linalg.inv(H))[2::3]
        # Positions with the heading variance of each constraint's first end added.
        angle = theta[i] + T[:, 2]
        ca, sa = np.cos(angle), np.sin(angle)
        R = np.stack([np.stack([ca, -sa], -1), np.stack([sa, ca], -1)], -2)
        cov = R @ graph.covariance()[:, :2, :2] @ R.transpose(0, 2, 1)
        ci, si = np.cos(theta[i]), np.sin(theta[i])
        J = np.column_stack([-si * T[:, 0] - ci * T[:, 1], ci * T[:, 0] - si * T[:, 1]])
        cov = cov + variance[i, None, None] * J[:, :, None] * J[:, None, :]
        d = np.column_stack([ci * T[:, 0] - si * T[:, 1], si * T[:, 0] + ci * T[:, 1]])
        xy = PositionPattern(graph, 0).solve(np.linalg.inv(cov), d) + linear.poses[0, :2]
        weighted = chi2(graph, poses_from(theta, xy))
        assert weighted / linear.chi2 - 1.0 > (measured - 1.0) / 3.0  # measured 1.38, 1.52
