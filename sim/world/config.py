"""World files: validated, frozen config models for geometry, robot, sensors and routes.

`load_world(path)` reads a YAML world file (format: worlds/README.md). Every problem is a
`ConfigError` naming the file, the key path and the reason, e.g.
`worlds/office.yaml: lidar.beams: Input should be greater than 0`.

Frames and units: the world frame is ENU at the GPS origin (x east, y north, metres);
headings are counter-clockwise from +x. Angles in files are degrees (`*_deg`), in code
radians.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sim.errors import ConfigError
from sim.world.geometry2d import (
    Obstacle,
    ObstacleMap,
    circle_outline,
    rectangle_outline,
    segments_intersect,
)

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Probability = Annotated[float, Field(ge=0, le=1)]
Point2 = tuple[float, float]


class _Model(BaseModel):
    """Frozen, finite, and strict about keys: an unknown key names the allowed ones."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _refuse_unknown_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            unknown = [key for key in data if key not in cls.model_fields]
            if unknown:
                allowed = ", ".join(cls.model_fields)
                raise ValueError(f"unknown key {unknown[0]!r} (allowed here: {allowed})")
        return data


# --- geometry ------------------------------------------------------------------------------


class Grid(_Model):
    """Copies of a shape on a regular grid: `count` (nx, ny) at spacing `step_m` (dx, dy)."""

    count: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]]
    step_m: Point2

    def offsets_xy(self) -> NDArray[np.float64]:
        ix, iy = np.meshgrid(np.arange(self.count[0]), np.arange(self.count[1]), indexing="ij")
        return np.column_stack([ix.ravel() * self.step_m[0], iy.ravel() * self.step_m[1]])


def _gridded(name: str, grid: Grid | None) -> Iterator[tuple[str, NDArray[np.float64]]]:
    if grid is None:
        yield name, np.zeros(2)
        return
    for copy, offset in enumerate(grid.offsets_xy()):
        yield f"{name} (copy {copy})", offset


class Wall(_Model):
    """A wall along a segment; extended by half its thickness at each end so corners close."""

    start: Point2
    end: Point2
    thickness_m: Positive = 0.2
    height_m: Positive = 2.5

    @model_validator(mode="after")
    def _has_length(self) -> Wall:
        if self.start == self.end:
            raise ValueError("a wall needs start != end")
        return self

    def outline_xy(self) -> NDArray[np.float64]:
        start, end = np.asarray(self.start), np.asarray(self.end)
        length = float(np.linalg.norm(end - start))
        yaw = math.atan2(end[1] - start[1], end[0] - start[0])
        size = (length + self.thickness_m, self.thickness_m)
        return rectangle_outline(0.5 * (start + end), size, yaw)


class Box(_Model):
    """A box (footprint `size_m`, rotated by `yaw_deg`), optionally repeated on a grid."""

    center: Point2
    size_m: tuple[Positive, Positive]
    yaw_deg: float = 0.0
    height_m: Positive = 2.0
    grid: Grid | None = None


class Cylinder(_Model):
    """An upright cylinder (a tree trunk, a pillar), optionally repeated on a grid."""

    center: Point2
    radius_m: Positive
    height_m: Positive = 3.0
    grid: Grid | None = None


class Polygon(_Model):
    """An extruded simple polygon (convex or not) given by its corners."""

    points: Annotated[list[Point2], Field(min_length=3)]
    height_m: Positive = 2.5

    @model_validator(mode="after")
    def _is_simple(self) -> Polygon:
        points = self.points
        n = len(points)
        for i in range(n):
            for j in range(i + 2, n):
                if i == 0 and j == n - 1:
                    continue  # neighbours share a corner
                if segments_intersect(
                    points[i], points[(i + 1) % n], points[j], points[(j + 1) % n]
                ):
                    raise ValueError(f"the polygon's edges {i} and {j} cross (it must be simple)")
        area = 0.5 * sum(
            points[i][0] * points[(i + 1) % n][1] - points[(i + 1) % n][0] * points[i][1]
            for i in range(n)
        )
        if abs(area) < 1e-9:
            raise ValueError("the polygon has no area")
        return self


