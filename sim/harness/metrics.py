"""Trajectory error metrics: ATE and RPE with evo's definitions, in SE(2).

Both take `(N, 3)` pose arrays `[x, y, θ]` already associated one to one (the same keyframes,
ground truth sampled at the keyframes' scan times), reference first, as evo does.

- **ATE** (`absolute_trajectory_error`): the estimate is aligned to the reference by the
  least-squares rigid motion of the positions (Umeyama without scale: evo's
  `PoseTrajectory3D.align(ref, correct_scale=False)`, restricted to the plane), then the
  RMSE of the position differences is taken — evo's APE with `PoseRelation.translation_part`.
  `align=False` skips the alignment (the "ENU" error of an estimate that claims to be in the
  reference's frame).
- **RPE** (`relative_pose_error`): evo's RPE with `delta` in frames, consecutive pairs
  (`all_pairs=False`): `E_i = (Q_i⁻¹ Q_{i+Δ})⁻¹ (P_i⁻¹ P_{i+Δ})`, its translation norm and
  its rotation angle. Here Δ = 1 keyframe by default: keyframes are 0.5 m or 15° apart, so
  this is the local accuracy of the map, where loop closures do not help.

Checked against evo itself in tests/test_metrics.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.errors import InputError
from linslam.se2 import SE2, align_batch, between_batch


def _check_pair(reference: NDArray, estimate: NDArray) -> tuple[NDArray, NDArray]:
    reference = np.asarray(reference, dtype=np.float64).reshape(-1, 3)
    estimate = np.asarray(estimate, dtype=np.float64).reshape(-1, 3)
    if reference.shape != estimate.shape:
        raise InputError(
            f"trajectories disagree in length: {len(reference)} reference poses, "
            f"{len(estimate)} estimated"
        )
    if len(reference) == 0:
        raise InputError("empty trajectories have no error")
    return reference, estimate


def rigid_alignment(reference_xy: NDArray, estimate_xy: NDArray) -> SE2:
    """`T_ref_est`: the rotation and translation (no scale) that best map the `(N, 2)`
    estimated positions onto the reference ones in the least-squares sense (Umeyama 1991)."""
    p = np.asarray(estimate_xy, dtype=np.float64)
    q = np.asarray(reference_xy, dtype=np.float64)
    p_mean, q_mean = p.mean(axis=0), q.mean(axis=0)
    dp, dq = p - p_mean, q - q_mean
    # In complex numbers the 2D Procrustes rotation is arg Σ conj(dp) dq (a proper rotation,
    # never a reflection, so Umeyama's sign fix is built in).
    cross = np.sum((dp[:, 0] - 1j * dp[:, 1]) * (dq[:, 0] + 1j * dq[:, 1]))
    theta = float(np.angle(cross)) if abs(cross) > 0 else 0.0
    c, s = math.cos(theta), math.sin(theta)
    t = q_mean - np.array([[c, -s], [s, c]]) @ p_mean
    return SE2.from_xy_theta(float(t[0]), float(t[1]), theta)


def align_to_reference(reference: NDArray, estimate: NDArray) -> NDArray[np.float64]:
    """The `(N, 3)` estimate moved by `rigid_alignment` onto the reference."""
    reference, estimate = _check_pair(reference, estimate)
    return align_batch(estimate, rigid_alignment(reference[:, :2], estimate[:, :2]))


@dataclass(frozen=True)
class ErrorStats:
    """evo's statistics of one error series (metres or degrees)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float

    @staticmethod
    def of(errors: NDArray) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        if len(e) == 0:
            nan = float("nan")
            return ErrorStats(nan, nan, nan, nan, nan, nan)
        return ErrorStats(
            rmse=float(np.sqrt(np.mean(e**2))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
        )

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


def translation_errors(
    reference: NDArray, estimate: NDArray, *, align: bool = True
) -> NDArray[np.float64]:
    """`(N,)` position error of every pose (m), after rigid alignment when `align`."""
    reference, estimate = _check_pair(reference, estimate)
    if align:
        estimate = align_to_reference(reference, estimate)
    d = estimate[:, :2] - reference[:, :2]
    return np.hypot(d[:, 0], d[:, 1])


def absolute_trajectory_error(
    reference: NDArray, estimate: NDArray, *, align: bool = True
) -> float:
    """ATE: translation RMSE (m) after SE(2) alignment (or none, `align=False`)."""
    return ErrorStats.of(translation_errors(reference, estimate, align=align)).rmse


@dataclass(frozen=True)
class RelativeError:
    """RPE over consecutive pairs `delta` frames apart: translation (m) and rotation (deg)."""

    delta: int
    pairs: int
    translation_m: ErrorStats
    rotation_deg: ErrorStats

    def as_dict(self) -> dict[str, object]:
        return {
            "delta_keyframes": self.delta,
            "pairs": self.pairs,
            "translation_m": self.translation_m.as_dict(),
            "rotation_deg": self.rotation_deg.as_dict(),
        }


def relative_pose_error(reference: NDArray, estimate: NDArray, delta: int = 1) -> RelativeError:
    """RPE, evo's definition with `delta` in frames and consecutive pairs (module docstring).

    Alignment does not matter: the error of a relative pose is frame-independent.
    """
    reference, estimate = _check_pair(reference, estimate)
    if delta < 1:
        raise InputError(f"the RPE delta must be at least 1 frame, not {delta}")
    ids = np.arange(0, len(reference), delta)
    a, b = ids[:-1], ids[1:]
    Q_rel = between_batch(reference[a], reference[b])
    P_rel = between_batch(estimate[a], estimate[b])
    E = between_batch(Q_rel, P_rel).reshape(-1, 3)
    return RelativeError(
        delta=delta,
        pairs=len(a),
        translation_m=ErrorStats.of(np.hypot(E[:, 0], E[:, 1])),
        rotation_deg=ErrorStats.of(np.degrees(np.abs(E[:, 2]))),
    )
