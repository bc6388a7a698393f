"""The front-end on the simulated office loop: odometry drift, keyframes, loop closures,
noise calibration and the back-end protocol."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from frontends.config import FalseLoopConfig, FrontEndConfig
from frontends.offline import evaluate_log, interpolate_poses, sensor_log_from_events
from frontends.pipeline import OdometryOnlyBackEnd
from frontends.uncertainty import (
    calibrate_closure_noise,
    calibrate_odometry_noise,
    odometry_errors,
)
from linslam.formats import read_g2o, write_g2o
from linslam.graph import EdgeKind
from linslam.se2 import SE2, between_batch
from sim.world.config import load_world
from sim.world.simulation import Simulation

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


OFFICE = load_world(WORLDS / "office.yaml")
#: the front-end's ranges are the lidar's (as `linslam run` sets them)
CONFIG = FrontEndConfig().for_sensor(OFFICE.lidar.min_range_m, OFFICE.lidar.max_range_m)


@pytest.fixture(scope="module")
def office_log():
    with Simulation(OFFICE, route="loop", seed=0) as sim:
        return sensor_log_from_events(sim.run())


@pytest.fixture(scope="module")
def backend():
    return OdometryOnlyBackEnd()


@pytest.fixture(scope="module")
def office(office_log, backend):
    return evaluate_log(office_log, CONFIG, backend=backend)


@pytest.fixture(scope="module")
def truth_keyframes(office_log, office):
    return interpolate_poses(
        office_log.truth_times_s, office_log.truth_poses, office.frontend.keyframe_times_s
    )


def test_office_odometry_drifts_under_1pct_of_distance_and_1deg_per_100m(office):
    m = office.metrics
    assert m["distance_travelled_m"] > 50.0
    assert m["odometry_drift_pct"] <= 1.0
    assert m["odometry_heading_drift_deg_per_100m"] <= 1.0
    # it drifts (the 12 m lidar's map forgets what it left), at worst half a percent
    assert m["odometry_max_translation_error_m"] < 0.005 * m["distance_travelled_m"]


def test_office_loop_closures_have_no_false_accepts_and_close_half_the_revisits(office):
    loops = office.metrics["loops"]
    assert loops["true_revisits"] >= 20
    assert loops["false_accepted"] == 0
    assert loops["accepted"] == loops["true_accepted"] > 0
    assert loops["closed_revisits"] >= 0.5 * loops["true_revisits"]


def test_office_in_place_rotations_give_coincident_keyframes(office):
    """The 360° and 180° turns on the spot make keyframes with near-zero translation (§2.3)."""
    steps = np.array([o.T_ik.as_array() for o in office.frontend.odometry_constraints])
    sigma_xy = np.sqrt([o.covariance[0, 0] for o in office.frontend.odometry_constraints])
    coincident = (np.hypot(steps[:, 0], steps[:, 1]) < 3 * sigma_xy) & (
        np.abs(steps[:, 2]) > math.radians(10.0)
    )
    # 540° of turning in place at 15° per keyframe: about 36 such keyframes
    assert coincident.sum() >= 30


def test_office_noise_model_defaults_agree_with_ground_truth(office, truth_keyframes):
    frontend = office.frontend
    steps, errors = odometry_errors(frontend.keyframe_odometry_poses, truth_keyframes)
    covariances = [o.covariance for o in frontend.odometry_constraints]
    np.testing.assert_allclose(steps, [o.T_ik.as_array() for o in frontend.odometry_constraints])
    nees = np.mean(
        [e @ np.linalg.solve(c, e) / 3 for e, c in zip(errors, covariances, strict=True)]
    )
    assert 0.5 < nees < 2.0
    fitted = calibrate_odometry_noise(frontend.keyframe_odometry_poses, truth_keyframes)
    assert fitted.nees == pytest.approx(1.0, abs=0.25)
    # the defaults are this fit, rounded: a refit lands within a factor of two of them
    defaults = frontend.config.uncertainty
    assert 0.5 < fitted.config.var_xy_per_m / defaults.var_xy_per_m < 2.0


def test_office_loop_closure_covariance_matches_its_errors(office, truth_keyframes):
    """Each closure's covariance comes from its own registration (point-to-line information,
    scaled by the factor calibrated on the office loop and tour): consistent on average, and
    it tells good closures from poor ones (the worse half by claimed σ errs more)."""
    closures = office.frontend.closures
    true = between_batch(
        truth_keyframes[[c.i for c in closures]], truth_keyframes[[c.k for c in closures]]
    )
    errors = between_batch(true, np.array([c.T_ik.as_array() for c in closures]))
    covariances = np.array([c.covariance for c in closures])
    nees = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(covariances), errors) / 3
    assert 0.6 < nees.mean() < 1.6
    sigma = np.sqrt(covariances[:, 0, 0] + covariances[:, 1, 1])
    error = np.hypot(errors[:, 0], errors[:, 1])
    poor = sigma > np.median(sigma)
    assert np.sqrt(np.mean(error[poor] ** 2)) > np.sqrt(np.mean(error[~poor] ** 2))


def test_office_loop_closure_scale_refits_near_the_default(office, truth_keyframes):
    """The default `covariance_scale` is a maximum-likelihood fit against ground truth: a refit
    on this run lands within a factor of two of it, consistent (NEES ≈ 1), and the
    registration's own covariance (`σ_r² H⁻¹`, scale 1) is several times overconfident."""
    accepted = [
        v
        for v in office.frontend.candidates
        if v.accepted and v.registration_covariance is not None
    ]
    # the others did not converge point-to-line and keep the fixed σ (`sigma_xy_m`)
    assert len(accepted) >= 0.8 * sum(v.accepted for v in office.frontend.candidates)
    true = between_batch(
        truth_keyframes[[v.i for v in accepted]], truth_keyframes[[v.k for v in accepted]]
    )
    errors = between_batch(true, np.array([v.T_ik.as_array() for v in accepted]))
    raw = np.array([v.registration_covariance for v in accepted])
    fit = calibrate_closure_noise(errors, raw)
    assert fit.nees == pytest.approx(1.0, abs=0.2)
    default = office.frontend.config.loop_closure.covariance_scale
    assert 0.5 < fit.scale / default < 2.0
    raw_nees = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(raw), errors).mean() / 3
    assert raw_nees > 4.0


