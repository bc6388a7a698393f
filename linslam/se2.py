"""SE(2): rigid motions of the plane, as a small immutable value and as batches.

`SE2(x, y, theta)` is the pose of a frame B in a frame A, written `T_a_b`: it maps points
from B to A (`T_a_b @ p_b = p_a`) and composes as `T_a_c = T_a_b @ T_b_c`. Batches of poses
are `(N, 3)` float64 arrays of `[x, y, theta]`, handled by the `*_batch` functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linslam.errors import InputError

_TWO_PI = 2.0 * np.pi


def wrap_angle(theta_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap angles to [-π, π). Works on scalars and arrays.

    `θ - 2π ⌊(θ + π) / 2π⌋` maps +π to -π; the rare results that round-off leaves a hair
    outside [-π, π) are folded back, so wrapping is idempotent. (4x faster than `np.mod`,
    which the online estimate paid after every solve.)
    """
    if isinstance(theta_rad, (float, int)):  # one angle: plain arithmetic, same formula
        w = theta_rad - _TWO_PI * math.floor((theta_rad + math.pi) * (1.0 / _TWO_PI))
        return w - _TWO_PI if w >= math.pi else (w + _TWO_PI if w < -math.pi else float(w))
    theta = np.asarray(theta_rad, dtype=np.float64)
    if theta.ndim == 0:
        return wrap_angle(float(theta))
    wrapped = theta - _TWO_PI * np.floor((theta + np.pi) * (1.0 / _TWO_PI))
    wrapped[wrapped >= np.pi] -= _TWO_PI
    wrapped[wrapped < -np.pi] += _TWO_PI
    return wrapped


# --- one pose as three numbers: scalar arithmetic, no array overhead ----------------------


def compose_pose(T_a_b, T_b_c) -> tuple[float, float, float]:
    """`T_a_b @ T_b_c` of two poses given as `(x, y, θ)` sequences, in scalar arithmetic (the
    online stages compose one pose at a time, where array calls cost more than the math)."""
    c, s = math.cos(T_a_b[2]), math.sin(T_a_b[2])
    return (
        T_a_b[0] + c * T_b_c[0] - s * T_b_c[1],
        T_a_b[1] + s * T_b_c[0] + c * T_b_c[1],
        wrap_angle(T_a_b[2] + T_b_c[2]),
    )


def inverse_pose(T_a_b) -> tuple[float, float, float]:
    """`T_a_b⁻¹` of a pose given as an `(x, y, θ)` sequence, in scalar arithmetic."""
    c, s = math.cos(T_a_b[2]), math.sin(T_a_b[2])
    return (-(c * T_a_b[0] + s * T_a_b[1]), s * T_a_b[0] - c * T_a_b[1], wrap_angle(-T_a_b[2]))


def check_pose(T, where: str) -> NDArray[np.float64]:
    """`(3,)` `[x, y, θ]` of an `SE2` or of three numbers; `InputError` unless finite.

    `where` names the pose in the message ("constraint 3 -> 7").
    """
    arr = T.as_array() if isinstance(T, SE2) else np.asarray(T, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: the relative pose must be a finite SE2 or [x, y, θ]")
    return arr


@dataclass(frozen=True, slots=True)
class SE2:
    """A planar pose: translation `(x, y)` in metres and heading `theta` in radians."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    @staticmethod
    def identity() -> SE2:
        return SE2(0.0, 0.0, 0.0)

    @staticmethod
    def from_xy_theta(x: float, y: float, theta: float) -> SE2:
        return SE2(float(x), float(y), float(wrap_angle(theta)))

    @staticmethod
    def from_array(xy_theta: ArrayLike) -> SE2:
        x, y, theta = np.asarray(xy_theta, dtype=np.float64).reshape(3)
        return SE2.from_xy_theta(x, y, theta)

    @staticmethod
    def from_matrix(T: ArrayLike) -> SE2:
        """From a 3x3 homogeneous matrix (or the top-left SE(2) part of a 4x4 one)."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape == (4, 4):
            T = T[np.ix_([0, 1, 3], [0, 1, 3])]
        if T.shape != (3, 3):
            raise ValueError(f"expected a 3x3 or 4x4 matrix, got shape {T.shape}")
        return SE2.from_xy_theta(T[0, 2], T[1, 2], math.atan2(T[1, 0], T[0, 0]))

    def as_matrix(self) -> NDArray[np.float64]:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    def as_array(self) -> NDArray[np.float64]:
        return np.array([self.x, self.y, self.theta])

    @property
    def translation(self) -> NDArray[np.float64]:
        return np.array([self.x, self.y])

    def inverse(self) -> SE2:
        return SE2(*inverse_pose((self.x, self.y, self.theta)))

    @overload
    def __matmul__(self, other: SE2) -> SE2: ...
    @overload
    def __matmul__(self, other: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def __matmul__(self, other):
        """Compose with another pose, or act on points of shape `(2,)` or `(N, 2)`."""
        if isinstance(other, SE2):
            return SE2(*compose_pose((self.x, self.y, self.theta), (other.x, other.y, other.theta)))
        c, s = math.cos(self.theta), math.sin(self.theta)
        points = np.asarray(other, dtype=np.float64)
        R = np.array([[c, -s], [s, c]])
        return points @ R.T + np.array([self.x, self.y])


# --- batches: (N, 3) arrays of [x, y, theta] -----------------------------------------------


def compose_batch(T_a_b: NDArray[np.float64], T_b_c: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise `T_a_b @ T_b_c` for `(N, 3)` arrays (either may be a single `(3,)` pose)."""
    T_a_b, T_b_c = np.asarray(T_a_b, dtype=np.float64), np.asarray(T_b_c, dtype=np.float64)
    c, s = np.cos(T_a_b[..., 2]), np.sin(T_a_b[..., 2])
    x = T_a_b[..., 0] + c * T_b_c[..., 0] - s * T_b_c[..., 1]
    y = T_a_b[..., 1] + s * T_b_c[..., 0] + c * T_b_c[..., 1]
    theta = wrap_angle(T_a_b[..., 2] + T_b_c[..., 2])
    return np.stack(np.broadcast_arrays(x, y, theta), axis=-1)


def inverse_batch(T_a_b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise inverse of `(N, 3)` poses."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    c, s = np.cos(T_a_b[..., 2]), np.sin(T_a_b[..., 2])
    x, y = T_a_b[..., 0], T_a_b[..., 1]
    return np.stack([-(c * x + s * y), s * x - c * y, wrap_angle(-T_a_b[..., 2])], axis=-1)


def between_batch(T_w_a: NDArray[np.float64], T_w_b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise relative pose `T_a_b = T_w_a⁻¹ @ T_w_b`."""
    return compose_batch(inverse_batch(T_w_a), T_w_b)


def rotate_batch(theta_rad: NDArray[np.float64], xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotate `(N, 2)` vectors by `(N,)` angles."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def align_batch(T_w_i: NDArray[np.float64], T_new_w: SE2) -> NDArray[np.float64]:
    """Re-express all poses in another frame: row-wise `T_new_w @ T_w_i`."""
    return compose_batch(T_new_w.as_array(), T_w_i)
