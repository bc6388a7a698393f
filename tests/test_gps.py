"""GPS in the solver (§4.2): conversions, triangles, the ENU output frame, and what GPS buys."""

import numpy as np
import pytest

from linslam import InputError, PoseGraph, solve
from linslam.gps import (
    GeodeticOrigin,
    GpsMeasurements,
    GpsOptions,
    attach_fixes_by_time,
    consecutive_triangles,
    geodetic_to_enu,
    gps_triangles,
    wide_triangles,
)
from linslam.se2 import SE2, align_batch, between_batch, compose_batch, wrap_angle
from linslam.synthetic import graph_from_trajectory, random_trajectory

ORIGIN = GeodeticOrigin(47.3769, 8.5417, 408.0)


def loop_1km(step_m: float = 2.0) -> np.ndarray:
    """A 300 m x 200 m rounded rectangle (about 1 km), keyframes every `step_m`, in ENU."""
    straight = [(300.0, 0.0), (200.0, np.pi / 2), (300.0, np.pi), (200.0, -np.pi / 2)]
    poses = [np.array([0.0, 0.0, 0.0])]
    for length, heading in straight:
        for _ in range(int(length / step_m)):
            last = poses[-1]
            turn = wrap_angle(heading - last[2])
            poses.append(compose_batch(last, np.array([step_m, 0.0, 0.25 * turn])))
    return np.array(poses)


def drifting_odometry(truth, rng, scale=1.02, heading_bias_rad=4e-4, sigma_xy=0.02, sigma_th=1e-3):
    """Odometry with a scale error and a heading bias, information of the nominal noise only."""
    rel = between_batch(truth[:-1], truth[1:])
    rel[:, :2] *= scale
    rel[:, 2] += heading_bias_rad
    rel += rng.normal(size=rel.shape) * [sigma_xy, sigma_xy, sigma_th]
    n = len(truth)
    info = np.diag([sigma_xy**-2, sigma_xy**-2, sigma_th**-2])
    return PoseGraph.from_edges(
        np.arange(n),
        np.arange(n - 1),
        np.arange(1, n),
        rel,
        information=np.broadcast_to(info, (n - 1, 3, 3)).copy(),
    )


def fixes(truth, rng, every=5, sigma_m=3.0, noise=True):
    keyframes = np.arange(0, len(truth), every)
    enu = truth[keyframes, :2] + (rng.normal(size=(len(keyframes), 2)) * sigma_m if noise else 0.0)
    return GpsMeasurements.from_fixes(keyframes, enu, sigma_m)


def rmse(estimate, truth):
    return float(np.sqrt(np.mean(np.sum((estimate[:, :2] - truth[:, :2]) ** 2, axis=1))))


def rmse_aligned(estimate, truth):
    """RMSE after the best rigid alignment (what GPS-off gets at most)."""
    from linslam.gps import align_to_fixes

    gps = GpsMeasurements(np.arange(len(truth)), truth[:, :2], np.ones(len(truth)))
    theta, t = align_to_fixes(estimate[:, :2], gps)
    return rmse(align_batch(estimate, SE2(t[0], t[1], theta)), truth)


def test_geodetic_round_trip_is_below_a_millimetre():
    import pymap3d

    rng = np.random.default_rng(0)
    enu = rng.uniform(-2000, 2000, (100, 2))
    lat, lon, alt = pymap3d.enu2geodetic(
        enu[:, 0], enu[:, 1], 0.0, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m
    )
    back = geodetic_to_enu(lat, lon, alt, ORIGIN)
    assert np.abs(back - enu).max() < 1e-3


def test_origin_defaults_to_the_first_fix():
    gps, origin = GpsMeasurements.from_geodetic([3, 7], [47.0, 47.001], [8.0, 8.0], 2.0)
    assert origin == GeodeticOrigin(47.0, 8.0, 0.0)
    assert np.allclose(gps.enu_m[0], 0.0) and gps.enu_m[1, 1] == pytest.approx(111.2, abs=0.5)


def test_fixes_attach_to_the_nearest_keyframe_in_time():
    got = attach_fixes_by_time([0.0, 1.04, 2.6, 9.0], [0.0, 1.0, 2.0, 3.0], max_dt_s=0.5)
    assert got.tolist() == [0, 1, 3, -1]


def test_repeated_fixes_of_a_keyframe_are_fused_by_inverse_variance():
    gps = GpsMeasurements.from_fixes([4, 4, 1], [[0, 0], [3, 0], [1, 1]], [1.0, 2.0, 1.0])
    assert gps.keyframe.tolist() == [1, 4]
    assert gps.enu_m[1, 0] == pytest.approx(0.6)
    assert gps.sigma_m[1] == pytest.approx((1 + 0.25) ** -0.5)


