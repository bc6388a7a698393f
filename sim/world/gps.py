"""A GPS receiver: noisy fixes of the true position, as WGS84 latitude/longitude.

The world frame is ENU at `gps_origin` (x east, y north, z up), so a true position converts
to geodetic coordinates with `pymap3d.enu2geodetic`. Each fix gets independent Gaussian
noise per horizontal axis (`sigma_m`) and vertically (`sigma_vertical_m`); a multipath
outlier adds, with `multipath_probability`, an offset of `multipath_magnitude_m` in a random
horizontal direction while the fix still reports the nominal sigma (that is what makes it an
outlier). No fix is produced inside an outage window or zone. Noise is drawn for every
scheduled fix, so adding an outage never changes the other fixes of a seed.
"""

from __future__ import annotations

import numpy as np
import pymap3d
from numpy.typing import NDArray

from sim.world.config import GpsConfig, GpsOrigin
from sim.world.events import GpsFix


def enu_to_geodetic(
    east_m: NDArray[np.float64],
    north_m: NDArray[np.float64],
    up_m: NDArray[np.float64],
    origin: GpsOrigin,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Latitude (deg), longitude (deg) and altitude (m) of ENU points around `origin`."""
    return pymap3d.enu2geodetic(east_m, north_m, up_m, origin.lat_deg, origin.lon_deg, origin.alt_m)


def geodetic_to_enu(
    lat_deg: NDArray[np.float64],
    lon_deg: NDArray[np.float64],
    alt_m: NDArray[np.float64],
    origin: GpsOrigin,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """East, north, up (m) of geodetic points in the ENU frame at `origin`."""
    return pymap3d.geodetic2enu(
        lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m
    )


def in_outage(
    config: GpsConfig, t_s: NDArray[np.float64], xy_m: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """Which samples (times (N,), positions (N, 2)) fall in an outage window or zone."""
    outage = np.zeros(len(t_s), dtype=bool)
    for window in config.outage_windows:
        outage |= (t_s >= window.start_s) & (t_s < window.end_s)
    for zone in config.outage_zones:
        outage |= np.hypot(*(xy_m - np.asarray(zone.center)).T) <= zone.radius_m
    return outage


def simulate_fixes(
    config: GpsConfig,
    origin: GpsOrigin,
    t_s: NDArray[np.float64],
    true_xy_m: NDArray[np.float64],
    rng: np.random.Generator,
) -> list[GpsFix]:
    """The fixes at the scheduled times t_s (N,) of true positions (N, 2), outages removed."""
    n = len(t_s)
    noise = rng.normal(0.0, config.sigma_m, (n, 2))
    vertical = rng.normal(0.0, config.sigma_vertical_m, n)
    is_outlier = rng.random(n) < config.multipath_probability
    direction = rng.uniform(-np.pi, np.pi, n)
    noise[is_outlier] += config.multipath_magnitude_m * np.column_stack(
        [np.cos(direction[is_outlier]), np.sin(direction[is_outlier])]
    )
    measured = true_xy_m + noise
    lat, lon, alt = enu_to_geodetic(measured[:, 0], measured[:, 1], vertical, origin)
    keep = ~in_outage(config, t_s, true_xy_m)
    return [
        GpsFix(float(t_s[i]), float(lat[i]), float(lon[i]), float(alt[i]), config.sigma_m)
        for i in np.flatnonzero(keep)
    ]
