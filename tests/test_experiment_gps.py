"""End to end with GPS: `run_experiment` on the campus world's short route, with GPS in the
back-end and without (headless, fixed seed). A file of its own, so that `make test`'s
workers share the simulated runs evenly (each file's fixtures run in one worker)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.harness.evaluation import compute_metrics
from sim.harness.loop import simulate_and_estimate
from sim.harness.run_data import ExperimentConfig

CAMPUS = str(Path(__file__).resolve().parents[1] / "worlds" / "campus.yaml")


def _run(config: ExperimentConfig):
    return simulate_and_estimate(config, progress=False, threads=1)


@pytest.fixture(scope="module")
def campus_gps():
    # with the baselines: GTSAM LM and iSAM2 with the same GPS factors are the references
    return compute_metrics(_run(ExperimentConfig(CAMPUS, route="short")))


@pytest.fixture(scope="module")
def campus_gps_auxiliary():
    # the online auxiliary-pose model (opt-in: `uncertainty.odometry_model: auto`)
    data = simulate_and_estimate(
        ExperimentConfig(CAMPUS, route="short"),
        progress=False,
        threads=1,
        overrides={"uncertainty": {"odometry_model": "auto"}},
    )
    assert data.extra["backend"]["odometry_model"] == "auxiliary"
    return compute_metrics(data)


@pytest.fixture(scope="module")
def campus_no_gps():
    return compute_metrics(
        _run(ExperimentConfig(CAMPUS, route="short", gps=False, baselines=False))
    )


def test_campus_with_gps_is_in_enu_within_the_gps_sigma(campus_gps):
    m = campus_gps
    assert m["gps_fixes"]["used"] is True
    assert m["gps_fixes"]["keyframes_with_fix"] >= 50  # measured 93
    # measured 0.446 m in ENU with fixes of σ 2 m: well inside one σ
    assert m["ate_enu_m"]["linslam"] <= 0.5 * m["gps_sigma_m"]
    # the fixes do not bend the map: centimetres after alignment (measured 0.0183 m)
    assert m["ate_m"]["linslam"] < 0.05


def test_campus_with_gps_is_the_maximum_likelihood_estimate_of_gtsam_with_the_same_fixes(
    campus_gps,
):
    m = campus_gps
    ate, enu = m["ate_m"], m["ate_enu_m"]
    for method in ("gtsam_lm_gps", "isam2_gps", "linslam_gauss_newton"):
        assert enu[method] <= m["gps_sigma_m"]  # in ENU
    # the bounds; measured 1.00x and 1.00x on this run
    assert ate["linslam"] <= 1.2 * ate["gtsam_lm_gps"]
    assert enu["linslam"] <= 1.1 * enu["gtsam_lm_gps"]
    assert m["gps_fixes"]["in_gps_baselines"].startswith("the fixes the linear stage's gate")
    assert (
        "isam2_gps" in m["backend_latency_ms"]
        and "linslam_over_isam2_gps" in m["backend_latency_ms"]
    )


def test_the_gps_switch_changes_every_stage(campus_gps, campus_no_gps):
    """GPS on: the seed takes the §4.2 triangles and aligns to the fixes, the refinement
    stages the fixes as priors; each stage's output is then in ENU, and off it is not."""
    on, off = campus_gps, campus_no_gps
    assert on["gps_fixes"]["triangles"] > 0
    # the seed's own error is metres (its similarity relaxation shrinks the map), so GPS
    # moves it less than the refinement stages, which it puts within the GPS σ
    assert off["ate_enu_m"]["linslam_seed"] > on["ate_enu_m"]["linslam_seed"]
    for stage in ("linslam_linear", "linslam_gauss_newton"):
        assert off["ate_enu_m"][stage] > 5.0 * on["ate_enu_m"][stage], stage


def test_campus_without_gps_is_not_georeferenced(campus_gps, campus_no_gps):
    m = campus_no_gps
    assert m["gps_fixes"]["used"] is False and m["gps_fixes"]["given_to_backend"] == 0
    # the back-end's output is in its first keyframe's frame, 28 m from the ENU origin
    # (measured 28.45 m against 0.446 m with GPS: 64x)
    assert m["ate_enu_m"]["linslam"] > 20.0 * campus_gps["ate_enu_m"]["linslam"]
    assert m["ate_enu_m"]["linslam"] > 5.0 * m["gps_sigma_m"]
    # fitted to the same fixes afterwards, it is georeferenced as well as with GPS inside
    # (measured 0.378 m, σ 2 m)
    assert m["ate_georeferenced_m"]["linslam"] <= 0.6 * m["gps_sigma_m"]


def test_the_auxiliary_model_keeps_local_accuracy_with_gps(campus_gps, campus_no_gps):
    """`linslam_auxiliary` (the linear stage with an auxiliary pose per keyframe,
    `linslam.auxiliary`) is GTSAM LM's answer on the same graph, and GPS does not cost it
    local accuracy (issue 13's 1.1x)."""
    ate, enu = campus_gps["ate_m"], campus_gps["ate_enu_m"]
    # measured 0.0175 against 0.0175 m aligned, 0.447 against 0.446 m in ENU
    assert ate["linslam_auxiliary"] <= 1.2 * ate["gtsam_lm_gps_auxiliary"]
    assert enu["linslam_auxiliary"] <= 1.1 * enu["gtsam_lm_gps_auxiliary"]
    # measured 0.0175 m with GPS and without (1.00x)
    assert ate["linslam_auxiliary"] <= 1.1 * campus_no_gps["ate_m"]["linslam_auxiliary"]


def test_gps_does_not_cost_the_online_estimate_local_accuracy(campus_gps_auxiliary, campus_no_gps):
    """With `uncertainty.odometry_model: auto` and GPS the online back-end runs the
    auxiliary-pose model (`linslam.online.auxiliary`): GPS must not cost `linslam` local
    accuracy (issue 13's 1.1x), and it stays GTSAM LM + GPS's answer (1.2x aligned, 1.1x
    ENU)."""
    campus_gps = campus_gps_auxiliary
    on, off = campus_gps["ate_m"]["linslam"], campus_no_gps["ate_m"]["linslam"]
    # measured 0.0179 m with GPS against 0.0187 without (0.96x; `linslam run`, seed 0)
    assert on <= 1.1 * off
    assert on <= 1.2 * campus_gps["ate_m"]["gtsam_lm_gps"]  # measured 0.98x
    assert campus_gps["ate_enu_m"]["linslam"] <= 1.1 * campus_gps["ate_enu_m"]["gtsam_lm_gps"]