def test_wide_triangles_respect_eps_and_the_side_ratio_and_are_seeded():
    rng = np.random.default_rng(1)
    gps = GpsMeasurements.from_fixes(np.arange(200), rng.uniform(0, 500, (200, 2)), 2.0)
    options = GpsOptions(eps_m=20.0, p_thres=2.0, f_max=5000, delta_req=50, seed=3)
    tri = wide_triangles(gps, options)
    assert len(tri) == 50
    z = gps.enu_m[:, 0] + 1j * gps.enu_m[:, 1]
    for i, j, k in zip(tri.i, tri.j, tri.k, strict=True):
        sides = np.abs([z[i] - z[j], z[i] - z[k], z[j] - z[k]])
        assert sides.min() > 20.0 and sides.max() / sides.min() < 2.0
    again = wide_triangles(gps, options)
    assert np.array_equal(again.i, tri.i) and np.array_equal(again.k, tri.k)
    assert not np.array_equal(
        wide_triangles(gps, GpsOptions(**{**options.__dict__, "seed": 4})).i, tri.i
    )


def test_rejected_draws_are_redrawn_not_the_end_of_the_search():
    # Most random triples of a long line are slivers; a `break` would find almost nothing.
    xy = np.column_stack([np.linspace(0, 1000, 300), np.zeros(300)])
    xy[::10, 1] = np.linspace(0, 400, 30)
    gps = GpsMeasurements.from_fixes(np.arange(300), xy, 1.0)
    tri = wide_triangles(gps, GpsOptions(eps_m=10, p_thres=3.0, f_max=20_000, delta_req=20))
    assert len(tri) == 20


def test_consecutive_triangles_skip_coincident_fixes():
    gps = GpsMeasurements.from_fixes(
        np.arange(5), [[0, 0], [10, 0], [10, 0.5], [20, 5], [30, 0]], 1.0
    )
    tri = consecutive_triangles(gps, eps_m=2.0)
    # Triples (0,1,2) and (1,2,3) contain the 0.5 m side; only (2,3,4) survives.
    assert tri.i.tolist() == [3] and sorted([tri.j[0], tri.k[0]]) == [2, 4]


@pytest.mark.parametrize("refine", ["none", "linear", "gauss-newton"])
def test_noise_free_odometry_and_gps_give_the_truth_in_enu(refine):
    rng = np.random.default_rng(2)
    truth = align_batch(random_trajectory(150, rng), SE2(120.0, -40.0, 0.7))
    graph = graph_from_trajectory(truth, rng, loop_radius_m=0.0)
    gps = fixes(truth, rng, every=4, sigma_m=2.0, noise=False)
    solution = solve(graph, refine=refine, gps=gps, gps_options=GpsOptions(eps_m=3.0))
    assert solution.frame == "enu" and solution.gps_triangles > 0
    assert np.abs(solution.poses[:, :2] - truth[:, :2]).max() < 1e-6
    assert np.abs(wrap_angle(solution.poses[:, 2] - truth[:, 2])).max() < 1e-8


@pytest.mark.parametrize("seed", [3, 4])
def test_gps_bounds_the_drift_of_a_1km_loop(seed):
    # 1% scale drift and 0.3 mrad of heading bias per 2 m step (8.6° per km): systematic
    # errors the odometry's information does not admit, as real odometry drifts.
    rng = np.random.default_rng(seed)
    truth = loop_1km()  # starts at the ENU origin heading east, so GPS-off's frame is ENU too
    graph = drifting_odometry(truth, rng, scale=1.01, heading_bias_rad=3e-4)
    gps = fixes(truth, rng, every=5, sigma_m=3.0)
    with_gps = solve(graph, refine="linear", gps=gps)
    without = solve(graph, refine="linear")
    error_on = rmse(with_gps.poses, truth)
    error_off = rmse(without.poses, truth)
    assert error_on <= 2.0
    assert error_on <= 0.5 * error_off
    # Even the best rigid alignment of the GPS-off answer does not catch up.
    assert error_on < rmse_aligned(without.poses, truth)


def test_gps_triangles_help_the_seed_stage_where_odometry_drifts_far_beyond_the_gps_noise():
    """§4.2 on the seed stage alone (refine="none"): the triangles are the only way GPS
    shapes the seed's answer (without them the fixes only place it in ENU).

    1 km loop, 5 % scale drift and 2 mrad of heading bias per 2 m step, fixes σ 1 m every
    10 m. Measured RMSE in ENU: 42.1 m without triangles, 3.05 m with both kinds (0.072x),
    5.2 m with the wide ones alone (0.12x). Where drift is small against the GPS noise the
    triangles cost accuracy instead (1 % drift, σ 3 m: 6.6 m without, 37.7 m with), and the
    consecutive triangles alone are worse in every case measured (docs/decisions.md).
    """
    rng = np.random.default_rng(3)
    truth = loop_1km()
    graph = drifting_odometry(truth, rng, scale=1.05, heading_bias_rad=2e-3)
    gps = fixes(truth, rng, every=5, sigma_m=1.0)
    no_triangles = GpsOptions(consecutive=False, wide=False)
    off = solve(graph, refine="none", gps=gps, gps_options=no_triangles)
    both = solve(graph, refine="none", gps=gps)
    wide = solve(graph, refine="none", gps=gps, gps_options=GpsOptions(consecutive=False))
    assert off.gps_triangles == 0 and both.gps_triangles > 0
    assert rmse(both.poses, truth) < 0.2 * rmse(off.poses, truth)  # measured 0.072
    assert rmse(wide.poses, truth) < 0.35 * rmse(off.poses, truth)  # measured 0.12


