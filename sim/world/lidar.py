"""A 2D lidar by `rayTestBatch`: horizontal rays from the robot's axis at the mounting height.

Ranges are measured from the lidar's centre, which sits on the robot's vertical axis, and the
angles are in the robot base frame (the mounting yaw applied): a return is the point
(r cos a, r sin a) of the base frame. Beams that hit nothing within `max_range_m`, closer
than `min_range_m`, or that drop out are `inf`, never a made-up range. Rays start on the
robot's axis, and the robot body has no collision shape, so no ray starts inside a shape.
"""

from __future__ import annotations

from operator import itemgetter
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from sim.world.config import LidarConfig

if TYPE_CHECKING:
    from sim.world.physics import PhysicsClient

# pybullet refuses batches above MAX_RAY_INTERSECTION_BATCH_SIZE (16384 - 1).
MAX_RAYS_PER_BATCH = 16_383


class Lidar:
    """Casts one scan per call in a given pybullet client."""

    def __init__(self, client: PhysicsClient, config: LidarConfig, num_threads: int = 1) -> None:
        self.config = config
        self.angles_rad = config.angles_rad()
        self._client = client
        self._num_threads = num_threads
        # Ray end points go to pybullet as numpy arrays, reused: faster than lists (measured).
        beams = len(self.angles_rad)
        self._starts = np.empty((beams, 3))
        self._ends = np.empty((beams, 3))
        self._ends[:, 2] = config.mount_height_m

    def true_ranges_m(self, pose: NDArray[np.float64]) -> NDArray[np.float64]:
        """Noise-free ranges (B,) from the planar pose (x, y, θ); `inf` where nothing is hit."""
        reach = self.config.max_range_m
        x, y, theta = float(pose[0]), float(pose[1]), float(pose[2])
        world_angles = theta + self.angles_rad
        self._starts[:] = (x, y, self.config.mount_height_m)
        self._ends[:, 0] = x + reach * np.cos(world_angles)
        self._ends[:, 1] = y + reach * np.sin(world_angles)
        beams = len(world_angles)
        hits = []
        for first in range(0, beams, MAX_RAYS_PER_BATCH):
            batch = slice(first, first + MAX_RAYS_PER_BATCH)
            hits.extend(
                self._client.rayTestBatch(
                    self._starts[batch], self._ends[batch], numThreads=self._num_threads
                )
            )
        # A miss reports hitFraction 1.0, so one pass over the results suffices; a return at
        # exactly max_range_m is counted as out of range.
        fraction = np.fromiter(map(itemgetter(2), hits), dtype=np.float64, count=beams)
        return np.where(fraction < 1.0, fraction * reach, np.inf)

    def scan(self, pose: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
        """One noisy scan (B,) from the planar pose: range noise, dropouts, range limits."""
        config = self.config
        ranges = self.true_ranges_m(pose)
        beams = len(ranges)
        if config.range_noise_sigma_m > 0:
            ranges = ranges + rng.normal(0.0, config.range_noise_sigma_m, beams)
        if config.dropout_probability > 0:
            ranges[rng.random(beams) < config.dropout_probability] = np.inf
        ranges[(ranges < config.min_range_m) | (ranges > config.max_range_m)] = np.inf
        return ranges
