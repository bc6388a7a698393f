"""The recorded-log odometry's polish (a Huber kernel at its residuals' own scale, residuals
to the map's local line fit) against the fixed 5 cm kernel to the nearest map point, per
step against the reference: on a real log's first scans and on a synthetic log whose
reference is exact (docs/decisions.md, "The polish at its own noise")."""

from __future__ import annotations

import numpy as np
from carmen_synthetic import route, write_corrected_log
from shared_data import DATA_DIR

from frontends.carmen import read_carmen_log
from frontends.scan_registrar import odometry_over_log
from frontends.sensor_profile import config_for_log
from linslam.se2 import between_batch

#: the polish as it was before: a fixed 5 cm Huber kernel, residuals to the nearest map point
FIXED_KERNEL = {"odometry": {"line_huber_m": 0.05, "line_anchor": "nearest"}}


def _step_heading_deg(log, overrides, scans=None) -> np.ndarray:
    config, _ = config_for_log(log, overrides)
    track = odometry_over_log(log, config.odometry, scans=scans)
    reference = log.truth_at_scans()[: len(track.poses)]
    error = between_batch(
        between_batch(reference[:-1], reference[1:]),
        between_batch(track.poses[:-1], track.poses[1:]),
    )
    return np.degrees(np.abs(error[:, 2]))


def test_polish_at_its_own_noise_scale_on_a_real_log():
    path = DATA_DIR / "carmen" / "aces-corrected.log.gz"
    assert path.exists(), f"{path} is absent: put ../shared/data beside the clone"
    log = read_carmen_log(path)
    adaptive = _step_heading_deg(log, None, scans=150)
    fixed = _step_heading_deg(log, FIXED_KERNEL, scans=150)
    # measured (aces, first 150 scans): median 0.213° against 0.270° with the fixed kernel;
    # the reference's own per-step jitter (~0.2-0.3°) is in both
    assert np.median(adaptive) < 0.92 * np.median(fixed)
    assert np.median(adaptive) < 0.25


def test_polish_at_its_own_noise_scale_with_an_exact_reference(tmp_path):
    # 180 beams, 1 cm Gaussian range noise, the reference exact: what is left is the
    # odometry's own error
    synthetic = write_corrected_log(tmp_path / "noisy.log", route(120), range_noise_m=0.01, seed=0)
    log = read_carmen_log(synthetic.path)
    adaptive = _step_heading_deg(log, None)
    fixed = _step_heading_deg(log, FIXED_KERNEL)
    # measured: median 0.0132° / p95 0.0485° against 0.0146° / 0.0684° (seed 1: 0.0147 /
    # 0.0742 against 0.0159 / 0.1130): twenty times below the real logs' per-step error
    assert np.percentile(adaptive, 95) < 0.85 * np.percentile(fixed, 95)
    assert np.median(adaptive) < 0.04


def test_the_configs_huber_default_is_the_polishs():
    # `KissOdometry` recognises the default kernel by value (the closures' yardstick):
    # the two defaults are one number, kept apart only so the config imports no scipy
    from frontends.config import OdometryConfig
    from frontends.point_to_line import DEFAULT_HUBER_M

    assert OdometryConfig().line_huber_m == DEFAULT_HUBER_M
