"""Lidar odometry: each 2D scan goes to KISS-ICP as 3D points with z = 0.

KISS-ICP seeds every registration with a constant-velocity prediction and searches
correspondences only in the 27 voxels around each point, so a change of turn rate larger
than that basin between two scans loses track. With the simulator's default angular
acceleration (2 rad/s²) the prediction keeps up; a spin started abruptly does not. Measured
(`python -m benchmarks.frontend_speed`, 360° spins at 5 places of the office, 0.4 m voxels):
constant velocity keeps track in 5/5 spins at 4.5°/scan, 5/5 at 9° (4/5 with 0.25 m
voxels), 1/5 at 18° and 0/5 at 30°; seeded with the wheel-odometry increment
(`initial_guess: wheel`) it keeps track in 5/5 at every rate, worst error under 0.08 m and
0.3°. Wheel odometry is therefore the initial guess whenever the stream has it; the
18°/scan spin is a regression test (`tests/test_frontend_degenerate.py`). Poses come back as
4x4 and are projected to SE(2) at once; the projected pose is written back so KISS-ICP's
state stays planar.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP
from kiss_icp.voxelization import voxel_down_sample
from numpy.typing import NDArray

from frontends.config import OdometryConfig
from frontends.correlative import CorrelativeGrid, correlative_search
from frontends.point_to_line import (
    DEFAULT_HUBER_M,
    LineMap,
    align_point_to_line,
    inlier_terms,
    line_map,
)
from linslam.errors import InputError
from linslam.se2 import SE2

logger = logging.getLogger(__name__)

_MIN_POINTS = 10  # fewer valid beams than this and ICP is not attempted
#: disagreements with the wheel kept for the gate's robust scale, and how many it needs first
_GATE_WINDOW = 200
_GATE_WARMUP = 20


class _RecentRows:
    """The last `size` rows appended, and their column medians (NaNs left out), cached
    until the next append: the gate reads them at every scan."""

    def __init__(self, size: int, columns: int):
        self._rows = np.full((size, columns), np.nan)
        self._count = 0
        self._median: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return min(self._count, len(self._rows))

    def append(self, row: tuple[float, ...]) -> None:
        self._rows[self._count % len(self._rows)] = row
        self._count += 1
        self._median = None

    def median(self) -> NDArray[np.float64]:
        if self._median is None:
            # NaNs sort last: each column's median sits in its first `finite` entries
            ordered = np.sort(self._rows[: len(self)], axis=0)
            finite = np.sum(~np.isnan(ordered), axis=0)
            lo = np.maximum((finite - 1) // 2, 0)
            hi = np.maximum(finite // 2, 0)
            columns = np.arange(ordered.shape[1])
            median = 0.5 * (ordered[lo, columns] + ordered[hi, columns])
            self._median = np.where(finite > 0, median, np.nan)
        return self._median


def scan_to_points(
    ranges_m: NDArray[np.floating],
    angles_rad: NDArray[np.floating],
    min_range_m: float,
    max_range_m: float,
) -> NDArray[np.float64]:
    """`(P, 3)` points in the sensor (= base) frame, z = 0, of the valid beams.

    A beam is valid when its range is finite and within `[min_range_m, max_range_m)`.

    Raises:
        InputError: ranges and angles of different lengths.
    """
    ranges_m = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    angles_rad = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    if ranges_m.shape != angles_rad.shape:
        raise InputError(f"a scan has {len(ranges_m)} ranges but {len(angles_rad)} beam angles")
    valid = np.isfinite(ranges_m) & (ranges_m >= min_range_m) & (ranges_m < max_range_m)
    r, a = ranges_m[valid], angles_rad[valid]
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros(len(r))])


def scan_confidence(
    points: NDArray[np.float64], baseline_m: float = 0.2, max_gap_m: float = 0.5
) -> tuple[float, NDArray[np.float64]]:
    """How well a scan's geometry constrains translation, in [0, 1], and the weak direction.

    Surface normals are taken along the scan (points in beam order) over chords of at least
    `baseline_m` (shorter chords are dominated by range noise where beams are dense), within
    runs of points no more than `max_gap_m` apart. `H = Σ ℓ n nᵀ`, weighted by the arc
    length `ℓ` each normal stands for, is the translation block of a point-to-line
    registration; `λ_min / λ_max` is ~1 in a room and ~0 in a featureless corridor, where only
    the across-axis translation is observed. Returns the ratio and the unit eigenvector of
    `λ_min` (base frame).
    """
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    weak_default = np.array([1.0, 0.0])
    if len(xy) < 3:
        return 0.0, weak_default
    step = np.hypot(*np.diff(xy, axis=0).T)
    run = np.concatenate([[0], np.cumsum(step > max_gap_m)])  # run id of each point
    arc = np.concatenate([[0.0], np.cumsum(np.where(step > max_gap_m, 0.0, step))])
    j = np.searchsorted(arc, arc + baseline_m)
    ok = j < len(xy)
    i = np.flatnonzero(ok)
    j = j[ok]
    same = run[i] == run[j]
    i, j = i[same], j[same]
    if len(i) < 2:
        return 0.0, weak_default
    chord = xy[j] - xy[i]
    length = np.hypot(chord[:, 0], chord[:, 1])
    keep = length > 0.5 * baseline_m
    i, chord, length = i[keep], chord[keep], length[keep]
    if len(i) < 2:
        return 0.0, weak_default
    normals = np.column_stack([-chord[:, 1], chord[:, 0]]) / length[:, None]
    weight = np.concatenate([step, [0.0]])[i]  # arc length from point i to the next
    H = (normals * weight[:, None]).T @ normals
    eigenvalues, eigenvectors = np.linalg.eigh(H)
    if eigenvalues[1] <= 0:
        return 0.0, eigenvectors[:, 0]
    return float(max(eigenvalues[0], 0.0) / eigenvalues[1]), eigenvectors[:, 0]


def _weakest_sigma(alignment) -> float:
    """σ (m) along the least constrained direction of a polish's translation (σ_r² H⁻¹)."""
    if not alignment.usable:
        return math.nan
    covariance = alignment.covariance()[:2, :2]
    return math.sqrt(max(float(np.linalg.eigvalsh(covariance)[-1]), 0.0))


