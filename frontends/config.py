"""Configuration of the front-end: frozen pydantic models, one per stage, unknown keys refused.

Defaults are chosen for the simulated 2D lidars (indoors 12 m, outdoors 80 m) in indoor and
outdoor worlds; `FrontEndConfig.for_sensor` sets the odometry's ranges to the lidar's.
`load_frontend_config` reads a YAML file; the resolved config is written next to every result
(`FrontEndConfig.model_dump`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from linslam.errors import InputError


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class OdometryConfig(_Frozen):
    """KISS-ICP settings for a planar lidar.

    `voxel_size_m`: 0.4 m, measured on the office, warehouse, corridor and campus worlds
    (`benchmarks/frontend_speed.py`): as accurate indoors as 0.25 m, better outdoors (0.36 m
    against 1.1 m worst error on campus/short) and twice as fast there; it also sets
    KISS-ICP's correspondence search (the 27 neighbouring voxels), which bounds the turn it
    can follow between scans. `initial_guess`: "wheel" seeds every registration with the
    wheel-odometry increment when one is given (the fix for in-place rotations, see
    `frontends.odometry`), "constant_velocity" is KISS-ICP's own motion model.
    """

    max_range_m: float = Field(30.0, gt=0)
    min_range_m: float = Field(0.1, ge=0)
    voxel_size_m: float = Field(0.4, gt=0)
    max_points_per_voxel: int = Field(20, ge=1)
    deskew: bool = False  # simulated scans are instantaneous
    threads: int = Field(1, ge=0)  # 0: as many as TBB wants
    max_iterations: int = Field(500, ge=1)
    convergence: float = Field(1e-4, gt=0)
    initial_threshold_m: float = Field(2.0, gt=0)
    min_motion_m: float = Field(0.1, ge=0)
    initial_guess: Literal["wheel", "constant_velocity"] = "wheel"
    # below this scan-geometry confidence (`frontends.odometry.scan_confidence`) the motion
    # along the weak direction is taken from the prediction, not from ICP
    degenerate_confidence: float = Field(0.1, ge=0, le=1)
    normal_baseline_m: float = Field(0.2, gt=0)  # chord over which surface normals are taken
    # polish every registration point-to-line against the last `line_map_scans` scans (one
    # kept every `line_map_spacing_m` or `line_map_turn_deg`): KISS-ICP's point-to-point
    # answer is only as fine as its voxels, coarse against sparse 180-beam scans
    point_to_line: bool = False
    # polish the start-up too (where `point_to_line` is off; `docs/decisions.md`): until the
    # polish's map holds `line_map_scans` scans, KISS-ICP's own map is a few scans whose
    # points along a surface are as sparse as one scan's, and point-to-point pairs each beam
    # with its own earlier hit, under-reading the motion (campus/drift: 0.3 m, 17 mrad)
    startup_polish: bool = False
    line_map_scans: int = Field(10, ge=1)
    line_map_spacing_m: float = Field(0.5, gt=0)
    line_map_turn_deg: float = Field(15.0, gt=0)
    line_max_distance_m: float = Field(0.3, gt=0)  # correspondence gate of the polish
    # the polish's Huber threshold (m); None: 1.345 σ of its own residuals (their MAD), the
    # sensor's noise as each registration measures it (`frontends.point_to_line`)
    line_huber_m: float | None = Field(0.05, gt=0)  # = point_to_line.DEFAULT_HUBER_M (tested)
    # residuals to the nearest map point ("nearest") or to its neighbourhood's centroid
    # ("centroid", which averages the map's range noise over the neighbours)
    line_anchor: Literal["nearest", "centroid"] = "nearest"
    # a step that disagrees with the wheel increment by more than this many robust σ of the
    # log's own disagreements so far is a failed registration: the wheel increment is taken
    # (0: never). The wheel's errors set the scale, so the gate adapts to every robot.
    wheel_gate_sigmas: float = Field(0.0, ge=0)

    @model_validator(mode="after")
    def _ranges_ordered(self) -> OdometryConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(
                f"min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m})"
            )
        return self


class KeyframeConfig(_Frozen):
    """A new keyframe when the robot moved more than `distance_m` or turned more than
    `turn_deg` since the last one (so in-place turns give coincident keyframes, §2.3)."""

    distance_m: float = Field(0.5, gt=0)
    turn_deg: float = Field(15.0, gt=0)

    @property
    def turn_rad(self) -> float:
        return math.radians(self.turn_deg)


class UncertaintyConfig(_Frozen):
    """The odometry noise model of `frontends.uncertainty` (variances grow linearly with
    distance and turn, like a random walk). Defaults: fitted against ground truth on the
    simulator's office loop and tour with its 12 m lidar
    (`frontends.uncertainty.calibrate_odometry_noise`: heading terms as fitted; the free fit
    of the translation terms is var_xy_per_m 1.9e-4 / 1.3e-4 with a 2.0e-4 m² floor, NEES
    1.00, but that floor makes `linslam.online` and the batch solve disagree by 0.6 m on the
    office loop (a back-end issue, reported), so the translation floor stays at 8e-5 m² with
    var_xy_per_m 2.8e-4, NEES ≈ 1.3; checked in tests/test_frontend_office.py).

    Where the scan is degenerate (`odometry.degenerate_confidence`), the translation variance
    along the weak direction is divided by the confidence (capped at `max_inflation`).
    """

    var_xy_per_m: float = Field(2.8e-4, ge=0)  # m²/m
    var_xy_floor_m2: float = Field(8e-5, gt=0)  # m² (σ ≈ 9 mm: coincident keyframes)
    var_theta_per_m: float = Field(2.5e-6, ge=0)  # rad²/m
    var_theta_per_rad: float = Field(8e-6, ge=0)  # rad²/rad
    var_theta_floor_rad2: float = Field(1.8e-6, gt=0)  # rad²
    max_inflation: float = Field(1e4, ge=1)
    # each keyframe step's covariance measured from a second, point-to-line registration of
    # its scans (`frontends.uncertainty.RegistrationNoise`, the model above only as the
    # fallback); False: the model alone, as before issue 13 (docs/decisions.md)
    from_registration: bool = True
    # the step covariance scaled per axis to the chain's long-run variance, measured from
    # the disagreements' sums over spans (`RegistrationNoise`): consecutive registrations
    # against a shared map cancel, so independent steps claim far more drift than occurs.
    # Off by default: it makes GPS cost the campus long loop 1.42x instead of 3.2x, but the
    # office loop's map 0.063 m instead of 0.052: each step then claims less than its own
    # error (the keyframes' jitter the closures would correct). The auxiliary-pose model
    # (`auxiliary_odometry`, each run's `linslam_auxiliary`) keeps each step's variance and
    # is stiff only over long spans (docs/decisions.md)
    long_run: bool = False
    # how the online back-end models the odometry: "chain", each step an independent
    # constraint; "auxiliary", an auxiliary pose per keyframe (`linslam.online.auxiliary`),
    # each step's covariance split causally into the map's drift and the keyframe's
    # registration error (`CausalOdometrySplit`); "auto": auxiliary when the run has GPS
    # (without GPS the causal split makes the office loop worse). The chain is the default:
    # with GPS the auxiliary model's back-end took 299 s on the campus long loop (42.9 s with
    # the chain in an earlier run: its GPS stages refactorise far more often), README "GPS
    # in the loop"
    odometry_model: Literal["auto", "chain", "auxiliary"] = "chain"

    @model_validator(mode="after")
    def _one_long_run_model(self) -> UncertaintyConfig:
        if self.long_run and self.odometry_model == "auxiliary":
            raise ValueError(
                "uncertainty.long_run and odometry_model 'auxiliary' both take the drift out "
                "of the step covariance (it would be scaled twice): set one of them"
            )
        return self

    def resolved_odometry_model(self, gps: bool, refine: str = "linear") -> str:
        """ "chain" or "auxiliary" for a run with or without GPS. "auto" gives the chain with
        `long_run` (whose covariances already carry the long run) and for a `refine` other
        than "linear" (the only stage the online auxiliary model runs)."""
        if self.odometry_model == "auto":
            return "auxiliary" if gps and not self.long_run and refine == "linear" else "chain"
        return self.odometry_model


class LoopClosureConfig(_Frozen):
    """Candidate search and the acceptance test of a scan-matched loop closure."""

    enabled: bool = True
    # candidates near the back-end's estimate (False: place recognition's alone, to measure
    # what it finds without an estimate)
    from_estimate: bool = True
    radius_m: float = Field(3.0, gt=0)  # around the back-end's estimate of the current keyframe
    min_keyframe_gap: int = Field(30, ge=1)
    max_candidates: int = Field(3, ge=1)
    local_map_keyframes: int = Field(3, ge=0)  # neighbours on each side of the candidate
    coarse_voxel_m: float = Field(1.0, gt=0)  # first pass: a wide basin for the prior's error
    fine_voxel_m: float = Field(0.25, gt=0)
    inlier_distance_m: float = Field(0.2, gt=0)
    min_inlier_ratio: float = Field(0.75, ge=0, le=1)
    max_rmse_m: float = Field(0.06, gt=0)
    max_prior_translation_m: float = Field(1.5, gt=0)  # disagreement with the back-end's estimate
    max_prior_rotation_deg: float = Field(10.0, gt=0)
    min_confidence: float = Field(0.05, ge=0, le=1)  # scan geometry; aisles alias along their axis
    # σ of a closure whose point-to-line refinement did not converge (or is switched off)
    sigma_xy_m: float = Field(0.02, gt=0)
    sigma_theta_deg: float = Field(0.06, gt=0)
    # uniqueness: re-registered from the accepted pose shifted this far (m) along each axis,
    # no other pose farther than ambiguity_distance_m may reach the inlier ratio less the margin
    # wide search (recorded logs): candidates within radius_m plus 3σ of the odometry's
    # uncertainty since the last closure, each placed by correlative matching over a window of
    # 3σ (`frontends.correlative`), its best peaks polished point-to-line; accepted when the
    # polish fits like the odometry's own registrations do (residual at most
    # `fit_residual_factor` x their median, inliers at least `fit_inlier_factor` x theirs)
    # and no peak elsewhere fits about as well (`ambiguity_margin`)
    wide_search: bool = False
    max_window_m: float = Field(8.0, gt=0)
    fit_residual_factor: float = Field(2.0, gt=0)
    fit_inlier_factor: float = Field(0.5, gt=0)
    fit_weakest_factor: float = Field(3.0, gt=0)  # weakest-direction σ against the odometry's
    ambiguity_shifts_m: tuple[float, ...] = (1.5, 3.0)
    # how the uniqueness test looks for other poses: "correlative" scores every placement
    # within the largest shift (one branch-and-bound search, then the aliases registered),
    # "shifts" registers from the shifted starts (before issue 13's speed work; 10x slower)
    uniqueness_search: Literal["correlative", "shifts"] = "correlative"
    ambiguity_distance_m: float = Field(0.5, gt=0)
    ambiguity_margin: float = Field(0.05, ge=0, le=1)
    # the closure's covariance without the map smear (`map_smear: false`, and the wide search
    # of recorded logs): covariance_scale · σ_r² H⁻¹ of its point-to-line registration
    # plus the floors (`frontends.point_to_line`). The scale is fitted by maximum likelihood
    # against ground truth (1365 closures, office loop and tour, its 12 m lidar): 11.2,
    # floors ~0; normalised error (NEES/3) 0.94 on the loop, 1.01 on the tour
    # (`frontends.uncertainty.calibrate_closure_noise`, checked in test_frontend_office.py)
    point_to_line: bool = True
    covariance_scale: float = Field(11.0, gt=0)
    # True: the simulated path's closures get σ_r² H⁻¹ unscaled plus the floors plus the
    # local map's smear, from the odometry's own step covariances and their measured
    # correlation (`frontends.closure_noise`); it costs the office loop issue 6's target
    # (linslam 0.52x odometry's ATE). "cover": the covariance that holds both the scaled one
    # above and the smeared one (`covering_covariance`): campus/drift's closures 2.15 -> 1.00
    # (NEES/3, seed 0 of the ablation), but the campus long loop's 0.47 and short's 0.54 (the
    # smear over-claims the 80 m lidar's headings) and the office 0.49x. Off (the scale) by
    # default: docs/decisions.md
    map_smear: bool | Literal["cover"] = False
    sigma_xy_floor_m: float = Field(0.002, gt=0)
    sigma_theta_floor_deg: float = Field(0.01, gt=0)


class PlaceRecognitionConfig(_Frozen):
    """Loop candidates from what a keyframe sees, without the back-end's estimate
    (`frontends.place_recognition`): a polar occupancy descriptor of its local map, the
    nearest `retrieved` ring keys re-ranked by the aligned descriptor distance, the best
    `candidates` verified by the wide search's correlative matching around the descriptor's
    heading. Unset sizes come from the sensor and the keyframing: `ring_m` the keyframe
    spacing (a revisit's nearest keyframe is about that far off, so its points move by about
    one ring), `sector_deg` a cell as wide at the median range as a ring is deep, the
    descriptor's reach the odometry's max range, `history_m` the median range (a scan sees
    about that far ahead; that much travel behind fills in what it cannot see)."""

    enabled: bool = True  # acts only with the wide search (a recorded log's settings)
    # a recognised place must also agree with the back-end's relative estimate within the
    # χ² bound of its uncertainty (False: appearance and geometry alone decide)
    agree_with_estimate: bool = True
    retrieved: int = Field(10, ge=1)
    candidates: int = Field(1, ge=1)
    ring_m: float | None = Field(None, gt=0)
    sector_deg: float | None = Field(None, gt=0, le=90)
    history_m: float | None = Field(None, ge=0)
    # the sensor's median range (a log's profile sets it; None: the first keyframe's scan's)
    median_range_m: float | None = Field(None, gt=0)


class FalseLoopConfig(_Frozen):
    """False closures injected on purpose for the outlier ablation (§5)."""

    fraction: float = Field(0.0, ge=0, le=1)
    mode: Literal["corrupt", "add", "mixed"] = "mixed"
    min_error_m: float = Field(2.0, gt=0)  # how wrong a corrupted transform is, at least
    max_error_m: float = Field(6.0, gt=0)
    seed: int = 0


class FrontEndConfig(_Frozen):
    odometry: OdometryConfig = OdometryConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    uncertainty: UncertaintyConfig = UncertaintyConfig()
    loop_closure: LoopClosureConfig = LoopClosureConfig()
    place_recognition: PlaceRecognitionConfig = PlaceRecognitionConfig()
    false_loops: FalseLoopConfig = FalseLoopConfig()

    def for_sensor(self, min_range_m: float, max_range_m: float) -> FrontEndConfig:
        """This config with the odometry's ranges set to the lidar's: KISS-ICP drops map
        points farther than its max range from the robot, so the map is what the sensor
        sees around it, not the whole building (that would make odometry a localiser)."""
        odometry = self.odometry.model_copy(
            update={"min_range_m": float(min_range_m), "max_range_m": float(max_range_m)}
        )
        return self.model_copy(update={"odometry": odometry})


def merge_config(base: FrontEndConfig, overrides: Mapping[str, Any]) -> FrontEndConfig:
    """`base` with the values `overrides` names replaced, section by section; everything it
    does not name (sensor-derived values too) stays.

    Raises:
        InputError: an unknown key or a value out of range.
    """
    merged = _deep_merge(base.model_dump(), overrides)
    try:
        return FrontEndConfig.model_validate(merged)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(f"{where}: {first['msg']} ({error.error_count()} errors)") from None


def _deep_merge(base: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def read_frontend_overrides(path: str | Path) -> dict[str, Any]:
    """The mapping of a front-end YAML file, checked against the config's keys and ranges.

    Raises:
        InputError: unreadable file, bad YAML, unknown key or value out of range.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except OSError as error:
        raise InputError(f"cannot read the front-end config: {error.strerror}", path) from None
    except UnicodeDecodeError as error:
        raise InputError(f"not a text YAML file (byte {error.start} is not UTF-8)", path) from None
    except yaml.YAMLError as error:
        raise InputError(f"not valid YAML: {' '.join(str(error).split())}", path) from None
    if not isinstance(data, dict):
        raise InputError("the front-end config must be a mapping of sections", path)
    try:
        merge_config(FrontEndConfig(), data)
    except InputError as error:
        raise InputError(str(error), path) from None
    return data


def load_frontend_config(path: str | Path | None) -> FrontEndConfig:
    """Read a front-end YAML file over the defaults (None: the defaults).

    Raises:
        InputError: unreadable file, bad YAML, unknown key or value out of range.
    """
    if path is None:
        return FrontEndConfig()
    return merge_config(FrontEndConfig(), read_frontend_overrides(path))
