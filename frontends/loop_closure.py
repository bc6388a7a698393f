"""Scan-matched loop closures: candidate search and verification with KISS-ICP.

Candidates are earlier keyframes near the back-end's current estimate of the new keyframe
(never ground truth), older than a minimum keyframe gap, nearest first. Each is verified by
`kiss_icp.registration.Registration.align_points_to_map` of the new keyframe's scan against a
`VoxelHashMap` of the candidate's neighbourhood (its scan and a few neighbours', placed by the
front-end's odometry), started from the back-end's relative estimate: first with coarse voxels
(a wide basin for the estimate's drift), then fine ones. KISS-ICP returns only a pose, so the
acceptance test is ours: inlier ratio and residual at a distance threshold, agreement with the
prior, a scan geometry that constrains every direction (aisles alias along their axis), and
uniqueness: no different pose within a few metres may fit as well (a road's lookalike
stretch, the next aisle), every placement there scored by correlative matching. The accepted
pose is polished point-to-line (`frontends.point_to_line`); the closure's covariance is that
fit's `σ_r² H⁻¹` scaled by a factor calibrated against ground truth, or (opt-in,
`map_smear`) the fit's `σ_r² H⁻¹` plus the smear of the odometry-placed local map
(`frontends.closure_noise`), or the covariance that covers both; on the wide search, the
scaled one.

Measured on campus/long_loop with a 30 m lidar (odometry drifts 1.3 m before the loop closes):
with KISS-ICP's pose alone the true closures failed the inlier test and 71 closures were
accepted, all 71 a lookalike stretch of road 3.5 m off with a prior disagreement at the 1.5 m
limit. With the point-to-line polish the true closures pass, the back-end's estimate is
corrected and the lookalikes then fail the prior test: 896 accepted, 0 false, with or without
the uniqueness test. The uniqueness test is a second guard: in a run where the polish
converged less often it rejected 120 candidates, all of them false; on warehouse/aisles it
rejects 19 true closures and no false one (closed revisits 69 -> 64 of 88).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from frontends.closure_noise import covering_covariance, map_smear_covariance
from frontends.config import LoopClosureConfig
from frontends.correlative import CorrelativeGrid, correlative_search, score_placement
from frontends.keyframes import Keyframe
from frontends.odometry import se2_to_matrix4
from frontends.point_to_line import (
    LineAlignment,
    LineMap,
    align_point_to_line,
    inlier_terms,
    line_map,
)
from linslam.se2 import SE2, compose_batch, inverse_batch

logger = logging.getLogger(__name__)


_CACHED_MAPS = 256
_CHI2_3_999 = 16.27  # χ² with 3 degrees of freedom, 99.9 %
_POLISH_GATE_M = 0.3  # `align_point_to_line`'s default correspondence distance


class _LocalMap:
    """A candidate's neighbourhood in its frame; each form of it built on first use (the
    simulated path matches against KISS-ICP voxel maps, the wide search against the
    correlative grid, both polish against the line map)."""

    def __init__(
        self,
        xy: NDArray[np.float64],
        config: LoopClosureConfig,
        max_range_m: float,
        sources: NDArray[np.intp] | None = None,
        poses: dict[int, NDArray[np.float64]] | None = None,
    ):
        self.xy = xy
        self.sources = sources  # the keyframe each point came from
        self.poses = poses  # each of those keyframes' pose in the candidate's frame
        self._config = config
        self._max_range_m = max_range_m
        self._built: dict[str, object] = {}

    def _once(self, name: str, build):
        if name not in self._built:
            self._built[name] = build()
        return self._built[name]

    @property
    def points(self) -> NDArray[np.float64]:
        return np.column_stack([self.xy, np.zeros(len(self.xy))])

    @property
    def coarse(self) -> VoxelHashMap:
        return self._once("coarse", lambda: self._voxel_map(self._config.coarse_voxel_m))

    @property
    def fine(self) -> VoxelHashMap:
        return self._once("fine", lambda: self._voxel_map(self._config.fine_voxel_m))

    @property
    def tree(self) -> cKDTree | None:
        return self._once("tree", lambda: cKDTree(self.xy) if len(self.xy) else None)

    @property
    def lines(self) -> LineMap | None:
        return self._once("lines", lambda: line_map(self.xy) if len(self.xy) >= 3 else None)

    @property
    def grid(self) -> CorrelativeGrid:
        return self._once("grid", lambda: CorrelativeGrid(self.xy, self._config.fine_voxel_m))

    def _voxel_map(self, voxel: float) -> VoxelHashMap:
        voxel_map = VoxelHashMap(
            voxel_size=voxel, max_distance=4.0 * self._max_range_m, max_points_per_voxel=20
        )
        voxel_map.add_points(self.points)
        return voxel_map


@dataclass(frozen=True)
class LoopVerdict:
    """One verified candidate `i` (earlier) for keyframe `k`, with its scores.

    `T_ik_prior`: the back-end's relative estimate; `T_ik`: the registered one.
    `reason`: "accepted", or the first test that failed ("inliers", "rmse", "prior",
    "degenerate", "ambiguous"; on the wide search also "unconverged").
    """

    i: int
    k: int
    distance_m: float
    T_ik_prior: SE2
    T_ik: SE2
    inlier_ratio: float
    rmse_m: float
    prior_translation_m: float
    prior_rotation_deg: float
    confidence: float
    reason: str
    covariance: NDArray[np.float64] | None = None  # (3, 3) of T_ik, from the registration
    # σ_r² H⁻¹ of the point-to-line refinement, before the calibrated scale and floor
    registration_covariance: NDArray[np.float64] | None = None
    # where the candidate came from: "estimate" (near the back-end's estimate) or "place"
    # (`frontends.place_recognition`, whose guess `T_ik_prior` then is)
    source: str = "estimate"

    @property
    def accepted(self) -> bool:
        return self.reason == "accepted"


def _weakest(covariance: NDArray[np.float64]) -> float:
    return math.sqrt(max(float(np.linalg.eigvalsh(covariance[:2, :2])[-1]), 0.0))


def find_loop_candidates(
    estimate: NDArray[np.float64],
    k: int,
    config: LoopClosureConfig,
    radius_m: float | NDArray[np.float64] | None = None,
) -> list[tuple[int, float]]:
    """Earlier keyframes `i ≤ k - min_keyframe_gap` within `radius_m` (default: the config's;
    an array: one radius per keyframe) of keyframe `k` in the `(N, 3)` estimate, nearest
    first, at most `max_candidates`: `(i, distance_m)` pairs. With a search radius given
    (an uncertain estimate), candidates are spread out: none within `local_map_keyframes` of
    one taken, whose local map already covers it."""
    last = k - config.min_keyframe_gap
    if last < 0:
        return []
    radius = config.radius_m if radius_m is None else radius_m
    offsets = estimate[: last + 1, :2] - estimate[k, :2]
    distance = np.hypot(offsets[:, 0], offsets[:, 1])
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(estimate),))
    near = np.flatnonzero(distance < radius[: last + 1])
    order = near[np.argsort(distance[near], kind="stable")]
    if radius_m is None:
        order = order[: config.max_candidates]
        return [(int(i), float(distance[i])) for i in order]
    taken: list[int] = []
    for i in order:
        if all(abs(int(i) - j) > 2 * config.local_map_keyframes for j in taken):
            taken.append(int(i))
        if len(taken) == config.max_candidates:
            break
    return [(i, float(distance[i])) for i in taken]


class LoopClosureVerifier:
    """Registers a keyframe's scan against a candidate's local map and scores the result."""

    def __init__(self, config: LoopClosureConfig, max_range_m: float, threads: int = 1):
        self.config = config
        self._max_range_m = max_range_m
        self._registration = Registration(
            max_num_iterations=100, convergence_criterion=1e-4, max_num_threads=threads
        )
        # local maps depend only on the front-end's odometry, so they are built once per
        # (candidate, newest neighbour) and reused while later keyframes revisit the place
        self._maps: OrderedDict[tuple[int, int], _LocalMap] = OrderedDict()

    def _local_map(self, keyframes: list[Keyframe], i: int, last: int) -> _LocalMap:
        """The map of keyframes around `i` (not past `last`), in `i`'s frame.

        Neighbours are placed by the front-end's own odometry, which is locally accurate
        whatever the back-end's estimate is (a distorted estimate would smear the map into
        ghost copies that a wrong alignment matches as well as the right one).
        """
        m = self.config.local_map_keyframes
        hi = min(last, i + m)
        key = (i, hi)
        if key in self._maps:
            self._maps.move_to_end(key)
            return self._maps[key]
        T_i_odom = keyframes[i].T_odom_base.inverse()
        members = range(max(0, i - m), hi + 1)
        poses = {j: T_i_odom @ keyframes[j].T_odom_base for j in members}
        parts = [poses[j] @ keyframes[j].points_map[:, :2] for j in members]
        sources = np.repeat(np.array(members), [len(part) for part in parts])
        local = _LocalMap(
            np.concatenate(parts),
            self.config,
            self._max_range_m,
            sources,
            {j: pose.as_array() for j, pose in poses.items()},
        )
        self._maps[key] = local
        if len(self._maps) > _CACHED_MAPS:
            self._maps.popitem(last=False)
        return local

    def verify_wide(
        self,
        keyframes: list[Keyframe],
        estimate: NDArray[np.float64],
        i: int,
        k: int,
        prior_covariance: NDArray[np.float64],
        typical_fit: tuple[float, float, float],
        calibrated: bool = True,
        guess: SE2 | None = None,
    ) -> LoopVerdict:
        """Verify candidate `i` for keyframe `k` by correlative matching within 3σ of the
        back-end's relative estimate (`prior_covariance`, 3x3 in `k`'s frame), its best
        placement and the aliases that score nearly as well polished point-to-line;
        `typical_fit` is the odometry's median (residual σ m, inlier share,
        weakest-direction σ m). The window also spans the search radius, so matches beyond
        3σ are seen (and teach the noise scale) but only those within the prior's χ²₃
        99.9 % bound are accepted, once the covariance is `calibrated` (its scale learnt
        from earlier matches). A `guess` (place recognition's) replaces the estimate's
        relative pose, `prior_covariance` then its uncertainty and the window is 3σ of it."""
        c = self.config
        sigma_xy = math.sqrt(max(float(np.linalg.eigvalsh(prior_covariance[:2, :2])[-1]), 0.0))
        reach = c.radius_m if guess is None else 0.0
        window_m = min(3.0 * sigma_xy + reach, c.max_window_m)
        window_rad = min(3.0 * math.sqrt(max(float(prior_covariance[2, 2]), 0.0)), math.pi)
        prior = (
            SE2.from_array(compose_batch(inverse_batch(estimate[i]), estimate[k]))
            if guess is None
            else guess
        )
        scan = keyframes[k].points_map[:, :2]
        local = self._local_map(keyframes, i, k - c.min_keyframe_gap)
        if len(scan) < 10 or local.lines is None:
            return self._verdict(
                i, k, estimate, prior, prior, 0.0, math.inf, keyframes[k].confidence
            )
        # the search scores the scan as KISS-ICP registers it (1.5 voxels apart: points
        # closer than a grid cell add nothing to a placement's score), the polish every point
        query = keyframes[k].points_query[:, :2]
        searched = query if len(query) >= 10 else scan
        peaks = correlative_search(
            searched,
            local.grid,
            prior,
            window_m,
            window_rad,
            peaks=3,
            separation_m=c.ambiguity_distance_m,
        )
        residual, inliers, weakest = typical_fit
        fits = []
        for peak in peaks:
            polished = align_point_to_line(
                scan, local.lines, peak.T, iterations=10, tolerance_m=5e-4, tolerance_rad=5e-5
            )
            if polished.usable:
                score = score_placement(searched, local.grid, polished.T)
                fits.append((polished.inliers / len(scan), polished, score))
        if not fits:
            return self._verdict(
                i, k, estimate, prior, prior, 0.0, math.inf, keyframes[k].confidence
            )
        # the best is the polished placement the search's own (exact) objective scores best,
        # not the one with most points within the polish's 0.3 m gate: sliding along a
        # corridor brings more points within it while they fit worse (docs/decisions.md)
        fits.sort(key=lambda f: -f[2])
        ratio, best, _ = fits[0]
        dev = prior.inverse() @ best.T
        # the polish may leave the window by its own correspondence gate at most
        outside = math.hypot(dev.x, dev.y) > window_m + _POLISH_GATE_M or abs(
            dev.theta
        ) > window_rad + math.radians(1.0)
        # and the registered pose must agree with the prior as its uncertainty says (χ²₃
        # 99.9 %): an alias along a corridor is off by more than the drift explains
        raw = best.covariance()
        e = dev.as_array()
        mahalanobis = float(e @ np.linalg.solve(prior_covariance + self._covariance(raw), e))
        # the tests in order: fit, geometry, uniqueness, and last the prior, so that a
        # "prior" verdict is a match that passed everything else (what the noise scale learns)
        if not best.converged:
            # still moving after the polish's iterations: not a minimum, so neither its pose
            # nor its σ_r² H⁻¹ describes one (correspondences sliding along a weak direction)
            reason = "unconverged"
        elif best.residual_sigma_m > c.fit_residual_factor * residual:
            reason = "rmse"
        elif ratio < c.fit_inlier_factor * inliers:
            reason = "inliers"
        elif (
            keyframes[k].confidence < c.min_confidence
            or _weakest(raw) > c.fit_weakest_factor * weakest
        ):
            # a direction the match barely constrains (a corridor, a row of doors) is where
            # a place's lookalike sits: weaker than the odometry's usual registrations is out
            reason = "degenerate"
        elif any(
            other >= ratio - c.ambiguity_margin
            and self._distinct(best, p)
            and p.residual_sigma_m <= c.fit_residual_factor * residual
            for other, p, _ in fits[1:]
        ):
            reason = "ambiguous"
        elif outside or (calibrated and mahalanobis > _CHI2_3_999):
            reason = "prior"
        else:
            reason = "accepted"
        verdict = LoopVerdict(
            i=i,
            k=k,
            distance_m=float(np.hypot(*(estimate[k, :2] - estimate[i, :2]))),
            T_ik_prior=prior,
            T_ik=best.T,
            inlier_ratio=ratio,
            rmse_m=best.residual_sigma_m,
            prior_translation_m=math.hypot(dev.x, dev.y),
            prior_rotation_deg=math.degrees(abs(dev.theta)),
            confidence=keyframes[k].confidence,
            reason=reason,
        )
        raw = best.covariance()
        return dataclasses.replace(
            verdict, covariance=self._covariance(raw), registration_covariance=raw
        )

    def _distinct(self, best: LineAlignment, other: LineAlignment) -> bool:
        """`other` is a different minimum from `best`: beyond the χ²₃ 99.9 % bound of the
        covariance `best` would claim as a closure. A fixed distance misjudges both ways:
        along a corridor's axis a closure claims a few centimetres while its next minimum
        lies half a metre away, and a weak fit's own spread can exceed that distance."""
        e = (best.T.inverse() @ other.T).as_array()
        covariance = self._covariance(best.covariance())
        return float(e @ np.linalg.solve(covariance, e)) > _CHI2_3_999

    def _align(
        self, points: NDArray[np.float64], voxel_map: VoxelHashMap, T: NDArray, voxel: float
    ) -> NDArray[np.float64]:
        return self._registration.align_points_to_map(
            points=points,
            voxel_map=voxel_map,
            initial_guess=T,
            max_correspondance_distance=1.5 * voxel,
            kernel=0.5 * voxel,
        )

    def verify(
        self,
        keyframes: list[Keyframe],
        estimate: NDArray[np.float64],
        i: int,
        k: int,
        step_covariances: Sequence[NDArray[np.float64]] | None = None,
        step_correlation: NDArray[np.float64] | None = None,
    ) -> LoopVerdict:
        """Verify candidate `i` for keyframe `k` given the back-end's `(N, 3)` estimate.

        A keyframe whose scan geometry cannot fix every direction (`min_confidence`) is
        never accepted, so it is not registered: its verdict is "degenerate" without scores
        (the registration would only tell which other test it fails too).
        `step_covariances[s - 1]`: the odometry step `s-1 -> s`'s covariance, for the
        closure's map smear (`frontends.closure_noise`), `step_correlation` the correlation of
        consecutive steps' errors; None: the scaled registration's covariance."""
        c = self.config
        prior = SE2.from_array(compose_batch(inverse_batch(estimate[i]), estimate[k]))
        if keyframes[k].confidence < c.min_confidence:
            verdict = self._verdict(
                i, k, estimate, prior, prior, 0.0, math.inf, keyframes[k].confidence
            )
            return dataclasses.replace(verdict, reason="degenerate")
        local = self._local_map(keyframes, i, k - c.min_keyframe_gap)
        query = keyframes[k].points_query
        if len(query) == 0 or local.tree is None:
            return self._verdict(
                i, k, estimate, prior, prior, 0.0, math.inf, keyframes[k].confidence
            )
        T = se2_to_matrix4(prior)
        T = self._align(query, local.coarse, T, c.coarse_voxel_m)
        T = self._align(query, local.fine, T, c.fine_voxel_m)
        T_ik = SE2.from_matrix(T)
        raw = None
        if c.point_to_line and local.lines is not None:
            refined = align_point_to_line(keyframes[k].points_map[:, :2], local.lines, T_ik)
            # unconverged (15 % on the office: correspondences switching back and forth,
            # median 0.9 mm, at most 7 mm) keep KISS-ICP's pose and the fixed σ: measured,
            # taking them too made the office loop's ATE worse (45 -> 53 mm)
            if refined.converged:
                T_ik = refined.T
                raw = refined.covariance()

        inlier_ratio, rmse = self._score(query, local, T_ik)
        verdict = self._verdict(
            i, k, estimate, prior, T_ik, inlier_ratio, rmse, keyframes[k].confidence
        )
        unique = (
            self._ambiguous if c.uniqueness_search == "correlative" else self._ambiguous_by_shifts
        )
        if verdict.accepted and c.ambiguity_shifts_m and unique(query, local, T_ik):
            verdict = dataclasses.replace(verdict, reason="ambiguous")
        if raw is not None:
            covariance = self._covariance(raw)
            if c.map_smear and step_covariances is not None:
                smeared = self._smeared_covariance(
                    keyframes[k], local, i, T_ik, raw, step_covariances, step_correlation
                )
                # "cover": the fitted scale's and the run's own smear, whichever is larger
                # in each direction (`closure_noise.covering_covariance`)
                covariance = (
                    covering_covariance(covariance, smeared) if c.map_smear == "cover" else smeared
                )
            verdict = dataclasses.replace(
                verdict, covariance=covariance, registration_covariance=raw
            )
        return verdict

    def _smeared_covariance(
        self,
        keyframe: Keyframe,
        local: _LocalMap,
        i: int,
        T_ik: SE2,
        registration: NDArray[np.float64],
        step_covariances: Sequence[NDArray[np.float64]],
        step_correlation: NDArray[np.float64] | None,
    ) -> NDArray[np.float64]:
        """`σ_r² H⁻¹` plus the local map's smear (`frontends.closure_noise`) plus the floors."""
        assert local.lines is not None and local.sources is not None and local.poses is not None
        terms = inlier_terms(keyframe.points_map[:, :2], local.lines, T_ik)
        smear = map_smear_covariance(
            terms, local.xy, local.sources, i, local.poses, step_covariances, step_correlation
        )
        return self._covariance(registration, scale=1.0) + smear

    def _score(
        self, query: NDArray[np.float64], local: _LocalMap, T_ik: SE2
    ) -> tuple[float, float]:
        """Inlier ratio and inlier RMSE of the query points moved by `T_ik`."""
        assert local.tree is not None
        moved = T_ik @ query[:, :2]
        distance, _ = local.tree.query(moved, distance_upper_bound=self.config.inlier_distance_m)
        inliers = np.isfinite(distance)
        rmse = float(np.sqrt(np.mean(distance[inliers] ** 2))) if inliers.any() else math.inf
        return float(inliers.mean()), rmse

    def _ambiguous(self, query: NDArray[np.float64], local: _LocalMap, T_ik: SE2) -> bool:
        """The uniqueness test: no clearly different pose (at least `ambiguity_distance_m`
        from `T_ik`) within `max(ambiguity_shifts_m)` of it along each axis, at the headings a
        registration from there could reach, may fit about as well (inlier ratio within
        `ambiguity_margin` of the closure's, residual within `max_rmse_m`): a road's lookalike
        stretch, the next aisle, a tree row. Every placement of that window is scored by
        correlative matching against the local map (exact branch and bound,
        `frontends.correlative`); those that score nearly as well as the best, away from
        `T_ik`, are registered (fine voxels) and scored as the closure was. One search
        instead of registrations from shifted starts (`_ambiguous_by_shifts`, the config's
        `uniqueness_search: shifts`): every placement of the window is seen, not only where
        8 starts settle, for a fraction of their time (docs/decisions.md)."""
        c = self.config
        best, _ = self._score(query, local, T_ik)
        # the headings a registration from a shifted start can settle at: those that move the
        # scan's far points (90th percentile of range) by at most its coarse correspondence
        # distance (1.5 voxels), within the prior test's bound
        reach = float(np.percentile(np.hypot(query[:, 0], query[:, 1]), 90))
        window_rad = min(
            1.5 * c.coarse_voxel_m / max(reach, c.coarse_voxel_m),
            math.radians(c.max_prior_rotation_deg),
        )
        peaks = correlative_search(
            query[:, :2],
            local.grid,
            T_ik,
            max(c.ambiguity_shifts_m),
            window_rad,
            # the closure's own peak and the two best at least `ambiguity_distance_m` from
            # every better one: an alias that fits within the margin scores near the best, above
            # the ~0.8 of the closure's own peak at that distance along a corridor or road
            peaks=3,
            separation_m=c.ambiguity_distance_m,
        )
        for peak in peaks:
            if math.hypot(peak.T.x - T_ik.x, peak.T.y - T_ik.y) < c.ambiguity_distance_m:
                continue
            T = self._align(query, local.fine, se2_to_matrix4(peak.T), c.fine_voxel_m)
            if self._alias(query, local, T_ik, SE2.from_matrix(T), best):
                return True
        return False

    def _alias(
        self,
        query: NDArray[np.float64],
        local: _LocalMap,
        T_ik: SE2,
        other: SE2,
        best: float,
    ) -> bool:
        """`other` is a clearly different pose (at least `ambiguity_distance_m` from `T_ik`)
        that fits about as well as the closure's inlier ratio `best`."""
        c = self.config
        if math.hypot(other.x - T_ik.x, other.y - T_ik.y) < c.ambiguity_distance_m:
            return False
        ratio, rmse = self._score(query, local, other)
        return ratio >= best - c.ambiguity_margin and rmse <= c.max_rmse_m

    def _ambiguous_by_shifts(self, query: NDArray[np.float64], local: _LocalMap, T_ik: SE2) -> bool:
        """The uniqueness test before issue 13's speed work: registrations (coarse, then
        fine voxels) started from `T_ik` shifted by `ambiguity_shifts_m` along each axis
        must not settle on a clearly different pose that fits about as well."""
        c = self.config
        best, _ = self._score(query, local, T_ik)
        for shift in c.ambiguity_shifts_m:
            for dx, dy in ((shift, 0.0), (-shift, 0.0), (0.0, shift), (0.0, -shift)):
                start = SE2(T_ik.x + dx, T_ik.y + dy, T_ik.theta)
                T = self._align(query, local.coarse, se2_to_matrix4(start), c.coarse_voxel_m)
                T = self._align(query, local.fine, T, c.fine_voxel_m)
                if self._alias(query, local, T_ik, SE2.from_matrix(T), best):
                    return True
        return False

    def _covariance(
        self, registration: NDArray[np.float64], scale: float | None = None
    ) -> NDArray[np.float64]:
        """The registration's covariance (times `scale`, default the config's) with the
        floor added (discretisation)."""
        c = self.config
        scale = c.covariance_scale if scale is None else scale
        floor = np.diag(
            [
                c.sigma_xy_floor_m**2,
                c.sigma_xy_floor_m**2,
                math.radians(c.sigma_theta_floor_deg) ** 2,
            ]
        )
        cov = scale * registration + floor
        return 0.5 * (cov + cov.T)

    def _verdict(
        self,
        i: int,
        k: int,
        estimate: NDArray[np.float64],
        prior: SE2,
        T_ik: SE2,
        inlier_ratio: float,
        rmse: float,
        confidence: float,
    ) -> LoopVerdict:
        """The acceptance test, in order: overlap, residual, agreement with the prior, geometry."""
        c = self.config
        dev = prior.inverse() @ T_ik
        dt, dtheta = math.hypot(dev.x, dev.y), math.degrees(abs(dev.theta))
        if inlier_ratio < c.min_inlier_ratio:
            reason = "inliers"
        elif rmse > c.max_rmse_m:
            reason = "rmse"
        elif dt > c.max_prior_translation_m or dtheta > c.max_prior_rotation_deg:
            reason = "prior"
        elif confidence < c.min_confidence:
            reason = "degenerate"
        else:
            reason = "accepted"
        logger.debug(
            "loop candidate %d -> %d: inliers %.2f rmse %.3f m prior %.2f m %.1f° conf %.2f: %s",
            i,
            k,
            inlier_ratio,
            rmse,
            dt,
            dtheta,
            confidence,
            reason,
        )
        return LoopVerdict(
            i=i,
            k=k,
            distance_m=float(np.hypot(*(estimate[k, :2] - estimate[i, :2]))),
            T_ik_prior=prior,
            T_ik=T_ik,
            inlier_ratio=inlier_ratio,
            rmse_m=rmse,
            prior_translation_m=dt,
            prior_rotation_deg=dtheta,
            confidence=confidence,
            reason=reason,
        )

    def covariance(self) -> NDArray[np.float64]:
        """3x3 covariance of an accepted `T_ik` (calibrated against ground truth)."""
        s_xy, s_t = self.config.sigma_xy_m, math.radians(self.config.sigma_theta_deg)
        return np.diag([s_xy**2, s_xy**2, s_t**2])
