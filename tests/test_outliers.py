"""The §5 outlier test (linslam.outliers) and the false-loop injection (linslam.injection)."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from shared_data import data_file

from linslam import EdgeKind, InputError, PoseGraph, read_g2o
from linslam.injection import inject_false_loops
from linslam.outliers import (
    OnlineOutlierFilter,
    OutlierOptions,
    OutlierReport,
    Verdict,
    admitted_graph,
    calibrate_noise_scale,
    detect_outliers,
    evaluate_rejection,
    prior_outlier_probability,
    replay_online,
    variance_thresholds,
)
from linslam.se2 import between_batch, compose_batch

SIGMA_XY_M, SIGMA_THETA_RAD = 0.05, 0.01
INFORMATION = np.diag([1 / SIGMA_XY_M**2, 1 / SIGMA_XY_M**2, 1 / SIGMA_THETA_RAD**2])


def _noisy(T_true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    noise = rng.normal(0.0, [SIGMA_XY_M, SIGMA_XY_M, SIGMA_THETA_RAD], size=T_true.shape)
    return compose_batch(T_true, noise)


def _laps_graph(seed: int = 0, laps: int = 3, side: int = 25, loop_every: int = 2) -> PoseGraph:
    """A robot driving `laps` times round a square (1 m between keyframes, a little wander),
    odometry between consecutive keyframes and a loop closure from every `loop_every`-th
    keyframe of a later lap to the same corner-distance on the first lap. Noise as the
    information says."""
    rng = np.random.default_rng(seed)
    per_lap = 4 * side
    s = np.arange(laps * per_lap) % per_lap
    edge = s // side
    t = (s % side).astype(float)
    corners = np.array([[0, 0], [side, 0], [side, side], [0, side]], float)
    heading = edge * np.pi / 2
    xy = corners[edge] + t[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    xy += rng.normal(0, 0.2, xy.shape)  # the laps do not retrace each other exactly
    poses = np.column_stack([xy, heading + rng.normal(0, 0.05, len(s))])
    n = len(poses)
    pairs = [(a, a + 1) for a in range(n - 1)]
    pairs += [(int(b % per_lap), int(b)) for b in range(per_lap, n, loop_every)]
    i, k = np.array(pairs).T
    T = _noisy(between_batch(poses[i], poses[k]), rng)
    kind = np.where(k - i == 1, EdgeKind.ODOMETRY, EdgeKind.LOOP)
    info = np.broadcast_to(INFORMATION, (len(i), 3, 3))
    return PoseGraph.from_edges(
        None, i, k, T, information=info, kind=kind, initial_poses=poses[np.argsort(np.arange(n))]
    )


# --- injection -------------------------------------------------------------------------------


def test_injection_appends_non_consecutive_pairs_with_loop_information():
    graph = _laps_graph()
    spoiled, injected = inject_false_loops(graph, 40, seed=3)
    m = graph.num_edges
    assert spoiled.num_edges == m + 40 and injected.shape == (m + 40,)
    assert not injected[:m].any() and injected[m:].all()
    np.testing.assert_array_equal(spoiled.T_ik[:m], graph.T_ik)
    gap = spoiled.edge_k[m:] - spoiled.edge_i[m:]
    assert np.all(gap >= 2)
    assert np.all(spoiled.kind[m:] == EdgeKind.LOOP)
    assert np.all(np.abs(spoiled.T_ik[m:, :2]) <= 3.0)
    loop_info = graph.information[graph.kind == EdgeKind.LOOP]
    for info in spoiled.information[m:]:
        assert np.any(np.all(np.isclose(loop_info, info), axis=(1, 2)))


def test_injection_is_seeded_and_refuses_a_negative_count():
    graph = _laps_graph()
    a, _ = inject_false_loops(graph, 10, seed=5)
    b, _ = inject_false_loops(graph, 10, seed=5)
    c, _ = inject_false_loops(graph, 10, seed=6)
    np.testing.assert_array_equal(a.T_ik, b.T_ik)
    assert not np.array_equal(a.T_ik, c.T_ik)
    with pytest.raises(InputError):
        inject_false_loops(graph, -1, seed=0)


def test_injection_box_can_span_the_map():
    graph = _laps_graph()
    spoiled, _ = inject_false_loops(graph, 200, seed=1, translation_half_width_m=None)
    # the map is ~25 m across: false translations reach well beyond a few metres
    assert np.abs(spoiled.T_ik[graph.num_edges :, :2]).max() > 8.0


# --- priors and calibration ------------------------------------------------------------------


def test_prior_probability_follows_the_variance_bands():
    variance = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    p = prior_outlier_probability(variance, (2.0, 4.0))
    np.testing.assert_allclose(p, [0.1, 0.1, 0.2, 0.2, 0.3, 0.3])
    equal = np.full(5, 0.02)
    assert np.all(prior_outlier_probability(equal, variance_thresholds(equal)) == 0.1)


def test_noise_calibration_recovers_a_covariance_scale():
    rng = np.random.default_rng(0)
    chi2_3dof = rng.chisquare(3, size=4000)
    assert calibrate_noise_scale(chi2_3dof) == pytest.approx(1.0, rel=0.1)
    assert calibrate_noise_scale(0.01 * chi2_3dof) == pytest.approx(0.01, rel=0.1)
    assert calibrate_noise_scale(chi2_3dof[:10]) == 1.0  # too few to say


def test_options_refuse_unknown_keys():
    with pytest.raises(pydantic.ValidationError):
        OutlierOptions(max_run=10)


# --- batch -----------------------------------------------------------------------------------


def test_injected_false_loops_are_caught_and_true_loops_kept():
    graph = _laps_graph(seed=1)
    n_loops = int(np.sum(graph.kind == EdgeKind.LOOP))
    spoiled, injected = inject_false_loops(graph, n_loops // 10, seed=2)
    report = detect_outliers(spoiled)
    scores = evaluate_rejection(report, injected)
    assert scores["injected"] == n_loops // 10
    assert scores["recall"] >= 0.95
    assert scores["precision"] >= 0.9
    true_loops = (spoiled.kind == EdgeKind.LOOP) & ~injected
    assert np.mean(report.admitted_mask[true_loops]) >= 0.95
    # nothing is dropped silently: every flagged constraint carries a reason
    for e in np.flatnonzero(report.flagged_mask):
        assert report.reasons[e] and report.verdicts[e] != Verdict.ADMITTED
    assert admitted_graph(spoiled, report).num_edges == int(report.admitted_mask.sum())


def test_odometry_chain_is_trusted():
    graph = _laps_graph()
    report = detect_outliers(graph)
    odometry = graph.kind == EdgeKind.ODOMETRY
    assert not report.tested_mask[odometry].any()
    assert np.all(report.verdicts[odometry] == Verdict.ADMITTED)


def _parallel_graph(wrong: int | None, copies: int = 10) -> tuple[PoseGraph, int]:
    """A 200-keyframe straight chain and `copies` parallel closures from 0 to 199 (beyond
    three odometry runs), one of them (`wrong`) off by 2 m and 0.5 rad."""
    rng = np.random.default_rng(4)
    n = 200
    poses = np.column_stack([np.arange(n) * 1.0, np.zeros(n), np.zeros(n)])
    i = list(range(n - 1)) + [0] * copies
    k = list(range(1, n)) + [n - 1] * copies
    T = _noisy(between_batch(poses[i], poses[k]), rng)
    if wrong is not None:
        T[n - 1 + wrong] += [2.0, -1.5, 0.5]
    info = np.broadcast_to(INFORMATION, (len(i), 3, 3))
    graph = PoseGraph.from_edges(None, i, k, T, information=info)
    return graph, n - 1 + (wrong if wrong is not None else 0)


def test_a_parallel_constraint_that_disagrees_is_rejected_by_the_iqr_fences():
    options = OutlierOptions(extended_max_hops=0)
    graph, wrong = _parallel_graph(wrong=2)
    report = detect_outliers(graph, options)
    assert report.verdicts[wrong] == Verdict.REJECTED
    assert "IQR fences" in report.reasons[wrong]
    others = np.flatnonzero(report.tested_mask)
    others = others[others != wrong]
    assert np.all(report.verdicts[others] == Verdict.ADMITTED)
    # pass 2 takes the rejected one out of the others' alternatives
    assert np.all(report.num_alternatives[others] == 8)
    assert all("IQR fences" in report.reasons[e] for e in others)


def test_a_constraint_without_alternative_is_unverifiable_and_excluded_by_default():
    graph, e = _parallel_graph(wrong=None, copies=1)
    no_extended = OutlierOptions(extended_max_hops=0)
    report = detect_outliers(graph, no_extended)
    assert report.verdicts[e] == Verdict.UNVERIFIABLE
    assert not report.admitted_mask[e]
    admit = detect_outliers(graph, no_extended.model_copy(update={"unverifiable": "admit"}))
    assert admit.admitted_mask[e]
    # the extended search compares it with the whole odometry chain, which agrees
    assert detect_outliers(graph).verdicts[e] == Verdict.ADMITTED


def test_batch_detection_is_deterministic():
    graph = _laps_graph(seed=2)
    spoiled, injected = inject_false_loops(graph, 12, seed=9)
    a, b = detect_outliers(spoiled), detect_outliers(spoiled)
    np.testing.assert_array_equal(a.verdicts, b.verdicts)
    assert a.reasons == b.reasons
    assert evaluate_rejection(a, injected) == evaluate_rejection(b, injected)


def test_evaluate_rejection_counts_true_and_false_positives():
    verdicts = np.array(
        [Verdict.ADMITTED, Verdict.REJECTED, Verdict.UNVERIFIABLE, Verdict.REJECTED]
    )
    report = OutlierReport(
        verdicts=verdicts.astype(np.int8),
        reasons=("", "", "", ""),
        num_alternatives=np.zeros(4, np.int64),
        tested_mask=np.ones(4, bool),
        prior_probability=np.full(4, 0.1),
    )
    scores = evaluate_rejection(report, np.array([True, True, False, False]))
    assert scores["injected"] == 2 and scores["flagged"] == 3
    assert scores["true_positives"] == 1 and scores["false_positives"] == 2
    assert scores["recall"] == 0.5 and scores["precision"] == pytest.approx(1 / 3)
    with pytest.raises(InputError):
        evaluate_rejection(report, np.array([True]))


# --- odometry runs -----------------------------------------------------------------------------


def test_runs_compose_like_the_chained_odometry_with_first_order_covariance():
    """A run's prefix-product transform equals the chained odometry; its covariance matches
    Monte Carlo of the chained noise."""
    from linslam.outliers.batch import _support_graph_of
    from linslam.outliers.paths import RUN

    rng = np.random.default_rng(7)
    n = 30
    steps = np.column_stack(
        [rng.uniform(0.5, 1.5, n - 1), rng.normal(0, 0.3, n - 1), rng.normal(0, 0.2, n - 1)]
    )
    sigma = np.array([0.02, 0.01, 0.005])
    info = np.broadcast_to(np.diag(1 / sigma**2), (n - 1, 3, 3))
    graph = PoseGraph.from_edges(None, np.arange(n - 1), np.arange(1, n), steps, information=info)
    sg, _, _ = _support_graph_of(graph, OutlierOptions())
    T_run, C_run = sg._hop_transforms(np.array([RUN, RUN]), np.array([3, 27]), np.array([27, 3]))
    chained = np.zeros(3)
    for s in steps[3:27]:
        chained = compose_batch(chained, s)
    np.testing.assert_allclose(T_run[0], chained, atol=1e-9)
    np.testing.assert_allclose(compose_batch(T_run[0], T_run[1]), np.zeros(3), atol=1e-9)
    # Monte Carlo: perturb every step on the right, compare the run's right-perturbation error
    samples = np.zeros((4000, 3))
    for s in steps[3:27]:
        samples = compose_batch(samples, compose_batch(s, rng.normal(0, sigma, (4000, 3))))
    err = between_batch(np.broadcast_to(chained, samples.shape), samples)
    C_mc = np.cov(err.T)
    np.testing.assert_allclose(np.sqrt(np.diag(C_run[0])), np.sqrt(np.diag(C_mc)), rtol=0.08)


# --- online ----------------------------------------------------------------------------------


def _straight_chain(flt: OnlineOutlierFilter, n: int, rng: np.random.Generator) -> np.ndarray:
    """Keyframes 0..n-1 one metre apart along x, fed as odometry; returns the true poses."""
    poses = np.column_stack([np.arange(n) * 1.0, np.zeros(n), np.zeros(n)])
    flt.add_keyframe(0)
    for a in range(n - 1):
        T = _noisy(between_batch(poses[a], poses[a + 1])[None], rng)[0]
        flt.add_odometry(a, a + 1, T, INFORMATION)
    return poses


def test_online_closure_is_pending_until_support_arrives_then_a_wrong_one_is_rejected():
    rng = np.random.default_rng(11)
    flt = OnlineOutlierFilter()
    poses = _straight_chain(flt, 400, rng)
    assert flt.take_changes() == []  # trusted odometry never changes

    def closure(i: int, k: int) -> np.ndarray:
        return _noisy(between_batch(poses[i], poses[k])[None], rng)[0]

    first = flt.add_constraint(10, 390, closure(10, 390), INFORMATION)
    assert flt.verdict(first) == Verdict.PENDING
    assert flt.take_changes() == []

    second = flt.add_constraint(12, 392, closure(12, 392), INFORMATION)
    assert flt.verdict(second) == Verdict.ADMITTED
    assert flt.verdict(first) == Verdict.ADMITTED
    changes = {(c.edge, c.old, c.new) for c in flt.take_changes()}
    assert (first, Verdict.PENDING, Verdict.ADMITTED) in changes
    assert (second, Verdict.PENDING, Verdict.ADMITTED) in changes

    wrong = flt.add_constraint(14, 394, closure(14, 394) + np.array([3.0, 2.0, 1.0]), INFORMATION)
    assert flt.verdict(wrong) == Verdict.REJECTED
    assert "disagrees" in flt.reason(wrong)
    assert flt.verdict(first) == Verdict.ADMITTED and flt.verdict(second) == Verdict.ADMITTED
    assert [(c.edge, c.new) for c in flt.take_changes()] == [(wrong, Verdict.REJECTED)]


def test_online_revokes_an_admitted_closure_when_true_ones_outvote_it():
    """Two false closures that agree with each other (perceptual aliasing) are admitted
    together; true closures arriving later outvote them, and the changes say remove them."""
    rng = np.random.default_rng(13)
    flt = OnlineOutlierFilter()
    poses = _straight_chain(flt, 400, rng)

    def closure(i: int, k: int) -> np.ndarray:
        return _noisy(between_batch(poses[i], poses[k])[None], rng)[0]

    # the same 2 m / 0.4 rad error on both: consistent with each other, not with the chain
    shift = np.array([0.0, 2.0, 0.4])
    alias = [flt.add_constraint(a, a + 380, compose_batch(closure(a, a + 380), shift), INFORMATION)
             for a in (10, 12)]  # fmt: skip
    assert all(flt.verdict(e) == Verdict.ADMITTED for e in alias)
    flt.take_changes()
    true = [flt.add_constraint(a, a + 380, closure(a, a + 380), INFORMATION) for a in (9, 11, 13)]
    assert all(flt.verdict(e) == Verdict.ADMITTED for e in true)
    assert all(flt.verdict(e) == Verdict.REJECTED for e in alias)
    revoked = {c.edge for c in flt.take_changes() if c.old == Verdict.ADMITTED}
    assert revoked == set(alias)


def test_online_paths_through_rejected_closures_have_no_vote_in_the_fences():
    """Three false closures rejected by the χ² fallback (provisional verdicts) must not vote
    in the IQR fences of a fourth: with them, its 8 alternatives (5 true, 3 false and far
    apart) put the fences so wide that the fourth, 4 m off, fitted inside them (the
    warehouse patrols' 24-31 m, 90°-wrong admissions, docs/decisions.md)."""
    rng = np.random.default_rng(17)
    flt = OnlineOutlierFilter()
    poses = _straight_chain(flt, 400, rng)

    def closure(i: int, k: int, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
        T = _noisy(between_batch(poses[i], poses[k])[None], rng)[0]
        return compose_batch(T, np.asarray(shift, float))

    true = [flt.add_constraint(a, a + 370, closure(a, a + 370), INFORMATION)
            for a in (10, 12, 14, 16, 18)]  # fmt: skip
    assert all(flt.verdict(e) == Verdict.ADMITTED for e in true)
    false = [flt.add_constraint(a, a + 370, closure(a, a + 370, (dx, 0.0, 0.0)), INFORMATION)
             for a, dx in ((11, -8.0), (13, 8.0), (15, 16.0))]  # fmt: skip
    assert all(flt.verdict(e) == Verdict.REJECTED for e in false)
    wrong = flt.add_constraint(17, 387, closure(17, 387, (4.0, 0.0, 0.0)), INFORMATION)
    assert flt.verdict(wrong) == Verdict.REJECTED
    # the 3 paths through rejected closures vote only in the χ² majority: with them in the
    # fences, it was admitted "inside the IQR fences of 8 alternative paths"
    assert "disagrees with 8 of 8 alternative paths" in flt.reason(wrong)
    assert all(flt.verdict(e) == Verdict.ADMITTED for e in true)


def test_online_pending_closure_resolved_by_the_extended_search():
    rng = np.random.default_rng(12)
    flt = OnlineOutlierFilter()
    poses = _straight_chain(flt, 200, rng)
    T = _noisy(between_batch(poses[:1], poses[199:]), rng)[0]
    e = flt.add_constraint(0, 199, T, INFORMATION)
    assert flt.verdict(e) == Verdict.PENDING
    flt.resolve_pending()
    assert flt.verdict(e) == Verdict.ADMITTED
    assert [(c.edge, c.old, c.new) for c in flt.take_changes()] == [
        (e, Verdict.PENDING, Verdict.ADMITTED)
    ]


def test_online_replay_catches_injected_loops_like_the_batch():
    graph = _laps_graph(seed=3)
    spoiled, injected = inject_false_loops(graph, 15, seed=4)
    flt = replay_online(spoiled)
    verdicts = np.empty(spoiled.num_edges, np.int8)
    verdicts[flt.arrival_order] = flt.verdicts
    flagged = verdicts != Verdict.ADMITTED
    assert np.sum(flagged & injected) / injected.sum() >= 0.95
    assert np.sum(flagged & injected) / flagged.sum() >= 0.9


def test_online_refuses_bad_input():
    flt = OnlineOutlierFilter()
    flt.add_odometry(0, 1, [1.0, 0.0, 0.0], INFORMATION)
    with pytest.raises(InputError, match="keyframe 7"):
        flt.add_constraint(0, 7, [1.0, 0.0, 0.0], INFORMATION)
    with pytest.raises(InputError, match="last keyframe"):
        flt.add_odometry(0, 2, [1.0, 0.0, 0.0], INFORMATION)
    with pytest.raises(InputError, match="positive definite"):
        flt.add_odometry(1, 2, [1.0, 0.0, 0.0], -INFORMATION)
    with pytest.raises(InputError, match="finite"):
        flt.add_constraint(0, 1, [np.nan, 0.0, 0.0], INFORMATION)


# --- real data ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["intel", "manhattan"])
def test_ten_percent_injected_loops_on_real_data_meet_the_targets(name):
    graph = read_g2o(data_file(name))
    n_loops = int(np.sum(graph.kind == EdgeKind.LOOP))
    for seed in (0, 1):
        spoiled, injected = inject_false_loops(graph, round(0.1 * n_loops), seed)
        scores = evaluate_rejection(detect_outliers(spoiled), injected)
        assert scores["recall"] >= 0.95, scores
        assert scores["precision"] >= 0.9, scores


# --- §5: paths through constraints of low prior outlier probability come first -------------


def test_alternative_paths_through_low_prior_constraints_come_first_even_with_more_hops():
    import math

    from linslam.outliers.paths import CON, NONE, RUN, SupportGraph

    # A chain of 21 keyframes whose runs are at most 2 keyframes long: the chain alone needs
    # 10 hops from 0 to 20, beyond max_hops = 3, so only constraints make alternatives.
    options = OutlierOptions(max_run_keyframes=2, max_alternatives=1)
    sg = SupportGraph(options)
    step, cov = np.array([1.0, 0.0, 0.0]), np.eye(3) * 1e-4
    sg.append_node(None, None)
    for _ in range(20):
        sg.append_node(step, cov)
    cost = {p: -math.log1p(-p) for p in options.prior_probabilities}  # 0.1, 0.2, 0.3
    T = np.array([20.0, 0.0, 0.0])
    tested = sg.append_edge(0, 20, T, cov, cost[0.2], True)
    # one hop, prior 0.3 (cost 0.357) against three hops through prior-0.1 constraints:
    # 0 -> 10 -> 18 and a run 18 -> 20 (cost 3 x 0.105 = 0.316)
    risky = sg.append_edge(0, 20, T, cov, cost[0.3], True)
    first = sg.append_edge(0, 10, np.array([10.0, 0.0, 0.0]), cov, cost[0.1], True)
    second = sg.append_edge(10, 18, np.array([8.0, 0.0, 0.0]), cov, cost[0.1], True)
    sg.build_csr()
    paths, owner = sg.candidate_paths(np.array([tested]))
    assert owner.tolist() == [0]  # max_alternatives = 1: the best path only
    hops = [tuple(hop) for hop in paths[0].tolist()]
    assert hops == [(CON, first, 0), (CON, second, 0), (RUN, 18, 20)]
    # With room for two, the one-hop risky constraint comes second.
    sg.options = OutlierOptions(max_run_keyframes=2, max_alternatives=2)
    paths, _ = sg.candidate_paths(np.array([tested]))
    assert tuple(paths[1][1]) == (CON, risky, 0)  # the parallel constraint, no runs around it
    assert paths[1][0][0] == paths[1][2][0] == NONE
