"""Point-to-line refinement of a 2D scan alignment, and the information it carries.

KISS-ICP's `align_points_to_map` is point-to-point against voxel-subsampled maps: a good wide
basin, but its answer is only as fine as the voxels (measured on the office with a 12 m lidar:
loop-closure errors of 3 cm RMS, 11 cm worst, errors of consecutive closures alike). Loop
closures are therefore polished by Gauss-Newton on point-to-line residuals
`r = nᵀ (T p - q)` (q: the nearest map point, n: the map's normal there), with Huber weights.

The same Jacobian gives the closure's information: `H = Σ w J Jᵀ` over the inliers, with
`J = [Rᵀn, nᵀ R (-p_y, p_x)]` for a perturbation `T · exp(δ)` on the right (in the scan's
frame, as the g2o error `T_ik⁻¹ T_i⁻¹ T_k` is). `H` knows the geometry: in a corridor the
direction along it has little information. `residual_sigma_m² · H⁻¹` is the textbook ICP
covariance; it assumes independent residuals, which a scan is not (map smear, range noise
correlated along a wall), so `frontends.loop_closure` scales it by a factor calibrated against
ground truth and adds a floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from linslam.se2 import SE2

#: Added to H before each Gauss-Newton step: far below any information a few inliers give,
#: it only keeps a degenerate H solvable.
_DAMPING = 1e-9 * np.eye(3)
#: Huber's threshold in units of the residuals' σ: 95 % asymptotic efficiency under Gaussian
#: noise (Huber 1964), whatever the sensor; σ is 1.4826 · the residuals' median |r| (MAD)
_HUBER_SIGMAS = 1.345
#: the fixed Huber threshold (m) of the polish unless told otherwise (loop closures use it)
DEFAULT_HUBER_M = 0.05


@dataclass(frozen=True)
class LineMap:
    """Map points with their unit normals (`valid`: the neighbourhood was line-like) and
    the point each residual is measured to (`anchors`: the map point itself, or the centroid
    of its neighbourhood, which averages the map's range noise)."""

    xy: NDArray[np.float64]  # (M, 2)
    normals: NDArray[np.float64]  # (M, 2)
    valid: NDArray[np.bool_]  # (M,)
    tree: cKDTree
    anchors: NDArray[np.float64]  # (M, 2)


def line_map(
    xy: NDArray[np.float64],
    neighbours: int = 6,
    radius_m: float = 0.5,
    anchor: Literal["nearest", "centroid"] = "nearest",
) -> LineMap:
    """Normals by PCA of each point's `neighbours` nearest points within `radius_m`; a
    neighbourhood is line-like when its smaller eigenvalue is under a tenth of the larger.
    `anchor`: residuals to the nearest map point itself, or to its neighbourhood's centroid
    (on the fitted line: the map's own noise divided by about √neighbours)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    tree = cKDTree(xy)
    k = min(neighbours + 1, len(xy))
    distance, index = tree.query(xy, k=k, distance_upper_bound=radius_m)
    distance = distance.reshape(len(xy), k)
    index = index.reshape(len(xy), k)
    found = np.isfinite(distance)
    index = np.where(found, index, 0)
    points = xy[index]  # (M, k, 2)
    weight = found[..., None].astype(np.float64)
    count = weight.sum(axis=1)
    mean = (points * weight).sum(axis=1) / np.maximum(count, 1.0)
    centred = (points - mean[:, None, :]) * weight
    cov = np.einsum("mki,mkj->mij", centred, centred) / np.maximum(count, 1.0)[..., None]
    # the 2x2 eigen-decomposition in closed form (a batched eigh costs ten times more)
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    mean_eig = 0.5 * (a + d)
    spread = np.sqrt(0.25 * (a - d) ** 2 + b * b)
    smaller, larger = mean_eig - spread, mean_eig + spread
    along = 0.5 * np.arctan2(2.0 * b, a - d)  # the larger eigenvalue's axis: along the line
    normals = np.column_stack([-np.sin(along), np.cos(along)])
    valid = (count[:, 0] >= 3) & (smaller < 0.1 * np.maximum(larger, 1e-12))
    anchors = mean if anchor == "centroid" else xy
    return LineMap(xy=xy, normals=normals, valid=valid, tree=tree, anchors=anchors)


@dataclass(frozen=True)
class LineAlignment:
    """A refined alignment `T_map_scan` and what its residuals say about it."""

    T: SE2
    information: NDArray[np.float64]  # (3, 3) Σ w J Jᵀ (unit residual variance)
    residual_sigma_m: float  # weighted RMS of the point-to-line residuals
    inliers: int
    converged: bool

    @cached_property
    def usable(self) -> bool:
        """Enough inliers for a pose and a full-rank information matrix (numpy's
        `matrix_rank` rule: the smallest eigenvalue of the symmetric H above 3·ε times the
        largest; eigenvalues, not an SVD, since H is symmetric)."""
        if self.inliers < 10 or not math.isfinite(self.residual_sigma_m):
            return False
        eigenvalues = np.linalg.eigvalsh(self.information)
        return bool(eigenvalues[0] > 3 * np.finfo(np.float64).eps * eigenvalues[-1])

    def covariance(self, scale: float = 1.0) -> NDArray[np.float64]:
        """`scale · σ_r² · H⁻¹` (pseudo-inverse where H is singular)."""
        return scale * self.residual_sigma_m**2 * np.linalg.pinv(self.information)


def align_point_to_line(
    scan_xy: NDArray[np.float64],
    target: LineMap,
    T_initial: SE2,
    max_distance_m: float = 0.3,
    huber_m: float | None = DEFAULT_HUBER_M,
    iterations: int = 20,
    tolerance_m: float = 1e-4,
    tolerance_rad: float = 1e-5,
) -> LineAlignment:
    """Gauss-Newton on Huber-weighted point-to-line residuals from `T_initial`, until a step
    is below `tolerance_m` and `tolerance_rad` (converged) or `iterations` are done.

    `huber_m` None: the threshold is 1.345 σ of the current residuals (σ from their MAD,
    re-estimated at every iteration, never below `tolerance_m`), the scale of the sensor's
    own noise rather than a fixed distance."""
    scan_xy = np.asarray(scan_xy, dtype=np.float64).reshape(-1, 2)
    x, y, theta = T_initial.x, T_initial.y, T_initial.theta
    H = np.zeros((3, 3))
    sigma, inliers, converged = math.inf, 0, False
    valid_normals = target.valid
    for _ in range(iterations):
        c, s = math.cos(theta), math.sin(theta)
        R = np.array([[c, -s], [s, c]])
        moved = scan_xy @ R.T
        moved[:, 0] += x
        moved[:, 1] += y
        distance, index = target.tree.query(moved, distance_upper_bound=max_distance_m)
        ok = np.isfinite(distance)
        ok[ok] = valid_normals[index[ok]]
        inliers = int(ok.sum())
        if inliers < 10:
            break
        matched = index[ok]
        n = target.normals[matched]
        r = np.einsum("mi,mi->m", n, moved[ok] - target.anchors[matched])
        p = scan_xy[ok]
        n_scan = n @ R  # Rᵀ n, the normal in the scan's frame
        J = np.empty((inliers, 3))
        J[:, :2] = n_scan
        J[:, 2] = n_scan[:, 1] * p[:, 0] - n_scan[:, 0] * p[:, 1]
        huber = huber_m
        if huber is None:
            # a residual scale below the convergence step would weigh round-off
            mad_sigma = 1.4826 * float(np.median(np.abs(r)))
            huber = _HUBER_SIGMAS * max(mad_sigma, tolerance_m)
        w = np.minimum(1.0, huber / np.maximum(np.abs(r), 1e-12))
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        sigma = math.sqrt(float(w @ (r * r)) / float(w.sum()))
        try:
            delta = -np.linalg.solve(H + _DAMPING, g)
        except np.linalg.LinAlgError:
            break
        # T · exp(δ) with the small-step SE(2) exponential, as SE2.from_xy_theta composes
        step = SE2(x, y, theta) @ SE2.from_xy_theta(*delta)
        x, y, theta = step.x, step.y, step.theta
        if math.hypot(delta[0], delta[1]) < tolerance_m and abs(delta[2]) < tolerance_rad:
            converged = True
            break
    return LineAlignment(
        T=SE2(x, y, theta),
        information=H,
        residual_sigma_m=sigma,
        inliers=inliers,
        converged=converged,
    )


@dataclass(frozen=True)
class InlierTerms:
    """The point-to-line terms of a scan at one alignment: for each inlier, the map point
    it matched (`matched`, an index into the map), the map's normal there and the
    residual's Jacobian `J` (rows as in `align_point_to_line`) with its Huber weight."""

    matched: NDArray[np.intp]  # (m,)
    normals: NDArray[np.float64]  # (m, 2) in the map's frame
    J: NDArray[np.float64]  # (m, 3)
    weights: NDArray[np.float64]  # (m,)
    residuals: NDArray[np.float64]  # (m,) m

    @property
    def residual_sigma_m(self) -> float:
        """Weighted RMS of the residuals, as `LineAlignment.residual_sigma_m`."""
        total = float(self.weights.sum())
        if total <= 0:
            return math.inf
        return math.sqrt(float(self.weights @ self.residuals**2) / total)

    @property
    def information(self) -> NDArray[np.float64]:
        """`Σ w J Jᵀ`, as the alignment's `information`."""
        return (self.J * self.weights[:, None]).T @ self.J


def inlier_terms(
    scan_xy: NDArray[np.float64],
    target: LineMap,
    T: SE2,
    max_distance_m: float = 0.3,
    huber_m: float = DEFAULT_HUBER_M,
) -> InlierTerms:
    """The terms `align_point_to_line` sums at the alignment `T` (its defaults' gates)."""
    scan_xy = np.asarray(scan_xy, dtype=np.float64).reshape(-1, 2)
    c, s = math.cos(T.theta), math.sin(T.theta)
    R = np.array([[c, -s], [s, c]])
    moved = scan_xy @ R.T + np.array([T.x, T.y])
    distance, index = target.tree.query(moved, distance_upper_bound=max_distance_m)
    ok = np.isfinite(distance)
    ok[ok] = target.valid[index[ok]]
    matched = index[ok]
    n = target.normals[matched]
    r = np.einsum("mi,mi->m", n, moved[ok] - target.anchors[matched])
    p = scan_xy[ok]
    n_scan = n @ R
    J = np.empty((len(matched), 3))
    J[:, :2] = n_scan
    J[:, 2] = n_scan[:, 1] * p[:, 0] - n_scan[:, 0] * p[:, 1]
    w = np.minimum(1.0, huber_m / np.maximum(np.abs(r), 1e-12))
    return InlierTerms(matched=matched, normals=n, J=J, weights=w, residuals=r)