class Geometry(_Model):
    """The static world: every shape is extruded from the ground up to its height."""

    walls: list[Wall] = []
    boxes: list[Box] = []
    cylinders: list[Cylinder] = []
    polygons: list[Polygon] = []

    def obstacles(self) -> list[Obstacle]:
        """Every shape (grid copies expanded) as a planar outline with a height."""
        found = [
            Obstacle(f"walls[{i}]", wall.outline_xy(), wall.height_m)
            for i, wall in enumerate(self.walls)
        ]
        for i, box in enumerate(self.boxes):
            for name, offset in _gridded(f"boxes[{i}]", box.grid):
                outline = rectangle_outline(
                    np.asarray(box.center) + offset, box.size_m, math.radians(box.yaw_deg)
                )
                found.append(Obstacle(name, outline, box.height_m))
        for i, cylinder in enumerate(self.cylinders):
            for name, offset in _gridded(f"cylinders[{i}]", cylinder.grid):
                outline = circle_outline(np.asarray(cylinder.center) + offset, cylinder.radius_m)
                found.append(Obstacle(name, outline, cylinder.height_m))
        for i, polygon in enumerate(self.polygons):
            found.append(Obstacle(f"polygons[{i}]", np.asarray(polygon.points), polygon.height_m))
        return found


# --- robot and sensors ---------------------------------------------------------------------


class GpsOrigin(_Model):
    """The geodetic point of the world frame's origin (WGS84)."""

    lat_deg: Annotated[float, Field(ge=-90, le=90)]
    lon_deg: Annotated[float, Field(ge=-180, le=180)]
    alt_m: float = 0.0


class RobotConfig(_Model):
    """A planar differential-drive robot with a disc footprint and motion limits."""

    radius_m: Positive = 0.3
    wheel_base_m: Positive = 0.4
    max_speed_mps: Positive = 1.2
    # 0.7 rad/s = 4° per scan at 10 Hz: KISS-ICP keeps track (it loses it beyond ~4.5°).
    max_turn_rate_radps: Positive = 0.7
    max_accel_mps2: Positive = 1.0
    max_angular_accel_radps2: Positive = 2.0


class LidarConfig(_Model):
    """A 2D scanning lidar on the robot's vertical axis, looking horizontally."""

    beams: Annotated[int, Field(ge=1, le=100_000)] = 720
    fov_deg: Annotated[float, Field(gt=0, le=360)] = 360.0
    min_range_m: NonNegative = 0.1
    max_range_m: Positive = 30.0
    range_noise_sigma_m: NonNegative = 0.01
    dropout_probability: Annotated[float, Field(ge=0, lt=1)] = 0.0
    rate_hz: Positive = 10.0
    mount_height_m: Positive = 0.5
    mount_yaw_deg: float = 0.0

    @model_validator(mode="after")
    def _ranges_ordered(self) -> LidarConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(
                f"min_range_m {self.min_range_m} must be below max_range_m {self.max_range_m}"
            )
        return self

    def angles_rad(self) -> NDArray[np.float64]:
        """Beam angles (B,) in the robot base frame: the mounting yaw is applied.

        A full circle has no duplicate beam at +180°; a partial fan includes both edges.
        """
        fov = math.radians(self.fov_deg)
        if self.fov_deg == 360.0:
            angles = -math.pi + np.arange(self.beams) * (fov / self.beams)
        elif self.beams == 1:
            angles = np.zeros(1)
        else:
            angles = np.linspace(-0.5 * fov, 0.5 * fov, self.beams)
        return angles + math.radians(self.mount_yaw_deg)


class TimeWindow(_Model):
    """A GPS outage from `start_s` to `end_s` (simulated seconds, end excluded)."""

    start_s: NonNegative
    end_s: NonNegative

    @model_validator(mode="after")
    def _ordered(self) -> TimeWindow:
        if self.end_s <= self.start_s:
            raise ValueError("end_s must be after start_s")
        return self


class Zone(_Model):
    """A disc of the world (under a roof, between tall buildings) without GPS reception."""

    center: Point2
    radius_m: Positive


class GpsConfig(_Model):
    """A GPS receiver: white noise per axis, outages and multipath outliers."""

    enabled: bool = False
    rate_hz: Annotated[float, Field(ge=1, le=10)] = 1.0
    sigma_m: Positive = 2.0
    sigma_vertical_m: NonNegative = 3.0
    outage_windows: list[TimeWindow] = []
    outage_zones: list[Zone] = []
    multipath_probability: Probability = 0.0
    multipath_magnitude_m: NonNegative = 20.0