def _planar(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 4x4 of the SE(2) projection of a 4x4 pose (z, roll, pitch dropped)."""
    theta = math.atan2(T[1, 0], T[0, 0])
    c, s = math.cos(theta), math.sin(theta)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = T[:2, 3]
    return out


def se2_to_matrix4(T: SE2) -> NDArray[np.float64]:
    out = np.eye(4)
    out[:2, :2] = T.as_matrix()[:2, :2]
    out[:2, 3] = [T.x, T.y]
    return out


def kiss_config(config: OdometryConfig) -> KISSConfig:
    """KISS-ICP's own config from ours (its factories read it)."""
    kiss = KISSConfig()
    kiss.data.max_range = config.max_range_m
    kiss.data.min_range = config.min_range_m
    kiss.data.deskew = config.deskew
    kiss.mapping.voxel_size = config.voxel_size_m
    kiss.mapping.max_points_per_voxel = config.max_points_per_voxel
    kiss.registration.max_num_iterations = config.max_iterations
    kiss.registration.convergence_criterion = config.convergence
    kiss.registration.max_num_threads = config.threads
    kiss.adaptive_threshold.initial_threshold = config.initial_threshold_m
    kiss.adaptive_threshold.min_motion_th = config.min_motion_m
    return kiss


@dataclass(frozen=True)
class OdometryStep:
    """The result of registering one scan.

    `T_odom_base`: pose of the robot in the odometry frame (the first scan's pose).
    `points_query`: `(Q, 3)` the scan downsampled as KISS-ICP registers it (1.5 voxel).
    `points_map`: `(P, 3)` the scan downsampled for maps (0.5 voxel).
    `confidence`, `weak_direction`: see `scan_confidence`, in the base frame.
    `fallback`: the registration failed the wheel gate and the wheel increment was taken.
    `inlier_ratio`: share of the scan's points the point-to-line polish matched (nan without).
    """

    T_odom_base: SE2
    points_query: NDArray[np.float64]
    points_map: NDArray[np.float64]
    confidence: float
    weak_direction: NDArray[np.float64]
    fallback: bool = False
    inlier_ratio: float = math.nan
    # the polish fitted worse than the log's typical registration: the step is as uncertain
    # as the wheel increment (`KissOdometry.wheel_sigma`), not as the noise model says
    poor_fit: bool = False
    # fewer valid beams than registration needs: the step is the prediction (dead reckoning)
    blind: bool = False


class KissOdometry:
    """Scan-to-local-map odometry with `kiss_icp.KissICP.register_frame`."""

    def __init__(self, config: OdometryConfig):
        self.config = config
        self._kiss = KissICP(kiss_config(config))
        self._blind = False
        self.scans = 0
        self.fallbacks = 0
        self.recoveries = 0  # poorly fitted registrations found again by correlative search
        # the point-to-line polish: recent scans in the odometry frame, and their line map
        self._line_scans: deque[NDArray[np.float64]] = deque(maxlen=config.line_map_scans)
        # the start-up's kept scans (map points, 4x4 polished pose): KISS-ICP's map is rebuilt
        # from them at the polished poses (`startup_polish`), emptied when the start-up ends
        self._startup_scans: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
        self._line_map: LineMap | None = None
        self._line_grid: CorrelativeGrid | None = None  # the line map's, for recoveries
        self._last_line_pose: SE2 | None = None
        # |registration ⊖ wheel| of recent steps (xy m, θ rad): the wheel gate's scale
        self._disagreement = _RecentRows(_GATE_WINDOW, 2)
        # σ_r, inlier share, σ of the weakest direction (σ_r²H⁻¹) of recent polishes
        self._fits = _RecentRows(_GATE_WINDOW, 3)

    def wheel_sigma(self) -> tuple[float, float] | None:
        """Robust σ (m, rad) of the registration's disagreement with the wheel increments so
        far (1.4826 · median |d|, the MAD of a zero-mean error), None before the warm-up."""
        if len(self._disagreement) < _GATE_WARMUP:
            return None
        d_xy, d_theta = self._disagreement.median()
        return 1.4826 * float(d_xy), 1.4826 * float(d_theta)

    def register_scan(
        self, points: NDArray[np.float64], T_prev_curr_guess: SE2 | None = None
    ) -> OdometryStep:
        """Register `(P, 3)` points; `T_prev_curr_guess` (e.g. wheel odometry) seeds ICP.

        In a degenerate scan (a featureless corridor) point-to-point ICP settles wherever the
        scan pattern repeats, typically at "not moved"; there the motion along the weak
        direction is taken from the prediction (wheel odometry, or constant velocity) and
        only the observed directions from ICP.
        """
        c = self.config
        kiss = self._kiss
        if T_prev_curr_guess is not None and self.scans > 0:
            # register_frame predicts last_pose @ last_delta: replace KISS-ICP's
            # constant-velocity delta by the better guess.
            kiss.last_delta = se2_to_matrix4(T_prev_curr_guess)
        previous = SE2.from_matrix(kiss.last_pose)
        predicted = SE2.from_matrix(kiss.last_pose @ kiss.last_delta)
        confidence, weak = scan_confidence(points, c.normal_baseline_m)
        if len(points) < _MIN_POINTS:
            # nothing in range (an open field, a blinded sensor): dead-reckon on the prediction;
            # said once per blind stretch, not per scan (a stretch can last hundreds of scans)
            if not self._blind:
                logger.warning(
                    "scan %d has %d valid beams (fewer than %d): odometry follows the "
                    "prediction until the lidar sees again",
                    self.scans, len(points), _MIN_POINTS,
                )  # fmt: skip
            self._blind = True
            T_odom_base = predicted if self.scans > 0 else SE2.identity()
            kiss.last_pose = se2_to_matrix4(T_odom_base)
            kiss.last_delta = se2_to_matrix4(previous.inverse() @ T_odom_base)
            self.scans += 1
            empty = np.zeros((0, 3))
            return OdometryStep(T_odom_base, empty, empty, 0.0, weak, blind=True)
        self._blind = False
        timestamps = np.zeros(len(points))
        _, points_query = kiss.register_frame(points, timestamps)
        T_odom_base = SE2.from_matrix(kiss.last_pose)
        if self.scans > 0 and confidence < c.degenerate_confidence:
            correction = predicted.inverse() @ T_odom_base
            along = correction.x * weak[0] + correction.y * weak[1]
            fixed = SE2(
                correction.x - along * weak[0], correction.y - along * weak[1], correction.theta
            )
            T_odom_base = predicted @ fixed
            kiss.last_delta = se2_to_matrix4(previous.inverse() @ T_odom_base)
        inlier_ratio = math.nan
        # the scan thinned to half a voxel: what maps keep, and what the polish fits (beams
        # closer than that along a wall add no information about the pose, only cost)
        points_map = voxel_down_sample(points, 0.5 * c.voxel_size_m)
        fit = None
        polish = self._polishing()
        startup = polish and not c.point_to_line
        if polish and self._line_map is not None:
            polished = self._polish(points_map, T_odom_base)
            inlier_ratio = polished.inliers / len(points_map)
            if polished.usable:
                if startup and self.scans > 0 and confidence < c.degenerate_confidence:
                    # the polish slides along a corridor as freely as ICP: the motion along
                    # the weak direction stays the prediction's, as above
                    correction = T_odom_base.inverse() @ polished.T
                    along = correction.x * weak[0] + correction.y * weak[1]
                    T_odom_base = T_odom_base @ SE2(
                        correction.x - along * weak[0],
                        correction.y - along * weak[1],
                        correction.theta,
                    )
                else:
                    T_odom_base = polished.T
            fit = self._fit(points_map, polished)
        fallback = poor = False
        if self.scans > 0 and T_prev_curr_guess is not None:
            sigma = self.wheel_sigma()
            g = c.wheel_gate_sigmas
            # records every fit, so "typical" is the log's; without the polish there is no
            # fit to judge and any disagreement beyond the gate counts as a failure
            poor = fit is not None and self._poor_fit(fit)
            if poor and g > 0 and sigma is not None:
                recovered = self._recover(points_map, previous @ T_prev_curr_guess, g, sigma)
                if recovered is not None:
                    T_odom_base, fit = recovered
                    inlier_ratio, poor = fit[1], False
                    self.recoveries += 1
            step = previous.inverse() @ T_odom_base
            miss = T_prev_curr_guess.inverse() @ step
            d_xy, d_theta = math.hypot(miss.x, miss.y), abs(miss.theta)
            off_wheel = sigma is not None and (d_xy > g * sigma[0] or d_theta > g * sigma[1])
            if g > 0 and off_wheel and (poor or fit is None):
                fallback = True
                self.fallbacks += 1
                T_odom_base = previous @ T_prev_curr_guess
            # every disagreement counts, failures too: the scale must not shrink onto itself
            self._disagreement.append((d_xy, d_theta))
            if fallback:
                logger.debug(
                    "scan %d: registration off the wheel by %.2f m %.1f°: wheel taken",
                    self.scans,
                    d_xy,
                    math.degrees(d_theta),
                )
        kiss.last_pose = se2_to_matrix4(T_odom_base)
        kiss.last_delta = _planar(se2_to_matrix4(previous.inverse() @ T_odom_base))
        self.scans += 1
        if polish and not fallback:
            self._update_line_map(points_map, T_odom_base)
        if startup:
            self._rebuild_startup_map(points_map, T_odom_base)
        return OdometryStep(
            T_odom_base=T_odom_base,
            points_query=points_query,
            points_map=points_map,
            confidence=confidence,
            weak_direction=weak,
            fallback=fallback,
            poor_fit=poor,
            inlier_ratio=inlier_ratio,
        )

    def _polishing(self) -> bool:
        """Whether this scan's registration is polished point-to-line: always with
        `point_to_line`, else during the start-up (`startup_polish`) while the polish's map
        is not yet full; KISS-ICP's map then holds as many scans, kept apart by the same
        spacing, so its surfaces are no longer one scan's sparse points."""
        c = self.config
        return c.point_to_line or (c.startup_polish and len(self._line_scans) < c.line_map_scans)

    def _rebuild_startup_map(self, points_map: NDArray[np.float64], T_odom_base: SE2) -> None:
        """KISS-ICP's map from the start-up's scans at their polished poses: `register_frame`
        added this scan at its own (biased) pose, and the registration after the start-up
        would go back onto that map. The scans the polish's map kept stand for the start-up
        (a robot standing still adds nothing new, and the rebuild stays bounded by
        `line_map_scans`), plus this one; once the start-up is over they are dropped."""
        scan = (points_map, se2_to_matrix4(T_odom_base))
        if self._last_line_pose is T_odom_base:  # the polish's map kept this scan
            self._startup_scans.append(scan)
        local_map = self._kiss.local_map
        local_map.clear()
        for points, pose in [*self._startup_scans, scan]:
            local_map.update(points, pose)
        if not self._polishing():
            self._startup_scans = []

    def _polish(self, points_map: NDArray[np.float64], T_start: SE2):
        c = self.config
        assert self._line_map is not None
        return align_point_to_line(
            points_map[:, :2],
            self._line_map,
            T_start,
            max_distance_m=c.line_max_distance_m,
            huber_m=c.line_huber_m,
            iterations=10,
            # steps a tenth of a millimetre and a few thousandths of a degree change nothing
            # next to centimetre residuals; KISS-ICP's start is within a voxel
            tolerance_m=5e-4,
            tolerance_rad=5e-5,
        )

    def _recover(
        self,
        points_map: NDArray[np.float64],
        T_wheel: SE2,
        gate_sigmas: float,
        sigma: tuple[float, float],
    ) -> tuple[SE2, tuple[float, float, float]] | None:
        """A poorly fitted registration searched again: the best placement against the
        polish's map anywhere the wheel gate allows (its σ times the gate, around the wheel's
        prediction), polished; returned with its fit when that fit is not poor. ICP settles
        in the nearest minimum; where it was the wrong one (a fast turn, a start between two
        walls), correlative matching scores every placement of the window."""
        c = self.config
        assert self._line_map is not None
        if self._line_grid is None:
            self._line_grid = CorrelativeGrid(self._line_map.xy, c.voxel_size_m)
        peaks = correlative_search(
            points_map[:, :2],
            self._line_grid,
            T_wheel,
            gate_sigmas * sigma[0] + c.voxel_size_m,
            gate_sigmas * sigma[1],
            peaks=1,
        )
        if not peaks:
            return None
        polished = self._polish(points_map, peaks[0].T)
        if not polished.usable:
            return None
        fit = self._fit(points_map, polished)
        if self._is_poor(fit):
            return None
        return polished.T, fit

    def _fit(self, points_map: NDArray[np.float64], polished) -> tuple[float, float, float]:
        """Residual σ (m), inlier share and weakest-direction σ (m) of a polish, always as
        `align_point_to_line`'s defaults measure them (nearest map point, 5 cm Huber): the
        loop closures' polish, which `typical_fit` is the yardstick of. With the defaults the
        polish's own figures are those; otherwise its answer is measured again in them."""
        c = self.config
        if c.line_huber_m == DEFAULT_HUBER_M and c.line_anchor == "nearest":
            return (
                polished.residual_sigma_m,
                polished.inliers / len(points_map),
                _weakest_sigma(polished),
            )
        assert self._line_map is not None
        nearest = dataclasses.replace(self._line_map, anchors=self._line_map.xy)
        terms = inlier_terms(points_map[:, :2], nearest, polished.T, c.line_max_distance_m)
        sigma = terms.residual_sigma_m
        weakest = math.nan
        if len(terms.weights) >= 10 and math.isfinite(sigma):
            covariance = sigma**2 * np.linalg.pinv(terms.information)[:2, :2]
            weakest = math.sqrt(max(float(np.linalg.eigvalsh(covariance)[-1]), 0.0))
        return sigma, len(terms.weights) / len(points_map), weakest

    def typical_fit(self) -> tuple[float, float, float] | None:
        """Median residual σ (m), inlier share and weakest-direction σ (m) of the polish so
        far, None before warm-up: what a correct registration looks like with this sensor."""
        if len(self._fits) < _GATE_WARMUP:
            return None
        residual, inliers, weakest = self._fits.median()
        return float(residual), float(inliers), float(weakest)

    def _poor_fit(self, fit: tuple[float, float, float]) -> bool:
        """A polish that fits worse than this log's typical registration: residual above 3x
        the median so far, or fewer than half the median share of inliers (a registration
        off the wheel that fits as well as usual is believed: the wheel slipped)."""
        self._fits.append(fit)
        return self._is_poor(fit)

    def _is_poor(self, fit: tuple[float, float, float]) -> bool:
        if len(self._fits) < _GATE_WARMUP:
            return False
        residual, inliers, _ = fit
        typical = self._fits.median()
        return not (residual <= 3.0 * typical[0]) or inliers < 0.5 * typical[1]

    def _update_line_map(self, points: NDArray[np.float64], T_odom_base: SE2) -> None:
        """Keep the scan for the polish when it moved or turned enough since the last kept."""
        c = self.config
        if self._last_line_pose is not None:
            moved = self._last_line_pose.inverse() @ T_odom_base
            if math.hypot(moved.x, moved.y) < c.line_map_spacing_m and abs(
                moved.theta
            ) < math.radians(c.line_map_turn_deg):
                return
        self._last_line_pose = T_odom_base
        self._line_scans.append(T_odom_base @ points[:, :2])
        xy = np.concatenate(self._line_scans)
        self._line_map = line_map(xy, anchor=c.line_anchor) if len(xy) >= 3 else None
        self._line_grid = None  # built again on the next recovery
