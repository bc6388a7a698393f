"""The static world in pybullet: every obstacle's sides as one static triangle mesh.

Why a triangle mesh rather than pybullet's box and cylinder primitives: the lidar only
casts horizontal rays, and Bullet answers those against a static mesh through one bounding
volume hierarchy, about 3x faster than against hundreds of primitives (measured in this
repo, campus-like world), with exact (double precision) hit distances. Only the side faces
are built (no caps): a horizontal ray can only hit a side, and without caps a concave
polygon needs no triangulation. Both faces of a triangle report hits.

The robot is a body without a collision shape, placed at the ground-truth pose: the lidar
rays start on its axis and can never hit it (nor start inside it); collisions with the
world are decided in the plane by `sim.world.geometry2d`.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.errors import SimError
from sim.world.geometry2d import Obstacle


@contextmanager
def _silenced(*fds: int) -> Iterator[None]:
    """Send file descriptors to /dev/null for a moment: pybullet's C code prints banners."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    try:
        with open(os.devnull, "wb") as devnull:
            for fd in fds:
                os.dup2(devnull.fileno(), fd)
        yield
    finally:
        for fd, copy in zip(fds, saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)


with _silenced(1, 2):  # "pybullet build time: ..." on import
    import pybullet


class PhysicsClient:
    """One pybullet connection of its own: `client.rayTestBatch(...)` calls pybullet with
    this connection's `physicsClientId`, never the module-global default connection.

    Unlike `pybullet_utils.BulletClient`, `disconnect()` forgets the id, so a later garbage
    collection cannot disconnect another simulation that was given the same id meanwhile.
    """

    def __init__(self) -> None:
        self._pid = os.getpid()
        with _silenced(1):  # "argv[0]=" on connect
            self.id = pybullet.connect(pybullet.DIRECT)
        if self.id < 0:
            raise SimError("pybullet could not open a DIRECT connection")

    def __getattr__(self, name: str) -> Any:
        attribute = getattr(pybullet, name)
        if callable(attribute):
            return functools.partial(attribute, physicsClientId=self.id)
        return attribute

    def disconnect(self) -> None:
        """Close the connection (idempotent)."""
        if self.id >= 0 and self._pid == os.getpid():
            pybullet.disconnect(physicsClientId=self.id)
        self.id = -1

    def __del__(self) -> None:
        if getattr(self, "id", -1) >= 0:
            self.disconnect()


# pybullet caps the vertices of one mesh shape (measured: 72,000 accepted, 216,000 refused),
# so large worlds are split into several static bodies.
_MAX_VERTICES_PER_BODY = 60_000


def side_quads(obstacles: Sequence[Obstacle]) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """Vertices (4Q, 3) and triangle indices (6Q,) of every obstacle's side faces."""
    vertices, indices = [], []
    count = 0
    for obstacle in obstacles:
        a = np.asarray(obstacle.outline_xy, dtype=np.float64)
        b = np.roll(a, -1, axis=0)
        n = len(a)
        zeros, tops = np.zeros(n), np.full(n, obstacle.height_m)
        quad = np.stack(
            [np.c_[a, zeros], np.c_[b, zeros], np.c_[b, tops], np.c_[a, tops]], axis=1
        ).reshape(-1, 3)
        base = count + 4 * np.arange(n)[:, None]
        vertices.append(quad)
        indices.append((base + np.array([0, 1, 2, 0, 2, 3])).ravel())
        count += 4 * n
    if not vertices:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int32)
    return np.concatenate(vertices), np.concatenate(indices).astype(np.int32)


def build_world(client: PhysicsClient, obstacles: Sequence[Obstacle]) -> list[int]:
    """Create the static bodies of `obstacles` in `client`; returns their body ids."""
    bodies = []
    chunk: list[Obstacle] = []
    chunk_vertices = 0
    for obstacle in [*obstacles, None]:
        size = 0 if obstacle is None else 4 * len(obstacle.outline_xy)
        if chunk and (obstacle is None or chunk_vertices + size > _MAX_VERTICES_PER_BODY):
            vertices, indices = side_quads(chunk)
            try:
                shape = client.createCollisionShape(
                    pybullet.GEOM_MESH, vertices=vertices.tolist(), indices=indices.tolist()
                )
            except pybullet.error:
                shape = -1
            if shape < 0:
                raise SimError(f"pybullet refused a mesh of {len(vertices)} vertices")
            bodies.append(client.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape))
            chunk, chunk_vertices = [], 0
        if obstacle is not None:
            chunk.append(obstacle)
            chunk_vertices += size
    return bodies


def build_robot(client: PhysicsClient, radius_m: float, height_m: float) -> int:
    """A visual-only robot body (no collision shape, so rays pass through it)."""
    visual = client.createVisualShape(pybullet.GEOM_CYLINDER, radius=radius_m, length=height_m)
    return client.createMultiBody(
        baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=visual
    )


def place_robot(
    client: PhysicsClient, robot_id: int, pose: NDArray[np.float64], height_m: float
) -> None:
    """Put the robot body at the planar pose (x, y, θ) of the ground truth."""
    half = 0.5 * pose[2]
    client.resetBasePositionAndOrientation(
        robot_id, [pose[0], pose[1], 0.5 * height_m], [0.0, 0.0, np.sin(half), np.cos(half)]
    )
