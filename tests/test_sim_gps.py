"""GPS: exact ENU <-> geodetic round trip, noise of the configured sigma, outages, multipath."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.world.config import GpsConfig, GpsOrigin
from sim.world.gps import enu_to_geodetic, geodetic_to_enu, in_outage, simulate_fixes

ORIGIN = GpsOrigin(lat_deg=47.3769, lon_deg=8.5417, alt_m=408.0)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-5000, 5000),
    st.floats(-5000, 5000),
    st.floats(-50, 50),
    st.floats(-80, 80),
    st.floats(-179, 179),
)
def test_enu_to_geodetic_and_back_is_below_a_millimetre(east, north, up, lat0, lon0):
    origin = GpsOrigin(lat_deg=lat0, lon_deg=lon0, alt_m=100.0)
    lat, lon, alt = enu_to_geodetic(east, north, up, origin)
    back = np.array(geodetic_to_enu(lat, lon, alt, origin))
    assert np.max(np.abs(back - [east, north, up])) < 1e-3


def _fixes_enu(fixes) -> np.ndarray:
    lat = np.array([f.lat_deg for f in fixes])
    lon = np.array([f.lon_deg for f in fixes])
    alt = np.array([f.alt_m for f in fixes])
    return np.column_stack(geodetic_to_enu(lat, lon, alt, ORIGIN))


def test_fixes_scatter_with_the_configured_sigma_around_the_truth():
    config = GpsConfig(enabled=True, sigma_m=2.5, sigma_vertical_m=4.0)
    n = 4000
    truth = np.tile([120.0, -40.0], (n, 1))
    fixes = simulate_fixes(
        config, ORIGIN, np.arange(n, dtype=float), truth, np.random.default_rng(3)
    )
    assert len(fixes) == n and all(f.sigma_m == 2.5 for f in fixes)
    errors = _fixes_enu(fixes) - [120.0, -40.0, 0.0]
    assert errors[:, :2].std(axis=0) == pytest.approx([2.5, 2.5], rel=0.05)
    assert np.abs(errors[:, :2].mean(axis=0)).max() < 0.15
    assert errors[:, 2].std() == pytest.approx(4.0, rel=0.05)
    assert abs(np.corrcoef(errors[:, 0], errors[:, 1])[0, 1]) < 0.05


def test_outage_windows_and_zones_drop_fixes_without_changing_the_others():
    t = np.arange(100, dtype=float)
    xy = np.column_stack([t, np.zeros(100)])  # driving east at 1 m/s
    plain = GpsConfig(enabled=True)
    outages = GpsConfig(
        enabled=True,
        outage_windows=[{"start_s": 10, "end_s": 20}],
        outage_zones=[{"center": [60.0, 0.0], "radius_m": 5.0}],
    )
    expected_out = ((t >= 10) & (t < 20)) | (np.abs(t - 60) <= 5)
    assert np.array_equal(in_outage(outages, t, xy), expected_out)
    all_fixes = simulate_fixes(plain, ORIGIN, t, xy, np.random.default_rng(1))
    kept = simulate_fixes(outages, ORIGIN, t, xy, np.random.default_rng(1))
    assert [f.t_s for f in kept] == list(t[~expected_out])
    assert kept == [f for f in all_fixes if not expected_out[int(f.t_s)]]


def test_multipath_outliers_come_at_their_rate_and_magnitude():
    config = GpsConfig(
        enabled=True, sigma_m=0.01, multipath_probability=0.1, multipath_magnitude_m=15
    )
    n = 3000
    fixes = simulate_fixes(
        config, ORIGIN, np.arange(n, dtype=float), np.zeros((n, 2)), np.random.default_rng(5)
    )
    offsets = np.hypot(*_fixes_enu(fixes)[:, :2].T)
    outliers = offsets > 1.0
    assert outliers.mean() == pytest.approx(0.1, abs=0.015)
    assert np.allclose(offsets[outliers], 15.0, atol=0.05)