def test_office_graph_has_every_keyframe_and_constraint_and_round_trips_g2o(office, tmp_path):
    frontend = office.frontend
    graph = frontend.pose_graph()
    n = len(frontend.keyframes)
    assert graph.num_nodes == n
    odometry = graph.kind == EdgeKind.ODOMETRY
    assert odometry.sum() == n - 1
    assert (graph.kind == EdgeKind.LOOP).sum() == len(frontend.closures) > 0
    np.testing.assert_array_equal(graph.edge_k[odometry] - graph.edge_i[odometry], 1)
    write_g2o(tmp_path / "office.g2o", graph)
    again = read_g2o(tmp_path / "office.g2o")
    np.testing.assert_allclose(again.T_ik, graph.T_ik)
    np.testing.assert_allclose(again.information, graph.information)


class _ScaledBackEnd(OdometryOnlyBackEnd):
    """Claims the robot went three times as far as it did: a back-end's wrong estimate."""

    def add_keyframe(self, T_prev_new: SE2, covariance: np.ndarray) -> int:
        return super().add_keyframe(
            SE2(3 * T_prev_new.x, 3 * T_prev_new.y, T_prev_new.theta), covariance
        )


def test_loop_candidates_come_from_the_backends_estimate_not_ground_truth(office_log, office):
    """With an estimate three times too large the true places are no longer near each other:
    candidates change, and every one sent still has to pass verification."""
    scaled = evaluate_log(office_log, CONFIG, backend=_ScaledBackEnd())
    pairs = {(v.i, v.k) for v in office.frontend.candidates}
    scaled_pairs = {(v.i, v.k) for v in scaled.frontend.candidates}
    assert scaled_pairs != pairs
    assert scaled.metrics["loops"]["false_accepted"] == 0


def test_frontend_sends_keyframes_and_closures_to_the_backend(office, backend):
    """The back-end's chain of the keyframes' relative poses is the odometry itself."""
    difference = between_batch(backend.estimate(), office.frontend.keyframe_odometry_poses)
    np.testing.assert_allclose(difference, 0.0, atol=1e-9)
    assert len(backend.constraints) == len(office.frontend.closures)
    assert all(kind == EdgeKind.LOOP for *_, kind in backend.constraints)


def test_false_closure_injection_is_labelled_false_against_ground_truth(office_log):
    config = CONFIG.model_copy(update={"false_loops": FalseLoopConfig(fraction=0.3, seed=4)})
    result = evaluate_log(office_log, config)
    injected = [r for r in result.loop_rows if r["source"].startswith("injected")]
    accepted = result.metrics["loops"]["accepted"]
    assert 0.15 * accepted < len(injected) < 0.45 * accepted
    assert all(r["true"] == 0 for r in injected)
    assert {r["source"] for r in injected} == {"injected_corrupt", "injected_add"}
    # the verified closures are still there, still labelled true
    assert result.metrics["loops"]["false_accepted"] == 0


def test_process_scan_refuses_time_going_backwards_and_mismatched_beams(office_log):
    from frontends.pipeline import FrontEnd
    from linslam.errors import InputError

    frontend = FrontEnd(CONFIG, OdometryOnlyBackEnd())
    ranges, angles = office_log.ranges_m, office_log.angles_rad
    frontend.process_scan(1.0, ranges[0], angles)
    with pytest.raises(InputError, match="not after"):
        frontend.process_scan(1.0, ranges[1], angles)
    with pytest.raises(InputError, match="ranges"):
        frontend.process_scan(2.0, ranges[1][:100], angles)
