"""What the test assumes before it looks at paths: prior outlier probabilities by variance
band (§5), and the noise scale that calibrates the file's covariances to the data."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def variance_thresholds(variance_m2: ArrayLike) -> tuple[float, float]:
    """The default band limits: the terciles of the given variances (m²)."""
    v = np.asarray(variance_m2, dtype=np.float64)
    if len(v) == 0:
        return (math.inf, math.inf)
    t1, t2 = np.percentile(v, [100.0 / 3.0, 200.0 / 3.0])
    return (float(t1), float(t2))


def prior_outlier_probability(
    variance_m2: ArrayLike,
    thresholds_m2: tuple[float, float],
    probabilities: tuple[float, float, float] = (0.1, 0.2, 0.3),
) -> NDArray[np.float64]:
    """§5's prior outlier probability by variance band.

    `p[0]` when `σ² <= t1`, `p[1]` when `t1 < σ² <= t2`, else `p[2]` (the seed writes strict
    `<`; `<=` keeps a graph of equal variances, e.g. city10000, in the lowest band).
    """
    v = np.asarray(variance_m2, dtype=np.float64)
    band = (v > thresholds_m2[0]).astype(np.intp) + (v > thresholds_m2[1])
    return np.asarray(probabilities, dtype=np.float64)[band]


_CHI2_3DOF_MEDIAN = 2.365974  # scipy.stats.chi2(3).median()


def calibrate_noise_scale(chi2_values: ArrayLike, min_pairs: int = 50) -> float:
    """The factor that makes the file's covariances match the data: the median χ² of
    constraints against their alternative paths over the χ²(3) median.

    Real data sets are often far off (intel: the optimum's χ² is 45 over 2352 degrees of
    freedom; constraints agree with their alternatives at a median χ² of 0.008). The median
    is robust to outliers as long as most pairs are inliers. Clipped to [1e-6, 1e6]; 1 when
    there are fewer than `min_pairs` values to calibrate on.
    """
    values = np.asarray(chi2_values, dtype=np.float64)
    if len(values) < min_pairs:
        return 1.0
    return float(np.clip(np.median(values) / _CHI2_3DOF_MEDIAN, 1e-6, 1e6))