def test_gps_misuse_is_refused():
    rng = np.random.default_rng(4)
    truth = random_trajectory(30, rng)
    graph = graph_from_trajectory(truth, rng)
    one = GpsMeasurements.from_fixes([3], [[0.0, 0.0]], 1.0)
    with pytest.raises(InputError, match="two or more keyframes"):
        solve(graph, gps=one)
    two = GpsMeasurements.from_fixes([3, 40], [[0.0, 0.0], [5, 5]], 1.0)
    with pytest.raises(InputError, match=r"fix 1 refers to keyframe index 40, beyond the graph"):
        solve(graph, gps=two)
    with pytest.raises(InputError, match=r"fix 0 is attached to keyframe index -2: .* start at 0"):
        GpsMeasurements.from_fixes([-2, 4], [[0.0, 0.0], [5, 5]], 1.0)
    with pytest.raises(InputError, match="positive"):
        GpsMeasurements.from_fixes([3], [[0.0, 0.0]], 0.0)


def test_both_kinds_of_triangles_can_be_switched_off():
    rng = np.random.default_rng(5)
    gps = GpsMeasurements.from_fixes(np.arange(50), rng.uniform(0, 300, (50, 2)), 2.0)
    assert len(gps_triangles(gps, GpsOptions(consecutive=False, wide=False))) == 0
    kinds = set(gps_triangles(gps).kind.tolist())
    assert kinds == {3, 4}


def test_multipath_fixes_are_gated_out_and_reported():
    rng = np.random.default_rng(6)
    truth = loop_1km()
    graph = drifting_odometry(truth, rng, scale=1.01, heading_bias_rad=3e-4)
    gps = fixes(truth, rng, every=5, sigma_m=3.0)
    spoiled = gps.enu_m.copy()
    bad = np.array([7, 30, 40, 41, 55, 77, 80, 95])
    spoiled[bad] += rng.choice([-1, 1], size=(len(bad), 2)) * 40.0  # multipath, claimed 3 m
    spoiled_gps = GpsMeasurements(gps.keyframe, spoiled, gps.sigma_m)
    clean = solve(graph, gps=gps)
    gated = solve(graph, gps=spoiled_gps)
    ungated = solve(graph, gps=spoiled_gps, gps_options=GpsOptions(gate_chi2=None))
    assert set(np.flatnonzero(gated.gps_rejected)) >= set(bad.tolist())
    assert gated.gps_rejected.sum() <= len(bad) + 2
    assert rmse(gated.poses, truth) < 1.1 * rmse(clean.poses, truth)
    assert rmse(ungated.poses, truth) > rmse(gated.poses, truth)


def test_gps_linear_stage_is_maximum_likelihood_and_cancelling_errors_need_long_run_covariances():
    """A 1 km chain whose step errors are differences of per-keyframe errors (registration
    against a shared map) plus a small random walk, fixes of σ 2 m every 2nd keyframe.
    (1) The linear stage with GPS (chordal headings, the joint correction, positions) equals
    Gauss-Newton with the same fixes. (2) Steps told their own per-step variance claim far
    more drift than the chain has, so the fixes bend it; told the long-run variance
    (`frontends.uncertainty.long_run_ratio` of the errors), they are bent much less."""
    from frontends.uncertainty import long_run_ratio

    truth = loop_1km()
    n = len(truth)
    sigma = np.array([0.01, 0.01, 1e-3])
    bent = {"per-step": [], "long-run": []}
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        a = rng.normal(size=(n, 3)) * sigma
        errors = a[1:] - a[:-1] + rng.normal(size=(n - 1, 3)) * 0.1 * sigma
        measured = compose_batch(between_batch(truth[:-1], truth[1:]), errors)
        per_step = np.mean(errors**2, axis=0)
        gps = fixes(truth, rng, every=2, sigma_m=2.0)
        for name, variance in (
            ("per-step", per_step),
            ("long-run", per_step * long_run_ratio(errors)),
        ):
            info = np.broadcast_to(np.diag(1.0 / variance), (n - 1, 3, 3)).copy()
            graph = PoseGraph.from_edges(
                np.arange(n), np.arange(n - 1), np.arange(1, n), measured, information=info
            )
            linear = solve(graph, refine="linear", gps=gps).poses
            polished = solve(graph, refine="gauss-newton", gps=gps).poses
            # measured: equal to 1e-4 m (before the joint correction up to 1.5x apart on campus)
            assert rmse(linear, polished) < 1e-3, (seed, name)
            bent[name].append(rmse_aligned(linear, truth))
    ratio = np.array(bent["long-run"]) / np.array(bent["per-step"])
    # measured 0.26, 0.53, 0.72 (aligned RMSE with GPS, long-run over per-step covariances)
    assert ratio.mean() < 0.8 and ratio.max() < 1.0, ratio
