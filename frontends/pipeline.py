"""The front-end: scans in, keyframes and constraints out, into any back-end.

`FrontEnd.process_scan` registers each scan with KISS-ICP (seeded by wheel odometry when
given), makes a keyframe when the robot moved or turned enough, sends the keyframe with its
odometry covariance to the back-end, then looks for loop closures near the back-end's current
estimate and, where those close nothing, among the places that look alike
(`frontends.place_recognition`, which needs no estimate), and sends the verified ones (and,
for ablations, labelled false ones). The back-end is
anything with the `BackEnd` protocol; `OdometryOnlyBackEnd` chains the odometry, the baseline
and what the offline command uses when no solver is wanted.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from frontends.config import FrontEndConfig
from frontends.false_loops import FalseLoopInjector, LoopClosure
from frontends.keyframes import Keyframe, Keyframer
from frontends.loop_closure import (
    _CHI2_3_999,
    _POLISH_GATE_M,
    LoopClosureVerifier,
    LoopVerdict,
    find_loop_candidates,
)
from frontends.place_recognition import PlaceRecognizer
from frontends.point_to_line import LineMap, line_map
from frontends.relative_uncertainty import RelativeUncertainty
from frontends.scan_registrar import RegisteredScan, ScanRegistrar
from frontends.uncertainty import CausalOdometrySplit, OdometryNoiseModel, RegistrationNoise
from linslam.errors import InputError, LinslamError
from linslam.graph import EdgeKind, PoseGraph
from linslam.outliers.options import Verdict
from linslam.se2 import SE2, compose_batch, inverse_batch

logger = logging.getLogger(__name__)

#: closures needed before their NEES sets the odometry's noise scale (a median of fewer
#: would follow single closures)
_CALIBRATION_CLOSURES = 10
#: `KissOdometry.wheel_sigma` over one axis's σ: 1.4826 · √(2 ln 2) (the median of a 2-D
#: isotropic Gaussian's norm is σ √(2 ln 2))
_RAYLEIGH_MEDIAN_OVER_MAD = 1.4826 * math.sqrt(2.0 * math.log(2.0))


class BackEnd(Protocol):
    """What the front-end drives. Covariances are 3x3 over `(x, y, θ)` of the transform."""

    def add_keyframe(self, T_prev_new: SE2, covariance: np.ndarray) -> int: ...

    def add_constraint(
        self, i: int, k: int, T_ik: SE2, covariance: np.ndarray, kind: EdgeKind
    ) -> int | None: ...

    def estimate(self) -> np.ndarray: ...


class OdometryOnlyBackEnd:
    """Chains the odometry; loop closures are stored and ignored. The first keyframe is the
    origin (its `T_prev_new` is ignored, as the protocol says)."""

    def __init__(self) -> None:
        self._poses: list[NDArray[np.float64]] = []
        self.constraints: list[tuple[int, int, SE2, np.ndarray, EdgeKind]] = []

    def add_keyframe(self, T_prev_new: SE2, covariance: np.ndarray) -> int:
        if not self._poses:
            self._poses.append(np.zeros(3))
        else:
            self._poses.append(compose_batch(self._poses[-1], T_prev_new.as_array()))
        return len(self._poses) - 1

    def add_constraint(
        self, i: int, k: int, T_ik: SE2, covariance: np.ndarray, kind: EdgeKind
    ) -> None:
        self.constraints.append((i, k, T_ik, covariance, kind))

    def estimate(self) -> np.ndarray:
        return np.array(self._poses).reshape(-1, 3)


@dataclass(frozen=True)
class OdometryConstraint:
    """The relative pose of keyframe `k` in keyframe `i = k - 1`'s frame."""

    i: int
    k: int
    T_ik: SE2
    covariance: NDArray[np.float64]
    # the odometry's disagreement (x, y, θ) with the point-to-line fit of the step
    # (`RegistrationNoise`), from which `frontends.uncertainty.auxiliary_odometry` splits the
    # covariance into map drift and registration errors; None: the covariance is not the
    # fit's (warming up, no usable fit)
    disagreement: NDArray[np.float64] | None = None
    # the part of `covariance` independent of the neighbouring steps whatever the split: a
    # degenerate scan's weak direction (the wheel's), the excess of poorly fitted scans
    independent: NDArray[np.float64] = field(default_factory=lambda: np.zeros((3, 3)))


