"""Scripted routes: turn the segments of a `Route` into a ground-truth trajectory.

`goto` is turn-then-drive: rotate in place to face the waypoint, drive straight to it, stop.
Motions are pure rotations or pure translations, so the pose is computed in closed form from
the progress along each motion (a `rotate` leaves x and y bit-for-bit unchanged, a `goto`
ends on its waypoint up to rounding). The robot stops at the first pose whose footprint
would overlap an obstacle; the trajectory then ends there and the collision is reported.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.world.config import Goto, RobotConfig, Rotate, Route, Wait, flatten_segments
from sim.world.geometry2d import ObstacleMap
from sim.world.robot import limited_step

logger = logging.getLogger(__name__)

# Below this heading error a goto drives without turning first (1e-7 rad over 1 km: 0.1 mm).
_ALIGNED_RAD = 1e-7


@dataclass(frozen=True)
class RouteCollision:
    """Where a route was stopped: the step that would have overlapped `obstacle`."""

    step: int
    obstacle: str


@dataclass(frozen=True)
class Trajectory:
    """Ground truth at every simulation step.

    poses: (N, 3) x, y (m, world frame) and heading (rad, continuous, not wrapped) at
    t_s = k / rate_hz; step_distance_m, step_turn_rad: (N,) the motion of the step ending
    at k (0 for k = 0), what the wheels measure.
    """

    rate_hz: int
    poses: NDArray[np.float64]
    step_distance_m: NDArray[np.float64]
    step_turn_rad: NDArray[np.float64]
    collision: RouteCollision | None

    @property
    def t_s(self) -> NDArray[np.float64]:
        return np.arange(len(self.poses)) / self.rate_hz

    @property
    def duration_s(self) -> float:
        return (len(self.poses) - 1) / self.rate_hz


class _StoppedError(Exception):
    def __init__(self, obstacle: str) -> None:
        self.obstacle = obstacle


class _Planner:
    def __init__(self, robot: RobotConfig, rate_hz: int, obstacles: ObstacleMap) -> None:
        self.robot = robot
        self.dt_s = 1.0 / rate_hz
        self.obstacles = obstacles
        self.poses: list[tuple[float, float, float]] = []
        self.distance: list[float] = []
        self.turn: list[float] = []

    def _append(self, pose: tuple[float, float, float], distance: float, turn: float) -> None:
        self.poses.append(pose)
        self.distance.append(distance)
        self.turn.append(turn)

    def rotate(self, angle_rad: float) -> None:
        x, y, theta0 = self.poses[-1]
        sign, total = math.copysign(1.0, angle_rad), abs(angle_rad)
        robot = self.robot
        done, speed, arrived = 0.0, 0.0, False
        while not arrived:
            step, speed, arrived = limited_step(
                total - done,
                speed,
                robot.max_turn_rate_radps,
                robot.max_angular_accel_radps2,
                self.dt_s,
            )
            done = total if arrived else done + step
            self._append((x, y, theta0 + sign * done), 0.0, sign * step)

    def drive(self, goal: tuple[float, float], max_speed: float) -> None:
        x0, y0, theta = self.poses[-1]
        length = math.hypot(goal[0] - x0, goal[1] - y0)
        ux, uy = math.cos(theta), math.sin(theta)
        radius = self.robot.radius_m
        lo = np.minimum([x0, y0], goal) - radius
        hi = np.maximum([x0, y0], goal) + radius
        nearby = self.obstacles.edges_near(lo, hi)
        done, speed, arrived = 0.0, 0.0, False
        while not arrived:
            step, speed, arrived = limited_step(
                length - done, speed, max_speed, self.robot.max_accel_mps2, self.dt_s
            )
            done = length if arrived else done + step
            x, y = goal if arrived else (x0 + done * ux, y0 + done * uy)
            blocking = self.obstacles.blocking(np.array([x, y]), radius, nearby)
            if blocking >= 0:
                raise _StoppedError(self.obstacles.obstacles[blocking].name)
            self._append((float(x), float(y), theta), step, 0.0)

    def goto(self, segment: Goto) -> None:
        x, y, theta = self.poses[-1]
        if math.hypot(segment.to[0] - x, segment.to[1] - y) < 1e-9:
            return
        bearing = math.atan2(segment.to[1] - y, segment.to[0] - x)
        error = math.remainder(bearing - theta, 2.0 * math.pi)
        if abs(error) > _ALIGNED_RAD:
            self.rotate(error)
        max_speed = min(self.robot.max_speed_mps, segment.max_speed_mps or math.inf)
        self.drive(segment.to, max_speed)

    def wait(self, seconds: float) -> None:
        pose = self.poses[-1]
        for _ in range(max(1, round(seconds / self.dt_s))):
            self._append(pose, 0.0, 0.0)


def plan_route(
    route: Route, robot: RobotConfig, rate_hz: int, obstacles: ObstacleMap
) -> Trajectory:
    """Follow `route` within the robot's limits at `rate_hz`; stop at a collision."""
    planner = _Planner(robot, rate_hz, obstacles)
    planner._append((route.start[0], route.start[1], math.radians(route.heading_deg)), 0.0, 0.0)
    collision = None
    try:
        for segment in flatten_segments(route.segments):
            if isinstance(segment, Goto):
                planner.goto(segment)
            elif isinstance(segment, Rotate):
                planner.rotate(math.radians(segment.angle_deg))
            elif isinstance(segment, Wait):
                planner.wait(segment.seconds)
    except _StoppedError as stop:
        collision = RouteCollision(step=len(planner.poses), obstacle=stop.obstacle)
        logger.warning(
            "collision: the robot stopped at t=%.2f s, before touching %s",
            len(planner.poses) / rate_hz,
            stop.obstacle,
        )
    return Trajectory(
        rate_hz=rate_hz,
        poses=np.array(planner.poses, dtype=np.float64),
        step_distance_m=np.array(planner.distance, dtype=np.float64),
        step_turn_rad=np.array(planner.turn, dtype=np.float64),
        collision=collision,
    )