class WheelOdometryConfig(_Model):
    """Wheel encoders: per-wheel random walk, wheel-radius and wheel-base calibration errors."""

    rate_hz: Positive = 50.0
    # Each wheel's travel error grows like k * sqrt(|travel|), independent of the rate; with
    # k = 0.002 and a 0.4 m wheel base the heading is off by about 4° (1σ) after 100 m.
    wheel_noise_per_sqrt_m: NonNegative = 0.002
    scale_error_left: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    scale_error_right: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    wheel_base_error: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0


# --- routes --------------------------------------------------------------------------------


class Goto(_Model):
    """Turn in place towards a waypoint, then drive straight to it and stop."""

    type: Literal["goto"]
    to: Point2
    max_speed_mps: Positive | None = None


class Rotate(_Model):
    """Turn in place by `angle_deg` (counter-clockwise positive; may exceed 360)."""

    type: Literal["rotate"]
    angle_deg: float

    @model_validator(mode="after")
    def _nonzero(self) -> Rotate:
        if self.angle_deg == 0:
            raise ValueError("a rotation by 0° does nothing; remove it")
        return self


class Wait(_Model):
    """Stand still."""

    type: Literal["wait"]
    seconds: Positive


class Repeat(_Model):
    """Run a block of segments `times` times."""

    type: Literal["repeat"]
    times: Annotated[int, Field(ge=1)]
    segments: Annotated[list[Segment], Field(min_length=1)]


Segment = Annotated[Goto | Rotate | Wait | Repeat, Field(discriminator="type")]
SEGMENT_TYPES = ("goto", "rotate", "wait", "repeat")
Repeat.model_rebuild()


def flatten_segments(segments: list[Segment]) -> Iterator[Goto | Rotate | Wait]:
    """The route's motions in order, `repeat` blocks unrolled."""
    for segment in segments:
        if isinstance(segment, Repeat):
            for _ in range(segment.times):
                yield from flatten_segments(segment.segments)
        else:
            yield segment


class RouteSensors(_Model):
    """Sensor settings of one route that differ from the world's: the keys named replace the
    world's `lidar` / `wheel_odometry` values on that route only (a cheaper lidar on one
    robot, say), so the world's other routes keep theirs. Validated as the resolved sections."""

    lidar: dict[str, Any] = {}
    wheel_odometry: dict[str, Any] = {}


class Route(_Model):
    """A start pose and a script of segments."""

    description: str = ""
    start: Point2
    heading_deg: float = 0.0
    segments: Annotated[list[Segment], Field(min_length=1)]
    sensors: RouteSensors = RouteSensors()


class WorldConfig(_Model):
    """A whole world file. The first route is the default."""

    name: str
    description: str = ""
    sim_rate_hz: Annotated[int, Field(ge=1, le=1000)] = 50
    # rayTestBatch threads. 0 (all cores) ran the office route 25% faster on an idle 2-core
    # machine but takes both cores; 1 leaves the other core to parallel runs (benchmarks/sim_speed).
    ray_threads: Annotated[int, Field(ge=0, le=64)] = 1
    gps_origin: GpsOrigin
    geometry: Geometry = Geometry()
    robot: RobotConfig = RobotConfig()
    lidar: LidarConfig = LidarConfig()
    gps: GpsConfig = GpsConfig()
    wheel_odometry: WheelOdometryConfig = WheelOdometryConfig()
    routes: Annotated[dict[str, Route], Field(min_length=1)]

    @property
    def default_route(self) -> str:
        return next(iter(self.routes))

    def for_route(self, route: str) -> WorldConfig:
        """This world with `route`'s sensor overrides applied (`Route.sensors`): the world a
        run of that route sees. Idempotent; the world itself where the route overrides
        nothing.

        Raises:
            ConfigError: no such route, or an override the sensor refuses.
        """
        if route not in self.routes:
            raise ConfigError(
                f"the world {self.name!r} has no route {route!r}; it has: {', '.join(self.routes)}"
            )
        sensors = self.routes[route].sensors
        if not sensors.lidar and not sensors.wheel_odometry:
            return self
        return self.model_copy(
            update={
                "lidar": _overridden(self.lidar, sensors.lidar, f"routes.{route}.sensors.lidar"),
                "wheel_odometry": _overridden(
                    self.wheel_odometry,
                    sensors.wheel_odometry,
                    f"routes.{route}.sensors.wheel_odometry",
                ),
            }
        )

    def steps_per(self, rate_hz: float, key: str) -> int:
        """Simulation steps between two samples of a sensor; the rate must divide sim_rate_hz."""
        ratio = self.sim_rate_hz / rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(
                f"{key}: {rate_hz:g} Hz does not divide the simulation rate {self.sim_rate_hz} Hz; "
                "choose a divisor or change sim_rate_hz"
            )
        return round(ratio)

    @model_validator(mode="after")
    def _consistent(self) -> WorldConfig:
        self.steps_per(self.lidar.rate_hz, "lidar.rate_hz")
        self.steps_per(self.gps.rate_hz, "gps.rate_hz")
        self.steps_per(self.wheel_odometry.rate_hz, "wheel_odometry.rate_hz")
        obstacles = ObstacleMap(self.geometry.obstacles())
        radius = self.robot.radius_m
        for route_name, route in self.routes.items():
            where = f"routes.{route_name}"
            if route.sensors.lidar or route.sensors.wheel_odometry:
                resolved = self.for_route(route_name)
                resolved.steps_per(resolved.lidar.rate_hz, f"{where}.sensors.lidar.rate_hz")
                resolved.steps_per(
                    resolved.wheel_odometry.rate_hz, f"{where}.sensors.wheel_odometry.rate_hz"
                )
            problem = obstacles.describe_overlap(np.asarray(route.start), radius)
            if problem:
                raise ConfigError(f"{where}.start: the start {route.start} {problem}")
            for path, goto in _gotos(route.segments, f"{where}.segments"):
                problem = obstacles.describe_overlap(np.asarray(goto.to), radius)
                if problem:
                    raise ConfigError(f"{path}.to: the waypoint {goto.to} {problem}")
        return self


