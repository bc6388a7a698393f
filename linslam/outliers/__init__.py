"""Outlier rejection before constraints enter the linear system (§5)."""

from linslam.outliers.online import (
    OnlineOutlierFilter,
    OutlierOptions,
    OutlierReport,
    Verdict,
    VerdictChange,
    admitted_graph,
    calibrate_noise_scale,
    detect_outliers,
    evaluate_rejection,
    prior_outlier_probability,
    replay_online,
    variance_thresholds,
)

__all__ = [
    "OnlineOutlierFilter",
    "OutlierOptions",
    "OutlierReport",
    "Verdict",
    "VerdictChange",
    "admitted_graph",
    "calibrate_noise_scale",
    "detect_outliers",
    "evaluate_rejection",
    "prior_outlier_probability",
    "replay_online",
    "variance_thresholds",
]
