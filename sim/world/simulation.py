"""One headless simulation of a world and route: events in time order.

    with Simulation(load_world("worlds/office.yaml"), route="loop", seed=0) as sim:
        for event in sim.run():
            ...

The robot's motion does not depend on the sensors, so the ground truth, the wheel odometry
and the GPS fixes are computed up front (vectorised); `run()` then walks the steps and casts
a lidar scan when one is due. At each step the events come in the order GroundTruth,
WheelOdometry, LidarScan, GpsFix (those due); a `Collision`, if the route hit something,
is the last event. Each sensor draws from its own random stream of `seed`, so switching
one sensor off or on leaves the others' readings unchanged. Several simulations may run
side by side: each owns its pybullet client (DIRECT, headless).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from sim.errors import SimError
from sim.world.config import WorldConfig
from sim.world.events import Collision, Event, GpsFix, GroundTruth, LidarScan, WheelOdometry
from sim.world.geometry2d import ObstacleMap
from sim.world.gps import simulate_fixes
from sim.world.lidar import Lidar
from sim.world.physics import PhysicsClient, build_robot, build_world, place_robot
from sim.world.routes import Trajectory, plan_route
from sim.world.wheel_odometry import integrate_wheel_odometry

__all__ = [
    "Collision",
    "Event",
    "GpsFix",
    "GroundTruth",
    "LidarScan",
    "Simulation",
    "WheelOdometry",
]

_ROBOT_HEIGHT_M = 0.4


def _wrapped(pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """A copy of (x, y, θ) with θ in [-π, π) (the trajectory keeps θ continuous)."""
    return np.array([pose[0], pose[1], (pose[2] + np.pi) % (2.0 * np.pi) - np.pi])


class Simulation:
    """A world, a route and a seed: deterministic sensor streams and ground truth."""

    def __init__(self, world: WorldConfig, route: str | None = None, seed: int = 0) -> None:
        route = world.default_route if route is None else route
        if route not in world.routes:
            raise SimError(
                f"the world {world.name!r} has no route {route!r}; "
                f"it has: {', '.join(world.routes)}"
            )
        world = world.for_route(route)  # the route's own sensor settings, if it has any
        self.world = world
        self.route = route
        self.seed = seed
        obstacles = world.geometry.obstacles()
        self.trajectory: Trajectory = plan_route(
            world.routes[route], world.robot, world.sim_rate_hz, ObstacleMap(obstacles)
        )
        self._lidar_every = world.steps_per(world.lidar.rate_hz, "lidar.rate_hz")
        self._odometry_every = world.steps_per(
            world.wheel_odometry.rate_hz, "wheel_odometry.rate_hz"
        )
        self._gps_every = world.steps_per(world.gps.rate_hz, "gps.rate_hz")
        self._client = PhysicsClient()
        build_world(self._client, obstacles)
        self._robot_id = build_robot(self._client, world.robot.radius_m, _ROBOT_HEIGHT_M)
        self.lidar = Lidar(self._client, world.lidar, world.ray_threads)

    @property
    def duration_s(self) -> float:
        """Simulated time from the start to the end of the route (or the collision)."""
        return self.trajectory.duration_s

    def ground_truth_at(self, t_s: float) -> NDArray[np.float64]:
        """The true pose (x, y, θ) at any time of the run (linear between steps, θ wrapped)."""
        if not 0.0 <= t_s <= self.duration_s + 1e-9:
            raise SimError(f"t_s = {t_s} s is outside the run [0, {self.duration_s} s]")
        times, poses = self.trajectory.t_s, self.trajectory.poses
        return _wrapped([np.interp(t_s, times, poses[:, i]) for i in range(3)])

    def _streams(self) -> tuple[np.random.Generator, ...]:
        return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(self.seed).spawn(3))

    def run(self) -> Iterator[Event]:
        """All events of the run in time order (each call replays the same run)."""
        if self._client is None:
            raise SimError("this simulation is closed; create a new one to run again")
        world, trajectory = self.world, self.trajectory
        lidar_rng, gps_rng, odometry_rng = self._streams()
        poses = trajectory.poses
        times = trajectory.t_s
        odometry = integrate_wheel_odometry(
            world.wheel_odometry,
            world.robot.wheel_base_m,
            poses[0],
            trajectory.step_distance_m,
            trajectory.step_turn_rad,
            odometry_rng,
        )
        fixes: dict[int, GpsFix] = {}
        if world.gps.enabled:
            due = np.arange(0, len(poses), self._gps_every)
            found = simulate_fixes(world.gps, world.gps_origin, times[due], poses[due, :2], gps_rng)
            fixes = {round(fix.t_s * world.sim_rate_hz): fix for fix in found}
        angles = self.lidar.angles_rad.copy()
        angles.setflags(write=False)  # shared by every scan of the run
        for step in range(len(poses)):
            t_s = float(times[step])
            pose = poses[step]
            yield GroundTruth(t_s, _wrapped(pose))
            if step % self._odometry_every == 0:
                yield WheelOdometry(t_s, _wrapped(odometry[step]))
            if step % self._lidar_every == 0:
                place_robot(self._client, self._robot_id, pose, _ROBOT_HEIGHT_M)
                yield LidarScan(t_s, self.lidar.scan(pose, lidar_rng), angles)
            if step in fixes:
                yield fixes[step]
        if trajectory.collision is not None:
            yield Collision(
                trajectory.collision.step / world.sim_rate_hz,
                _wrapped(poses[-1]),
                trajectory.collision.obstacle,
            )

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self._client is not None:
            self._client.disconnect()
            self._client = None

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
