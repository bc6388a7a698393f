"""The online back-end on the auxiliary-pose graph (`linslam.online.auxiliary`): keyframe
indices outside, the comb `y_{k-1} → y_k`, `x_k → y_k` inside, equal to the batch solve of
that graph; the causal split of `frontends.uncertainty.CausalOdometrySplit`."""

import numpy as np
import pytest

from frontends.config import UncertaintyConfig
from frontends.uncertainty import CausalOdometrySplit, drift_variance
from linslam import SE2, GpsMeasurements, InputError, solve
from linslam.auxiliary import with_auxiliary_poses
from linslam.graph import EdgeKind
from linslam.online import GatedBackEnd
from linslam.online.auxiliary import AuxiliaryOnlineBackEnd
from linslam.refine import express_in_frame_of
from linslam.se2 import between_batch, compose_batch, wrap_angle

#: a step's variance and its split (drift share 0.1 of each axis, the rest the keyframes')
STEP = np.diag([1e-4, 1e-4, 1e-5])
DRIFT = 0.1 * STEP
REGISTRATION = 0.45 * STEP


def _stream(n: int = 160, seed: int = 0, gps_every: int = 0):
    """A 60-keyframe circle driven `n / 60` times: per-keyframe registration errors plus a
    drift per step, closures to the keyframe one lap back every third keyframe, 0.5 m fixes."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 3))
    for j in range(1, n):
        x[j] = compose_batch(x[j - 1], np.array([0.5, 0.0, 2 * np.pi / 60]))
    a = rng.multivariate_normal(np.zeros(3), REGISTRATION, n)
    a[0] = 0.0  # keyframe 0 is the origin, with no registration error of its own
    true_steps = between_batch(x[:-1], x[1:])
    steps = true_steps + a[1:] - a[:-1] + rng.multivariate_normal(np.zeros(3), DRIFT, n - 1)
    closures = [
        (k - 60, k, between_batch(x[k - 60][None], x[k][None])[0]
         + rng.multivariate_normal(np.zeros(3), STEP))
        for k in range(60, n, 3)
    ]  # fmt: skip
    fixes = [
        (k, x[k, :2] + rng.normal(0.0, 0.5, 2)) for k in range(gps_every or n, n, gps_every or n)
    ]
    return x, steps, closures, fixes


def _run(backend, steps, closures, fixes):
    backend.add_keyframe(SE2(), STEP)
    for k in range(1, len(steps) + 1):
        backend.add_keyframe(SE2.from_array(steps[k - 1]), STEP, DRIFT, REGISTRATION)
        for i, kk, T in closures:
            if kk == k:
                backend.add_constraint(i, kk, SE2.from_array(T), STEP)
        for kf, east_north in fixes:
            if kf == k:
                backend.add_gps_enu(kf, east_north[0], east_north[1], 0.5)
        assert backend.estimate().shape == (k + 1, 3)  # keyframe indices outside
    return backend.estimate(exact=True)


def _batch_comb(backend, gps=None):
    """The batch linear stage on the comb (`linslam.auxiliary`), keyframe 0 without a tie of
    its own: step 1's drift carries keyframe 1's registration error in its place."""
    graph = backend.graph()
    odometry = int(np.sum(graph.kind == EdgeKind.ODOMETRY))
    drift = np.repeat(DRIFT[None], odometry, axis=0)
    drift[0] = DRIFT + REGISTRATION
    registration = np.repeat(REGISTRATION[None], graph.num_nodes, axis=0)
    registration[0] = 1e-12 * np.eye(3)  # x_0 = y_0
    aux = with_auxiliary_poses(graph, drift, registration)
    poses = aux.keyframe_poses(solve(aux.graph, gps=gps).poses)
    return poses if gps is not None else express_in_frame_of(poses, 0)  # ENU with GPS


def _largest_difference(a, b) -> float:
    return float(
        max(np.abs(a[:, :2] - b[:, :2]).max(), np.abs(wrap_angle(a[:, 2] - b[:, 2])).max())
    )


def test_online_auxiliary_equals_the_batch_solve_of_the_comb():
    _, steps, closures, _ = _stream()
    backend = AuxiliaryOnlineBackEnd()
    online = _run(backend, steps, closures, [])
    # measured 3.0e-8 m (the placeholder links' share of the information, 1e-6)
    assert _largest_difference(online, _batch_comb(backend)) < 1e-7
    assert backend.auxiliary_graph().num_nodes == 2 * len(online) - 1


def test_online_auxiliary_with_gps_equals_the_batch_gps_solve():
    _, steps, closures, fixes = _stream(gps_every=5)
    backend = AuxiliaryOnlineBackEnd()
    online = _run(backend, steps, closures, fixes)
    gps = backend.gps_measurements()
    np.testing.assert_array_equal(gps.keyframe, [k for k, _ in fixes])  # keyframe indices
    batch = _batch_comb(backend, GpsMeasurements(gps.keyframe, gps.enu_m, gps.sigma_m))
    # measured 4.9e-8 m (ENU frame: the fixes hold it)
    assert _largest_difference(online, batch) < 1.5e-7


def test_gated_auxiliary_rebuild_forgets_a_removed_closure():
    _, steps, closures, _ = _stream(n=130)
    gated = GatedBackEnd(outliers=None, odometry_model="auxiliary")
    _run(gated, steps, closures, [])
    false = gated.add_constraint(3, 100, SE2(2.0, 0.0, 0.0), STEP)
    gated.remove_constraint(false)
    plain = AuxiliaryOnlineBackEnd()
    _run(plain, steps, closures, [])
    assert gated.rebuilds == 1
    # measured 2.0e-8 m: the replay places the auxiliary poses without the estimates read
    # on the way, so its placeholder links (share 1e-6) hold other values
    assert _largest_difference(gated.estimate(exact=True), plain.estimate(exact=True)) < 6e-8


def test_causal_split_keeps_the_steps_variance_and_sees_no_later_step():
    rng = np.random.default_rng(3)
    # MA(1) + random walk disagreements: Σ_a = 1, Σ_w = 0.09 per axis (test_auxiliary.py)
    a = rng.normal(size=(1201, 3))
    d = a[1:] - a[:-1] + 0.3 * rng.normal(size=(1200, 3))
    V = np.diag([2.09, 2.09, 2.09])
    split = CausalOdometrySplit()
    for j in range(1200):
        drift, registration = split.split(V, d[j])
        if j == 600:
            at_600 = drift
    # a step claims its own variance: Σ_w + 2 Σ_a = V
    np.testing.assert_allclose(drift + 2 * registration, V, rtol=1e-12)
    # the drift from the last 1000 steps: 0.09 per axis (the batch estimator's accuracy)
    assert np.all((np.diag(drift) > 0.03) & (np.diag(drift) < 0.3))
    # causal: step 600's drift is the estimator's on steps 0..600, nothing after
    np.testing.assert_allclose(np.diag(at_600), drift_variance(d[:601]), rtol=1e-12)
    # no disagreement (warming up): all drift
    drift0, registration0 = CausalOdometrySplit().split(V, None)
    np.testing.assert_allclose(drift0, V)
    assert np.all(np.linalg.eigvalsh(registration0) > 0)


def test_long_run_and_the_auxiliary_model_are_refused_together():
    with pytest.raises(ValueError, match="scaled twice"):
        UncertaintyConfig(long_run=True, odometry_model="auxiliary")
    # "auto" falls back to the chain, whose covariances already carry the long run
    auto = UncertaintyConfig(odometry_model="auto")
    assert (
        UncertaintyConfig(long_run=True, odometry_model="auto").resolved_odometry_model(gps=True)
        == "chain"
    )
    assert auto.resolved_odometry_model(gps=True) == "auxiliary"
    assert auto.resolved_odometry_model(gps=False) == "chain"
    assert auto.resolved_odometry_model(True, "none") == "chain"
    # the default is the chain, GPS or not (the auxiliary model's cost, README)
    assert UncertaintyConfig().resolved_odometry_model(gps=True) == "chain"


def test_auxiliary_model_refuses_other_refine_stages():
    with pytest.raises(InputError, match="refine='linear' only"):
        AuxiliaryOnlineBackEnd(refine="none")
    with pytest.raises(InputError, match="odometry_model"):
        GatedBackEnd(odometry_model="banded")
