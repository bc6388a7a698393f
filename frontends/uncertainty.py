"""The uncertainty of a relative pose between consecutive keyframes.

Model (a random walk, the usual odometry model): for a step of length `d` (m) and turn
`|Δθ|` (rad),

    σ²_x = σ²_y = var_xy_per_m · d + var_xy_floor
    σ²_θ       = var_theta_per_m · d + var_theta_per_rad · |Δθ| + var_theta_floor

in the frame of the earlier keyframe. Where the scan geometry is degenerate (a corridor), the
translation variance along the weak direction is divided by the scan's confidence, so the
back-end is told that direction is not observed. The coefficients are fitted against ground
truth in the simulator by non-negative least squares on the squared errors
(`calibrate_odometry_noise`); `OdometryCalibration.nees` checks the fit (≈ 1 when the model
is consistent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import nnls

from frontends.config import UncertaintyConfig
from linslam.errors import InputError
from linslam.se2 import between_batch, rotate_batch


class OdometryNoiseModel:
    """Covariances of keyframe-to-keyframe odometry from `UncertaintyConfig`."""

    def __init__(self, config: UncertaintyConfig, degenerate_confidence: float = 0.05):
        self.config = config
        self.degenerate_confidence = degenerate_confidence

    def covariance(
        self,
        T_prev_new: NDArray[np.float64],
        confidence: float = 1.0,
        weak_direction_new: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """3x3 covariance of `T_prev_new` = `[x, y, θ]`.

        `confidence` and `weak_direction_new` (unit 2-vector in the new keyframe's frame)
        come from `frontends.odometry.scan_confidence`.
        """
        c = self.config
        x, y, theta = np.asarray(T_prev_new, dtype=np.float64).reshape(3)
        d = float(np.hypot(x, y))
        var_xy = c.var_xy_per_m * d + c.var_xy_floor_m2
        var_theta = (
            c.var_theta_per_m * d + c.var_theta_per_rad * abs(theta) + c.var_theta_floor_rad2
        )
        cov = np.diag([var_xy, var_xy, var_theta])
        if weak_direction_new is not None and confidence < self.degenerate_confidence:
            inflation = min(1.0 / max(confidence, 1e-12), c.max_inflation)
            # the weak direction expressed in the previous keyframe's frame
            u = rotate_batch(np.array(theta), np.asarray(weak_direction_new, dtype=np.float64))
            u = u / np.linalg.norm(u)
            cov[:2, :2] += (inflation - 1.0) * var_xy * np.outer(u, u)
        return cov


@dataclass(frozen=True)
class OdometryCalibration:
    """A fitted noise model and how well it explains the errors it was fitted on."""

    config: UncertaintyConfig
    steps: int
    rms_xy_error_m: float
    rms_theta_error_rad: float
    nees: float  # mean of eᵀ Σ⁻¹ e / 3 over the steps; ≈ 1 when consistent


def odometry_errors(
    T_w_odom: NDArray[np.float64], T_w_true: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Relative steps of the odometry and their errors against ground truth.

    Args:
        T_w_odom, T_w_true: `(N, 3)` keyframe poses (any two frames; only steps are used).
    Returns:
        `(N-1, 3)` odometry steps `T_prev_new` and `(N-1, 3)` errors `T_true⁻¹ T_odom`.
    """
    odom = np.asarray(T_w_odom, dtype=np.float64).reshape(-1, 3)
    true = np.asarray(T_w_true, dtype=np.float64).reshape(-1, 3)
    if odom.shape != true.shape or len(odom) < 2:
        raise InputError(
            f"calibration needs two equal trajectories of ≥ 2 keyframes, got {len(odom)} and "
            f"{len(true)}"
        )
    steps_odom = between_batch(odom[:-1], odom[1:])
    steps_true = between_batch(true[:-1], true[1:])
    return steps_odom, between_batch(steps_true, steps_odom)


def calibrate_odometry_noise(
    T_w_odom: NDArray[np.float64],
    T_w_true: NDArray[np.float64],
    base: UncertaintyConfig | None = None,
) -> OdometryCalibration:
    """Fit the noise model to keyframe odometry against ground truth (NNLS on squared errors).

    `base` gives the settings that are not fitted (degeneracy handling) and the floors'
    lower bounds.
    """
    base = base if base is not None else UncertaintyConfig()
    steps, errors = odometry_errors(T_w_odom, T_w_true)
    d = np.hypot(steps[:, 0], steps[:, 1])
    turn = np.abs(steps[:, 2])
    # E[ex² + ey²] = 2 (a d + b)
    e_xy2 = 0.5 * (errors[:, 0] ** 2 + errors[:, 1] ** 2)
    (a_xy, b_xy), _ = nnls(np.column_stack([d, np.ones_like(d)]), e_xy2)
    (a_td, a_tt, b_t), _ = nnls(np.column_stack([d, turn, np.ones_like(d)]), errors[:, 2] ** 2)
    fitted = base.model_copy(
        update={
            "var_xy_per_m": float(a_xy),
            "var_xy_floor_m2": float(max(b_xy, 1e-8)),
            "var_theta_per_m": float(a_td),
            "var_theta_per_rad": float(a_tt),
            "var_theta_floor_rad2": float(max(b_t, 1e-10)),
        }
    )
    model = OdometryNoiseModel(fitted)
    nees = np.mean(
        [
            e @ np.linalg.solve(model.covariance(s), e) / 3.0
            for s, e in zip(steps, errors, strict=True)
        ]
    )
    return OdometryCalibration(
        config=fitted,
        steps=len(steps),
        rms_xy_error_m=float(np.sqrt(np.mean(errors[:, 0] ** 2 + errors[:, 1] ** 2))),
        rms_theta_error_rad=float(np.sqrt(np.mean(errors[:, 2] ** 2))),
        nees=float(nees),
    )


@dataclass(frozen=True)
class ClosureCalibration:
    """A fitted loop-closure noise model `scale · C + diag(f_xy², f_xy², f_θ²)` (C: each
    closure's registration covariance `σ_r² H⁻¹`) and how well it explains the errors."""

    scale: float
    sigma_xy_floor_m: float
    sigma_theta_floor_rad: float
    closures: int
    nees: float  # mean of eᵀ Σ⁻¹ e / 3; ≈ 1 when consistent


def calibrate_closure_noise(
    errors: NDArray[np.float64], registration_covariances: NDArray[np.float64]
) -> ClosureCalibration:
    """Maximum-likelihood fit of the closure noise model to `(N, 3)` errors `T_true⁻¹ T_ik`
    (in keyframe k's frame) and their `(N, 3, 3)` registration covariances.

    Raises:
        InputError: fewer than 10 closures or mismatched shapes.
    """
    from scipy.optimize import minimize

    errors = np.asarray(errors, dtype=np.float64).reshape(-1, 3)
    covariances = np.asarray(registration_covariances, dtype=np.float64).reshape(-1, 3, 3)
    if len(errors) < 10 or len(errors) != len(covariances):
        raise InputError(
            f"closure calibration needs ≥ 10 errors with as many covariances, got "
            f"{len(errors)} and {len(covariances)}"
        )

    def model(log_params: NDArray[np.float64]) -> NDArray[np.float64]:
        scale, floor_xy, floor_theta = np.exp(log_params)
        return scale * covariances + np.diag([floor_xy, floor_xy, floor_theta])[None]

    def negative_log_likelihood(log_params: NDArray[np.float64]) -> float:
        sigma = model(log_params)
        _, log_det = np.linalg.slogdet(sigma)
        mahalanobis = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(sigma), errors)
        return float(np.sum(log_det + mahalanobis))

    start = np.log([1.0, 1e-4, 1e-6])
    fit = minimize(
        negative_log_likelihood,
        start,
        method="Nelder-Mead",
        options={"maxiter": 4000, "xatol": 1e-6, "fatol": 1e-6},
    )
    sigma = model(fit.x)
    nees = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(sigma), errors) / 3.0
    scale, floor_xy, floor_theta = np.exp(fit.x)
    return ClosureCalibration(
        scale=float(scale),
        sigma_xy_floor_m=float(np.sqrt(floor_xy)),
        sigma_theta_floor_rad=float(np.sqrt(floor_theta)),
        closures=len(errors),
        nees=float(nees.mean()),
    )
