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

The model is the fallback only: how well a registration fixes a step depends on what the
scan sees (the heading on the lever arm, `σ_θ² ∝ σ_r² / Σ (p × n)²`: a wall at 50 m pins it
25x better than one at 2 m; the translation on the walls' directions), which no constant
knows. Wherever the two keyframes' scans register point-to-line onto each other, the step's
covariance comes from that registration (`RegistrationNoise`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import nnls

from frontends.config import UncertaintyConfig
from frontends.point_to_line import LineAlignment, LineMap, align_point_to_line
from linslam.auxiliary import AuxiliaryGraph, split_step_covariance, with_auxiliary_poses
from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph
from linslam.se2 import SE2, between_batch, rotate_batch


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
        weak_variance: float | None = None,
    ) -> NDArray[np.float64]:
        """3x3 covariance of `T_prev_new` = `[x, y, θ]`.

        `confidence` and `weak_direction_new` (unit 2-vector in the new keyframe's frame)
        come from `frontends.odometry.scan_confidence`. `weak_variance` (m²): the variance
        of the motion along the weak direction where it is known (the odometry took it from
        the wheel there); None: the model's, divided by the confidence.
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
            along = (inflation - 1.0) * var_xy if weak_variance is None else weak_variance - var_xy
            cov[:2, :2] += along * np.outer(u, u)
        return cov


#: keyframe steps over which the odometry's disagreement with the point-to-line fit is
#: averaged: ~15 m at 0.5 m keyframes, local enough to follow the scene, and enough samples
#: for a variance (an estimate from n samples is off by √(2/n) ≈ 26% at n = 30)
DISAGREEMENT_WINDOW = 30
#: steps needed before the disagreement's variance is used (the model until then)
DISAGREEMENT_WARMUP = 10
#: keyframe steps whose disagreements give the long-run ratio: ~500 m at 0.5 m keyframes, the
#: scale GPS fixes and closures act on (hundreds of steps), so that sums over
#: `LONG_RUN_SPAN` steps come from 10 disjoint stretches (relative error of the ratio
#: √(2/10) ≈ 45%, of its square root ≈ 22%); a shorter history uses shorter spans
LONG_RUN_WINDOW = 1000
#: the longest span the long-run ratio is measured over: as long as the window allows with 10
#: disjoint sums; the cancellation keeps growing with the span (campus: the truth's ratio
#: 0.13 / 0.05 / 0.06 per axis at 20 steps, 0.05 / 0.016 / 0.014 at 100)
LONG_RUN_SPAN = LONG_RUN_WINDOW // 10
#: smallest eigenvalue of a usable fit's information over its largest: 1e-9 leaves its
#: inverse six digits where double precision has sixteen (the rank test's 3ε leaves none)
_MIN_CONDITION = 1e-9


def step_fit(
    scan_new_xy: NDArray[np.float64], lines_prev: LineMap, T_prev_new: SE2
) -> LineAlignment:
    """The second registration of a keyframe step: the new keyframe's scan point-to-line onto
    the previous keyframe's, from the odometry's step (`RegistrationNoise`)."""
    return align_point_to_line(
        scan_new_xy,
        lines_prev,
        T_prev_new,
        iterations=20,
        # as the odometry's polish: finer steps change nothing next to mm residuals
        tolerance_m=1e-4,
        tolerance_rad=1e-5,
    )


class RegistrationNoise:
    """The covariance of a keyframe step from a second, finer registration of the same scans.

    The new keyframe's scan is registered point-to-line onto the previous keyframe's, from
    the odometry's step. That fit's own covariance `σ_r² H⁻¹` is what its residuals and the
    geometry say (heading pinned by the lever arm of what the scan sees, a corridor's axis
    free). KISS-ICP's step is coarser than the fit (point-to-point on voxels) by an amount
    that depends on the scene, so it is measured: over the last `DISAGREEMENT_WINDOW` steps,
    the odometry's disagreement `d` with the fit has `E[d²] = σ²_odometry + σ²_fit` per
    component (two independent errors), so `mean d²` bounds the odometry's variance from
    above, tightly where the fit is much finer (outdoors: 5 mm against KISS-ICP's 16 mm), and
    the fit's own `σ_r² H⁻¹` bounds it from below (the Cramér-Rao bound of any estimate of the
    step from these scans). The variance is the larger of the two. Subtracting the fit's
    claimed variance instead is not robust: where a fit aliases (a rack's repeating gaps) its
    claim is far from its error. Along a degenerate scan's weak direction neither
    registration observes the motion (the odometry took it from the wheel), so that
    direction's variance is the caller's `weak_variance`.

    Consecutive steps' errors are not independent: each keyframe's registration error
    against the shared local map enters its step and the next one with opposite signs (lag-1
    correlation -0.3 to -0.5 on the campus), so a sum of `K` steps drifts far less than `K`
    independent steps would, and a back-end that chains independent steps is told the
    odometry drifts many times more than it does (GPS then bends it). With `long_run`, each
    axis's variance is scaled by the long-run ratio `E[(Σ_K d)²] / (K E[d²])` of the
    disagreements (`long_run_ratio`: over the last `LONG_RUN_WINDOW` steps, spans of up to
    `LONG_RUN_SPAN`), which follows the odometry's own ratio where the fit is the finer of the
    two (as above): a chain of steps with these covariances claims the drift the sums of
    disagreements show; each single step then claims less than its own error. The model that
    is right both per step and over long spans keeps each step's variance and splits it into
    the map's drift and the keyframes' registration errors (`auxiliary_odometry`, from each
    step's `last_disagreement`).
    """

    def __init__(self, long_run: bool = False) -> None:
        self._squared: deque[NDArray[np.float64]] = deque(maxlen=DISAGREEMENT_WINDOW)
        self.long_run = long_run
        self._signed: deque[NDArray[np.float64]] = deque(maxlen=LONG_RUN_WINDOW)
        #: the last call's disagreement `d` (x, y, θ), None where the fit was not usable
        self.last_disagreement: NDArray[np.float64] | None = None
        #: the part of the last covariance that is a degenerate scan's weak direction (the
        #: wheel's variance: a random walk, independent of the neighbouring steps)
        self.last_weak_covariance = np.zeros((3, 3))

    def step_correlation(self) -> NDArray[np.float64] | None:
        """Per axis (x, y, θ) the lag-1 correlation of the odometry's disagreement with the
        fit over the window: where the fit is the finer (outdoors) it is the odometry's own
        error correlation, negative for registrations against a shared local map (a pose
        error relative to the map that the next step undoes). Clipped to ±0.5, the range of
        a moving average's lag-1 correlation (beyond it a chain's covariance would not be
        positive). None while warming up."""
        if len(self._signed) < DISAGREEMENT_WARMUP:
            return None
        d = np.array(self._signed)[-DISAGREEMENT_WINDOW:]
        d = d - d.mean(axis=0)
        variance = np.sum(d * d, axis=0)
        lagged = np.sum(d[1:] * d[:-1], axis=0)
        rho = np.divide(lagged, variance, out=np.zeros(3), where=variance > 0)
        return np.clip(rho, -0.5, 0.5)

    def covariance(
        self,
        scan_new_xy: NDArray[np.float64],
        lines_prev: LineMap | None,
        T_prev_new: NDArray[np.float64],
        weak_direction_new: NDArray[np.float64] | None = None,
        weak_variance: float | None = None,
        fit: LineAlignment | None = None,
    ) -> NDArray[np.float64] | None:
        """3x3 covariance of the odometry step `T_prev_new` (in the new keyframe's frame,
        as g2o's error is), None while warming up or where the fit is not usable (too few
        matches, rank-deficient). `weak_direction_new`: the unit weak direction (new
        keyframe's frame) of a degenerate step, None otherwise. `fit`: `step_fit` of these
        arguments where it was already computed (`frontends.scan_registrar`: in the
        odometry's process), None: computed here."""
        self.last_disagreement = None
        self.last_weak_covariance = np.zeros((3, 3))
        step = SE2.from_array(np.asarray(T_prev_new, dtype=np.float64))
        if fit is None:
            if lines_prev is None:
                raise ValueError("a step covariance needs the previous scan's lines or its fit")
            fit = step_fit(scan_new_xy, lines_prev, step)
        if not fit.usable:
            return None
        eigenvalues = np.linalg.eigvalsh(fit.information)
        if not eigenvalues[0] > _MIN_CONDITION * eigenvalues[-1]:
            # a direction the fit barely observes: its σ_r² H⁻¹ is round-off there
            return None
        d = (fit.T.inverse() @ step).as_array()
        u = None
        if weak_direction_new is not None:
            u = np.asarray(weak_direction_new, dtype=np.float64)[:2]
            u = u / np.linalg.norm(u)
            d[:2] -= (d[:2] @ u) * u  # the fit slides along a corridor as freely as ICP
        cov = fit.residual_sigma_m**2 * np.linalg.inv(fit.information)
        self._squared.append(d * d)
        self._signed.append(d)
        self.last_disagreement = d
        if len(self._squared) < DISAGREEMENT_WARMUP:
            return None
        cov = cov + np.diag(np.maximum(np.mean(self._squared, axis=0) - np.diag(cov), 0.0))
        if self.long_run:
            scale = np.sqrt(long_run_ratio(np.asarray(self._signed)))
            cov = cov * np.outer(scale, scale)
        if u is not None:
            # without the wheel's variance, the fit's own along the weak direction (large)
            along = weak_variance if weak_variance is not None else float(u @ cov[:2, :2] @ u)
            P = np.eye(3)
            P[:2, :2] -= np.outer(u, u)
            cov = P @ cov @ P.T
            cov[:2, :2] += along * np.outer(u, u)
            self.last_weak_covariance[:2, :2] = along * np.outer(u, u)
        return 0.5 * (cov + cov.T)


def long_run_ratio(d: NDArray[np.float64], span: int = LONG_RUN_SPAN) -> NDArray[np.float64]:
    """`(3,)` per axis, `median (Σ_K d)² / (K median d²)` over the sums of `K` consecutive rows of
    `d` `(n, 3)` (every start), `K = min(span, n // 10)` so that 10 disjoint sums exist.

    1 for independent errors, below 1 where consecutive errors cancel; the mean is not
    removed, so a bias (a drift that does not cancel) keeps it high. Clipped to `[1/K, 1]`:
    `1/K` is a sum that varies no more than one step (errors that cancel completely, as the
    difference of per-keyframe errors); above 1 (errors that reinforce) the per-step
    variance already bounds the odometry from above (`RegistrationNoise`).
    """
    n = len(d)
    k = min(span, n // 10)
    if k < 2:
        return np.ones(d.shape[1])
    c = np.concatenate([np.zeros((1, d.shape[1])), np.cumsum(d, axis=0)])
    sums = c[k:] - c[:-k]
    # medians of squares: one failed fit (a 0.2 m disagreement) must not set the ratio; for
    # Gaussian errors both medians are the same multiple (0.455) of their variances
    per_step = np.median(d * d, axis=0)
    ratio = np.median(sums * sums, axis=0) / (k * np.maximum(per_step, 1e-300))
    return np.clip(ratio, 1.0 / k, 1.0)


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


def drift_variance(d: NDArray[np.float64], span: int = LONG_RUN_SPAN) -> NDArray[np.float64]:
    """`(3,)` per axis the variance per step of the local map's drift (`Σ_w` of
    `linslam.auxiliary`), bounded from above by the odometry's disagreements `d` `(n, 3)` with
    the point-to-line fit.

    The model's steps err by `a_k - a_{k-1} + w_k`: one step's variance is `Σ_w + 2 Σ_a`, a
    sum of `K` steps' `K Σ_w + 2 Σ_a`, so `Σ_w = (Var_K - Var_1) / (K - 1)` matches both.
    The disagreement is the odometry's error minus the fit's, an independent registration
    per step, so its sums grow faster than the odometry's alone: `Σ_w` from `d` bounds the
    drift from above (the fit's own claim `σ_r² H⁻¹` cannot be subtracted: it exceeds all
    of the sums' growth on the campus, see docs/decisions.md). `K = min(span, n // 10)` (10
    disjoint sums); medians of squares (0.455 of a Gaussian's variance), robust to a failed
    fit. At least `Var_1 / K²`: spans of `K` steps resolve no less.
    """
    n = len(d)
    k = min(span, n // 10)
    per_step = np.median(d * d, axis=0) / 0.455
    if k < 2:
        return per_step
    c = np.concatenate([np.zeros((1, d.shape[1])), np.cumsum(d, axis=0)])
    sums = c[k:] - c[:-k]
    span_variance = np.median(sums * sums, axis=0) / 0.455
    return np.maximum((span_variance - per_step) / (k - 1), per_step / k**2)


def auxiliary_odometry(
    graph: PoseGraph,
    disagreements: Sequence[NDArray[np.float64] | None],
    independent: Sequence[NDArray[np.float64]] | None = None,
    window: int = LONG_RUN_WINDOW,
) -> AuxiliaryGraph:
    """The graph with its odometry as registrations against a drifting local map
    (`linslam.auxiliary`): each odometry constraint's covariance `V` split into the map's
    drift (`drift_variance` of the disagreements of the `window` steps centred on it, at most
    `V`'s own) and the two keyframes' registration errors.

    Per odometry constraint, in their order: `disagreements`, the odometry's disagreement
    with the point-to-line fit (`OdometryConstraint.disagreement`), None where the step's
    covariance is not the fit's (warming up, no usable fit): that step is all drift,
    independent of its neighbours; `independent` `(3, 3)` each, the part of `V` that is
    independent of the neighbours whatever the split (a degenerate scan's weak direction,
    the excess of poorly fitted scans: `OdometryConstraint.independent`), added to the
    drift whole. None: no such part.
    """
    odometry = np.flatnonzero(graph.kind == EdgeKind.ODOMETRY)
    m = len(odometry)
    extra = np.zeros((m, 3, 3)) if independent is None else np.asarray(independent, float)
    if len(disagreements) != m or len(extra) != m:
        raise InputError(
            f"{len(disagreements)} disagreements (and {len(extra)} independent parts) for the "
            f"graph's {m} odometry constraints"
        )
    V = graph.covariance()[odometry] - extra
    own = np.einsum("nii->ni", V)
    known = np.array([d is not None for d in disagreements], dtype=bool)
    d = np.array([np.zeros(3) if x is None else np.asarray(x, float) for x in disagreements])
    drift = own.copy()
    half = window // 2
    for j in np.flatnonzero(known):
        near = slice(max(0, j - half), j + half)
        drift[j] = drift_variance(d[near][known[near]])
    # a ratio of zero would make the chain rigid: a millionth is rigid enough
    ratio = np.clip(drift / np.maximum(own, 1e-300), 1e-6, 1.0)
    walk, registration = split_step_covariance(V, ratio)
    return with_auxiliary_poses(graph, walk + extra, registration)


class CausalOdometrySplit:
    """The auxiliary model's split of each new step's covariance, online: `Σ_w` and the new
    keyframe's `Σ_a` from the disagreements of the steps so far (the current one included,
    none after it), as `auxiliary_odometry` does in batch over the steps around each one.

    `drift_variance` over the last `window` disagreements, the ratio to the step's own
    variance clipped to `[1e-6, 1]`, then `split_step_covariance` of that one step: the new
    keyframe's `Σ_a` is half of what the drift leaves of `V` (its next step's share is not
    known yet). A step without a disagreement (warming up, no usable fit) is all drift, and
    the part of `V` independent of the neighbours (`independent`) goes to the drift whole.
    """

    def __init__(self, window: int = LONG_RUN_WINDOW) -> None:
        self._d: deque[NDArray[np.float64]] = deque(maxlen=window)

    def split(
        self,
        covariance: NDArray[np.float64],
        disagreement: NDArray[np.float64] | None,
        independent: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """`(Σ_w + independent, Σ_a)` of a step with covariance `covariance` (3x3 each)."""
        extra = np.zeros((3, 3)) if independent is None else np.asarray(independent, float)
        V = np.asarray(covariance, dtype=np.float64) - extra
        own = np.diag(V)
        if disagreement is None:
            ratio = np.ones(3)
        else:
            self._d.append(np.asarray(disagreement, dtype=np.float64))
            drift = drift_variance(np.asarray(self._d))
            # a ratio of zero would make the chain rigid: a millionth is rigid enough
            ratio = np.clip(drift / np.maximum(own, 1e-300), 1e-6, 1.0)
        walk, registration = split_step_covariance(V[None], ratio)
        return walk[0] + extra, registration[1]