def _overridden(section: _Model, override: dict[str, Any], where: str) -> Any:
    """`section` with the keys of `override` replaced, validated as a whole section."""
    if not override:
        return section
    try:
        return type(section).model_validate({**section.model_dump(), **override})
    except ValidationError as error:
        problem = _describe(error)
        if problem.startswith("(top level): "):  # a key of the section itself
            raise ConfigError(f"{where}: {problem.removeprefix('(top level): ')}") from None
        raise ConfigError(f"{where}.{problem}") from None


def _gotos(segments: list[Segment], path: str) -> Iterator[tuple[str, Goto]]:
    for i, segment in enumerate(segments):
        if isinstance(segment, Goto):
            yield f"{path}[{i}]", segment
        elif isinstance(segment, Repeat):
            yield from _gotos(segment.segments, f"{path}[{i}].segments")


# --- loading -------------------------------------------------------------------------------


def _key_path(loc: tuple[int | str, ...]) -> str:
    text = ""
    for i, part in enumerate(loc):
        if isinstance(part, int):
            text += f"[{part}]"
        elif part in SEGMENT_TYPES and i > 0 and isinstance(loc[i - 1], int):
            continue  # pydantic names the union member it tried; the file has no such key
        else:
            text += f".{part}" if text else str(part)
    return text or "(top level)"


def _describe(error: ValidationError) -> str:
    problems = []
    for item in error.errors():
        loc, message = item["loc"], item["msg"].removeprefix("Value error, ")
        if item["type"] == "missing" and loc and isinstance(loc[-1], int):
            loc, message = loc[:-1], f"expected a pair [x, y]; value {loc[-1] + 1} is missing"
        elif item["type"] == "missing":
            message = "a required key is missing"
        problems.append(f"{_key_path(loc)}: {message}")
    more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
    return problems[0] + more


def world_from_dict(data: Any, source: str = "<dict>", name: str = "world") -> WorldConfig:
    """Validate a parsed world document; errors name `source` and the key path."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: a world file must be a mapping of keys, not {type(data).__name__}"
        )
    data = {"name": name, **data}
    try:
        return WorldConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(f"{source}: {_describe(error)}") from None
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}") from None


def load_world(path: str | Path) -> WorldConfig:
    """Read and validate a YAML world file (the world's name defaults to the file's stem).

    Raises:
        ConfigError: unreadable file, bad YAML, unknown key, wrong type, impossible value,
            waypoint inside an obstacle; the message names the file and the key path.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"{path}: cannot read the world file: {error.strerror}") from None
    except UnicodeDecodeError as error:
        raise ConfigError(
            f"{path}: not a text YAML world file (byte {error.start} is not UTF-8)"
        ) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        reason = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise ConfigError(f"{path}: not valid YAML{where}: {reason}") from None
    return world_from_dict(data, str(path), path.stem)


def world_to_yaml(world: WorldConfig) -> str:
    """The resolved config (defaults filled in) as YAML that `load_world` reads back."""
    return yaml.safe_dump(world.model_dump(mode="json"), sort_keys=False, default_flow_style=None)