@dataclass
class FrontEndTimings:
    """Wall-clock seconds spent, for the speed report."""

    odometry_s: float = 0.0
    loop_closure_s: float = 0.0
    backend_s: float = 0.0


@dataclass(frozen=True)
class ScanResult:
    """What one scan produced: its odometry pose, the keyframe made (if any) and the closures
    sent to the back-end."""

    t_s: float
    T_odom_base: SE2
    confidence: float
    keyframe: int | None
    closures: tuple[LoopClosure, ...] = ()


@dataclass
class FrontEnd:
    """Consumes scans one at a time and drives a `BackEnd`."""

    config: FrontEndConfig
    backend: BackEnd
    keyframes: list[Keyframe] = field(default_factory=list)
    odometry_constraints: list[OdometryConstraint] = field(default_factory=list)
    candidates: list[LoopVerdict] = field(default_factory=list)
    closures: list[LoopClosure] = field(default_factory=list)
    scan_times_s: list[float] = field(default_factory=list)
    scan_poses: list[NDArray[np.float64]] = field(default_factory=list)
    scan_confidence: list[float] = field(default_factory=list)
    timings: FrontEndTimings = field(default_factory=FrontEndTimings)

    def __post_init__(self) -> None:
        c = self.config
        # the keyframes and their steps' fits are made with the registration (as in a
        # `sim.harness.overlap` worker), so both paths compute the same in the same order
        self._registrar = ScanRegistrar(
            c.odometry, c.keyframes, step_fits=c.uncertainty.from_registration
        )
        # the odometry's state after the newest scan (`RegisteredScan`)
        self._wheel_sigma: tuple[float, float] | None = None
        self._typical_fit: tuple[float, float, float] | None = None
        self._fallbacks = 0
        self._keyframer = Keyframer(c.keyframes)
        self._noise = OdometryNoiseModel(c.uncertainty, c.odometry.degenerate_confidence)
        self._verifier = LoopClosureVerifier(
            c.loop_closure, c.odometry.max_range_m, threads=c.odometry.threads
        )
        self._injector = FalseLoopInjector(c.false_loops)
        self._places: PlaceRecognizer | None = None  # built at the first search
        self._place_covariance = np.zeros((3, 3))
        self._last_t_s: float | None = None
        self._weakest: tuple[float, NDArray[np.float64]] | None = None
        # how well the back-end knows the newest keyframe relative to each earlier one (the
        # chain and the closures in the solver): the search region, window and prior test
        self._uncertainty = RelativeUncertainty()
        self._closure_ids: list[int | None] = []  # the back-end's id of each closure sent
        self._poor_steps = 0
        self._step_scans = 0  # scans since the last keyframe
        self._keyframe_lines: LineMap | None = None  # the last keyframe's scan, line-fitted
        self._registration_noise = RegistrationNoise(long_run=c.uncertainty.long_run)
        self._odometry_split = CausalOdometrySplit()
        self._step_covariances: list[NDArray[np.float64]] = []  # [s - 1]: step s-1 -> s
        self._excess_variance = np.zeros(3)  # (x, y, θ) of the poorly fitted scans since
        self._blind_variance = np.zeros(3)  # the wheel's, over the current blind stretch
        # (translation, heading) NEES of each fitting match against the estimate, with the
        # relative uncertainty's own covariances (see `odometry_noise_scale`)
        self.closure_nees: list[tuple[float, float]] = []

    # --- the stream ----------------------------------------------------------------------

    def process_scan(
        self,
        t_s: float,
        ranges_m: NDArray[np.floating],
        angles_rad: NDArray[np.floating],
        wheel_pose: NDArray[np.floating] | None = None,
    ) -> ScanResult:
        """Register one scan and update keyframes, back-end and loop closures.

        Args:
            t_s: scan time, strictly increasing.
            ranges_m: `(B,)` ranges, `inf` (or out of range) for invalid beams.
            angles_rad: `(B,)` beam angles in the robot's base frame.
            wheel_pose: `(3,)` wheel-odometry pose `[x, y, θ]` at `t_s` in its own frame, or
                None; its increments seed the registration (`odometry.initial_guess`).
        Raises:
            InputError: time not increasing, mismatched ranges and angles.
        """
        return self.process_registered(
            self._registrar.register(t_s, ranges_m, angles_rad, wheel_pose)
        )

    def process_registered(self, scan: RegisteredScan) -> ScanResult:
        """Update keyframes, back-end and loop closures with a scan the odometry registered:
        this front-end's own `ScanRegistrar` (`process_scan`) or one that ran elsewhere on
        the same stream (`sim.harness.overlap`), with the same results."""
        c = self.config
        step = scan.step
        t_s = scan.t_s
        if self._last_t_s is not None and not t_s > self._last_t_s:
            raise InputError(
                f"scan at t = {t_s} s is not after the previous one ({self._last_t_s} s)"
            )
        self.timings.odometry_s += scan.odometry_s
        self._wheel_sigma = scan.wheel_sigma
        self._typical_fit = scan.typical_fit
        self._fallbacks = scan.fallbacks
        self._last_t_s = t_s
        self.scan_times_s.append(float(t_s))
        self.scan_poses.append(step.T_odom_base.as_array())
        self.scan_confidence.append(step.confidence)
        self._step_scans += 1
        # the step between keyframes is as weak as its weakest scan
        if self._weakest is None or step.confidence < self._weakest[0]:
            self._weakest = (step.confidence, step.weak_direction)
        # per-step confidence: a scan the registration fitted poorly carries the wheel's
        # error, whatever was taken for it; the keyframe step accumulates it
        sigma = self._wheel_sigma
        if step.poor_fit and sigma is not None:
            self._poor_steps += 1
            self._excess_variance += np.array([sigma[0] ** 2, sigma[0] ** 2, sigma[1] ** 2])
        if step.blind:
            if sigma is not None:
                # a blind scan (nothing in range) dead-reckons its whole increment on the
                # wheel: the weak-direction inflation covers the along-track translation
                # only, its heading and lateral error are the wheel's too
                lateral = sigma[0] / _RAYLEIGH_MEDIAN_OVER_MAD
                blind = np.array([0.0, lateral**2, sigma[1] ** 2])
                self._poor_steps += 1
                self._excess_variance += blind
                # ... and the stretch's along-track error (the weak-direction inflation's)
                self._blind_variance += np.array([lateral**2, lateral**2, sigma[1] ** 2])
        elif self._blind_variance.any():
            # the first scan that sees again registers onto the map from before the blind
            # stretch (blind scans add nothing to it): its step takes the stretch's
            # dead-reckoned error back, with the opposite sign
            self._poor_steps += 1
            self._excess_variance += self._blind_variance
            self._blind_variance = np.zeros(3)

        made = scan.keyframe
        if made is not None and made.step_fits != c.uncertainty.from_registration:
            does = "fits" if made.step_fits else "does not fit"
            raise LinslamError(
                f"the scan registrar {does} keyframe steps but this front-end's "
                f"uncertainty.from_registration is {c.uncertainty.from_registration}: give the "
                "registrar the front-end's settings (`ScanRegistrar(..., step_fits=...)`)"
            )
        is_keyframe = (
            made.is_keyframe if made is not None else self._keyframer.is_keyframe(step.T_odom_base)
        )
        if not is_keyframe:
            return ScanResult(t_s, step.T_odom_base, step.confidence, None)
        k = len(self.keyframes)
        keyframe = Keyframe(
            index=k,
            scan_index=len(self.scan_times_s) - 1,
            t_s=float(t_s),
            T_odom_base=step.T_odom_base,
            points_query=step.points_query,
            points_map=step.points_map,
            confidence=step.confidence,
        )
        disagreement = None  # with the point-to-line fit, where it gives the covariance
        independent = np.zeros((3, 3))
        if k == 0:
            T_prev_new = SE2.identity()
            covariance = self._noise.covariance(T_prev_new.as_array())
        else:
            T_prev_new = self.keyframes[-1].T_odom_base.inverse() @ step.T_odom_base
            # the weak direction is expressed in that scan's frame; between keyframes the
            # heading changes by at most θ_kf, close enough for an inflation
            confidence, weak = self._weakest
            # in a degenerate scan the motion along the weak direction is the wheel's
            # (`KissOdometry.register_scan`): as uncertain as the wheel over the step's scans.
            wheel = self._wheel_sigma
            weak_variance = (
                self._step_scans * (wheel[0] / _RAYLEIGH_MEDIAN_OVER_MAD) ** 2
                if c.uncertainty.from_registration and wheel is not None and wheel[0] > 0
                else None
            )
            covariance = self._noise.covariance(
                T_prev_new.as_array(), confidence, weak, weak_variance
            )
            # the step's fit onto the previous keyframe's scan: the registrar's (`fitted`),
            # or made here from that scan's lines
            fit, lines = None, self._keyframe_lines
            if made is not None and made.fitted:
                fit = made.fit
            elif made is not None and c.uncertainty.from_registration:
                previous = self.keyframes[-1].points_map[:, :2]
                lines = line_map(previous) if len(previous) >= 3 else None
            fitted = fit is not None or lines is not None
            if c.uncertainty.from_registration and fitted and len(step.points_map) >= 3:
                degenerate = confidence < c.odometry.degenerate_confidence
                measured = self._registration_noise.covariance(
                    step.points_map[:, :2],
                    lines,
                    T_prev_new.as_array(),
                    weak if degenerate else None,
                    weak_variance,
                    fit=fit,
                )
                if measured is not None:
                    covariance = measured
                    disagreement = self._registration_noise.last_disagreement
                    independent = self._registration_noise.last_weak_covariance
        self._keyframe_lines = (
            line_map(step.points_map[:, :2])
            if made is None and c.uncertainty.from_registration and len(step.points_map) >= 3
            else None
        )
        self.keyframes.append(keyframe)
        self._weakest = None
        self._step_scans = 0
        if k > 0 and self._poor_steps:
            covariance = covariance + np.diag(self._excess_variance)
            independent = independent + np.diag(self._excess_variance)
        self._poor_steps = 0
        self._excess_variance = np.zeros(3)
        start = time.perf_counter()
        if k > 0 and getattr(self.backend, "takes_odometry_split", False):
            # the auxiliary-pose model's split, from this step and the ones before it only
            split = self._odometry_split.split(covariance, disagreement, independent)
            index = self.backend.add_keyframe(T_prev_new, covariance, *split)
        else:
            index = self.backend.add_keyframe(T_prev_new, covariance)
        self.timings.backend_s += time.perf_counter() - start
        if index != k:
            raise LinslamError(
                f"the back-end numbered keyframe {k} as {index}; the front-end needs keyframe "
                "order (0, 1, 2, …)"
            )
        if k > 0:
            self.odometry_constraints.append(
                OdometryConstraint(k - 1, k, T_prev_new, covariance, disagreement, independent)
            )
            self._step_covariances.append(covariance)
        if k > 0:
            self._uncertainty.add_step(covariance)
        closures = self._close_loops(k) if c.loop_closure.enabled else []
        return ScanResult(t_s, step.T_odom_base, step.confidence, k, tuple(closures))

    def _close_loops(self, k: int) -> list[LoopClosure]:
        c = self.config.loop_closure
        if k < c.min_keyframe_gap:
            return []
        start = time.perf_counter()
        estimate = np.asarray(self.backend.estimate(), dtype=np.float64)
        self.timings.backend_s += time.perf_counter() - start
        if estimate.shape != (k + 1, 3):
            raise LinslamError(
                f"the back-end's estimate has shape {estimate.shape}, expected ({k + 1}, 3)"
            )
        start = time.perf_counter()
        sent: list[LoopClosure] = []
        typical = self._typical_fit
        wide = c.wide_search and typical is not None
        if wide:
            scale_xy, scale_theta = self.odometry_noise_scale()
            s2, v = self._uncertainty.to_newest(
                estimate[:, :2], self._closures_in_solver(), heading_scale=scale_theta
            )
            candidates = find_loop_candidates(
                estimate, k, c, c.radius_m + 3.0 * np.sqrt(scale_xy * s2)
            )
        else:
            candidates = find_loop_candidates(estimate, k, c)
        if not c.from_estimate:
            candidates = []
        for i, _ in candidates:
            if wide:
                # the relative estimate's uncertainty along its best path: isotropic, as large
                # as its largest direction (`frontends.relative_uncertainty`)
                prior_covariance = np.diag([scale_xy * s2[i], scale_xy * s2[i], v[i]])
                verdict = self._verifier.verify_wide(
                    self.keyframes,
                    estimate,
                    i,
                    k,
                    prior_covariance,
                    typical,
                    calibrated=len(self.closure_nees) >= _CALIBRATION_CLOSURES,
                )
            else:
                verdict = self._verifier.verify(
                    self.keyframes,
                    estimate,
                    i,
                    k,
                    self._step_covariances,
                    self._registration_noise.step_correlation(),
                )
            self.candidates.append(verdict)
            if wide and verdict.reason in ("accepted", "prior") and verdict.covariance is not None:
                # every match that fits counts, also those the prior test turns away: learning
                # the scale only from matches inside the current window would keep it small.
                # Unscaled: what the odometry's own covariances say, against what happened
                dev = (verdict.T_ik_prior.inverse() @ verdict.T_ik).as_array()
                sigma = np.diag([s2[i], s2[i], v[i] / scale_theta]) + verdict.covariance
                nees_xy = float(dev[:2] @ np.linalg.solve(sigma[:2, :2], dev[:2])) / 2.0
                self.closure_nees.append((nees_xy, float(dev[2] ** 2 / sigma[2, 2])))
            if not verdict.accepted:
                continue
            covariance = (
                verdict.covariance
                if verdict.covariance is not None
                else self._verifier.covariance()
            )
            closure = LoopClosure(
                i, k, verdict.T_ik, covariance, candidate=len(self.candidates) - 1
            )
            sent.extend(self._injector.inject(closure, estimate))
        closed = any(v.accepted for v in self.candidates[len(self.candidates) - len(candidates) :])
        if self.config.place_recognition.enabled and wide and not closed:
            # what the estimate's candidates did not close: the uncertainty of the relative
            # estimate to each earlier keyframe, for the recognised places' agreement test
            estimate_covariance = np.zeros((len(s2), 3, 3))
            estimate_covariance[:, 0, 0] = estimate_covariance[:, 1, 1] = scale_xy * s2
            estimate_covariance[:, 2, 2] = v
            places = self._recognised_places(k, estimate, typical, candidates, estimate_covariance)
            for verdict in places:
                self.candidates.append(verdict)
                if verdict.accepted:
                    closure = LoopClosure(
                        verdict.i,
                        k,
                        verdict.T_ik,
                        verdict.covariance,
                        candidate=len(self.candidates) - 1,
                    )
                    sent.extend(self._injector.inject(closure, estimate))
        self.timings.loop_closure_s += time.perf_counter() - start
        start = time.perf_counter()
        for closure in sent:
            self._closure_ids.append(
                self.backend.add_constraint(
                    closure.i, closure.k, closure.T_ik, closure.covariance, EdgeKind.LOOP
                )
            )
            self._uncertainty.add_closure(closure.i, closure.k, closure.covariance)
        self.timings.backend_s += time.perf_counter() - start
        self.closures.extend(sent)
        return sent

    def _recognised_places(
        self,
        k: int,
        estimate: NDArray[np.float64],
        typical: tuple[float, float, float],
        tried: list[tuple[int, float]],
        estimate_covariance: NDArray[np.float64],
    ) -> list[LoopVerdict]:
        """Place recognition's candidates for keyframe `k` (those whose local map the
        estimate's candidates did not already cover), verified by the wide search around
        the descriptor's heading (`frontends.place_recognition`). With `agree_with_estimate`
        an accepted match must also lie within the χ²₃ 99.9 % bound of the back-end's
        relative estimate (`estimate_covariance[i]`, 3x3 in k's frame): candidates that
        cannot are not verified."""
        c = self.config.loop_closure
        agree = self.config.place_recognition.agree_with_estimate
        if self._places is None:
            self._places = self._place_recognizer()
        self._places.add(self.keyframes)
        window = 3.0 * math.sqrt(self._place_covariance[0, 0])
        out = []
        for match in self._places.candidates(k, k - c.min_keyframe_gap):
            if any(abs(match.i - j) <= 2 * c.local_map_keyframes for j, _ in tried):
                continue
            prior = SE2.from_array(compose_batch(inverse_batch(estimate[match.i]), estimate[k]))
            sigma = estimate_covariance[match.i]
            if agree and math.hypot(prior.x, prior.y) > window + _POLISH_GATE_M + math.sqrt(
                _CHI2_3_999 * sigma[0, 0]
            ):
                # a pose in the window (and the polish's reach) is beyond the χ² bound
                continue
            for heading in (match.heading_rad, match.other_heading_rad):
                verdict = self._verifier.verify_wide(
                    self.keyframes,
                    estimate,
                    match.i,
                    k,
                    self._place_covariance,
                    typical,
                    guess=SE2(0.0, 0.0, heading),
                )
                verdict = dataclasses.replace(verdict, source="place")
                if agree and verdict.accepted:
                    e = (prior.inverse() @ verdict.T_ik).as_array()
                    if float(e @ np.linalg.solve(sigma + verdict.covariance, e)) > _CHI2_3_999:
                        verdict = dataclasses.replace(verdict, reason="prior")
                if verdict.accepted:
                    break
            out.append(verdict)
        return out

    def _place_recognizer(self) -> PlaceRecognizer:
        """The recognizer with the sizes the config leaves unset derived from the sensor
        (`PlaceRecognitionConfig`): the median range from the first keyframe's scan when the
        log's profile did not set them."""
        c = self.config
        p = c.place_recognition
        points = self.keyframes[0].points_map[:, :2]
        median = p.median_range_m
        if median is None:
            median = float(np.median(np.hypot(*points.T))) if len(points) else 1.0
        ring = p.ring_m if p.ring_m is not None else c.keyframes.distance_m
        sector = p.sector_deg if p.sector_deg is not None else math.degrees(ring / median)
        history = p.history_m if p.history_m is not None else median
        recognizer = PlaceRecognizer(
            p,
            ring,
            min(sector, 90.0),
            max(c.odometry.max_range_m, 2.0 * ring),
            history,
            spread=2 * c.loop_closure.local_map_keyframes,
        )
        # the guess's uncertainty: its translation within the median range (a place that
        # near shares most of what the scan sees), its heading within 1.5 sectors (each
        # descriptor's bearing quantised to half a sector, and a sector of error); the
        # window is 3σ of it
        sigma_theta = 1.5 * recognizer.sector_rad / 3.0
        self._place_covariance = np.diag([(median / 3.0) ** 2, (median / 3.0) ** 2, sigma_theta**2])
        return recognizer

    def _closures_in_solver(self) -> NDArray[np.bool_]:
        """Which closures sent the back-end's estimate holds: those its gate admitted, when it
        says (a `verdict(id)` as `linslam.online.GatedBackEnd` has), else all."""
        verdict = getattr(self.backend, "verdict", None)
        if verdict is None:
            return np.ones(len(self._closure_ids), dtype=bool)
        return np.array(
            [cid is None or verdict(cid) == Verdict.ADMITTED for cid in self._closure_ids],
            dtype=bool,
        )

    def odometry_noise_scale(self) -> tuple[float, float]:
        """How much larger the back-end's errors at revisits are than the odometry's
        covariances say, in translation and in heading: the median over the matches that fit
        so far of e_xyᵀΣ_xy⁻¹e_xy/2 and of e_θ²/σ²_θ (e: registered against estimated relative
        pose, Σ: the relative uncertainty plus the closure's) over their χ² medians (0.693
        with 2 degrees of freedom, 0.455 with 1), at least 1. Heading apart: its variance is
        a plain sum along the path while the position's is an upper bound, so a shared scale
        would let the loose translation hide a heading that is too sure. Every fitting match
        counts, also those the prior test turns away (a scale learnt inside its own gate
        would stay small); the median ignores a minority of false ones. The search region
        then grows with the errors this log shows."""
        if len(self.closure_nees) < _CALIBRATION_CLOSURES:
            return 1.0, 1.0
        nees = np.array(self.closure_nees)
        return (
            max(1.0, float(np.median(nees[:, 0])) / 0.693),
            max(1.0, float(np.median(nees[:, 1])) / 0.455),
        )

    # --- results -------------------------------------------------------------------------

    @property
    def place_recognizer(self) -> PlaceRecognizer | None:
        """Place recognition's descriptors of every keyframe (None when it never ran)."""
        if self._places is not None:
            self._places.add(self.keyframes)
        return self._places

    @property
    def odometry_fallbacks(self) -> int:
        """Scans whose registration failed the wheel gate (the wheel increment was taken)."""
        return self._fallbacks

    @property
    def keyframe_times_s(self) -> NDArray[np.float64]:
        return np.array([kf.t_s for kf in self.keyframes])

    @property
    def keyframe_odometry_poses(self) -> NDArray[np.float64]:
        """`(N, 3)` keyframe poses in the odometry frame."""
        return np.array([kf.T_odom_base.as_array() for kf in self.keyframes]).reshape(-1, 3)

    def pose_graph(self, poses: NDArray[np.float64] | None = None) -> PoseGraph:
        """Keyframes and every constraint sent (odometry, then loops), as a `PoseGraph`.

        `poses`: `(N, 3)` vertex poses to store; default: the keyframes' odometry poses.
        """
        n = len(self.keyframes)
        if n < 2:
            raise LinslamError(f"only {n} keyframe(s): the route is too short for a pose graph")
        edges = [
            (o.i, o.k, o.T_ik, o.covariance, EdgeKind.ODOMETRY) for o in self.odometry_constraints
        ]
        edges += [(lc.i, lc.k, lc.T_ik, lc.covariance, EdgeKind.LOOP) for lc in self.closures]
        information = np.linalg.inv(np.array([e[3] for e in edges]))
        information = 0.5 * (information + information.transpose(0, 2, 1))
        return PoseGraph.from_edges(
            np.arange(n),
            [e[0] for e in edges],
            [e[1] for e in edges],
            np.array([e[2].as_array() for e in edges]),
            information=information,
            kind=np.array([int(e[4]) for e in edges]),
            initial_poses=self.keyframe_odometry_poses if poses is None else poses,
        )
