"""Planar footprints of the static world: obstacle outlines, clearance and containment.

The robot moves in the plane, so whether it touches an obstacle is a 2D question: does the
disc of its footprint overlap the obstacle's outline? Answering it here with numpy (instead
of a pybullet contact query) is exact, costs microseconds, and also serves the config check
"is this waypoint inside a wall". pybullet only casts the lidar rays (`sim.world.physics`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Obstacle:
    """One extruded obstacle: a closed outline (N, 2) in the world frame, metres, and a height."""

    name: str
    outline_xy: NDArray[np.float64]
    height_m: float


class ObstacleMap:
    """All obstacle edges as flat arrays, for vectorised distance and inside tests."""

    def __init__(self, obstacles: Sequence[Obstacle]) -> None:
        self.obstacles = tuple(obstacles)
        starts, ends, owners = [], [], []
        for index, obstacle in enumerate(self.obstacles):
            outline = np.asarray(obstacle.outline_xy, dtype=np.float64)
            starts.append(outline)
            ends.append(np.roll(outline, -1, axis=0))
            owners.append(np.full(len(outline), index))
        self._a = np.concatenate(starts) if starts else np.zeros((0, 2))
        self._b = np.concatenate(ends) if ends else np.zeros((0, 2))
        self._owner = np.concatenate(owners) if owners else np.zeros(0, dtype=int)
        self._all = np.arange(len(self._a))

    def edges_near(
        self, lo_xy: NDArray[np.float64], hi_xy: NDArray[np.float64]
    ) -> NDArray[np.int_]:
        """Indices of the edges whose bounding box meets the box [lo_xy, hi_xy]."""
        edge_lo = np.minimum(self._a, self._b)
        edge_hi = np.maximum(self._a, self._b)
        overlap = np.all((edge_lo <= hi_xy) & (edge_hi >= lo_xy), axis=1)
        return np.flatnonzero(overlap)

    def nearest_edge(
        self, point_xy: NDArray[np.float64], edges: NDArray[np.int_] | None = None
    ) -> tuple[float, int]:
        """Distance (m) from a point to the nearest edge, and that edge's obstacle (-1: none)."""
        edges = self._all if edges is None else edges
        if len(edges) == 0:
            return float("inf"), -1
        a, b = self._a[edges], self._b[edges]
        d = b - a
        t = np.clip(np.einsum("ij,ij->i", point_xy - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
        distances = np.hypot(*(a + t[:, None] * d - point_xy).T)
        nearest = int(np.argmin(distances))
        return float(distances[nearest]), int(self._owner[edges[nearest]])

    def containing(self, point_xy: NDArray[np.float64]) -> int:
        """The obstacle whose outline contains the point (even-odd rule), or -1."""
        if len(self._a) == 0:
            return -1
        x, y = point_xy
        ay, by = self._a[:, 1], self._b[:, 1]
        straddles = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = self._a[:, 0] + (y - ay) * (self._b[:, 0] - self._a[:, 0]) / (by - ay)
        crossings = np.bincount(
            self._owner[straddles & (x < x_cross)], minlength=len(self.obstacles)
        )
        inside = np.flatnonzero(crossings % 2 == 1)
        return int(inside[0]) if len(inside) else -1

    def blocking(
        self, point_xy: NDArray[np.float64], radius_m: float, edges: NDArray[np.int_] | None = None
    ) -> int:
        """The obstacle a disc of `radius_m` at `point_xy` overlaps (edges only), or -1.

        A disc that moves less than its radius per check cannot jump inside an outline
        without first touching an edge, so the edge test suffices while driving.
        """
        distance, owner = self.nearest_edge(np.asarray(point_xy, dtype=np.float64), edges)
        return owner if distance < radius_m else -1

    def describe_overlap(self, point_xy: NDArray[np.float64], radius_m: float) -> str | None:
        """Why a disc at `point_xy` does not fit (inside or too near which obstacle), or None."""
        point_xy = np.asarray(point_xy, dtype=np.float64)
        inside = self.containing(point_xy)
        if inside >= 0:
            return f"is inside {self.obstacles[inside].name}"
        distance, owner = self.nearest_edge(point_xy)
        if distance < radius_m:
            return (
                f"is {distance:.3f} m from {self.obstacles[owner].name}, closer than the robot's "
                f"radius {radius_m:g} m"
            )
        return None


def circle_outline(
    center_xy: Sequence[float], radius_m: float, max_sagitta_m: float = 0.005
) -> NDArray[np.float64]:
    """A regular polygon inscribed in a circle, fine enough that it departs < max_sagitta_m."""
    sides = int(
        np.clip(np.ceil(np.pi / np.arccos(max(0.0, 1.0 - max_sagitta_m / radius_m))), 12, 128)
    )
    angles = np.arange(sides) * (2.0 * np.pi / sides)
    return np.column_stack(
        [center_xy[0] + radius_m * np.cos(angles), center_xy[1] + radius_m * np.sin(angles)]
    )


def rectangle_outline(
    center_xy: Sequence[float], size_xy_m: Sequence[float], yaw_rad: float
) -> NDArray[np.float64]:
    """The four corners (counter-clockwise) of a rotated rectangle."""
    half = 0.5 * np.asarray(size_xy_m, dtype=np.float64)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return corners @ np.array([[c, s], [-s, c]]) + np.asarray(center_xy, dtype=np.float64)


Point = Sequence[float]


def segments_intersect(p1: Point, p2: Point, q1: Point, q2: Point) -> bool:
    """Whether two closed segments cross or touch (orientation test)."""

    def orient(a: Point, b: Point, c: Point) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and 0 not in (d1, d2, d3, d4):
        return True

    def on_segment(a: Point, b: Point, c: Point) -> bool:
        return (
            orient(a, b, c) == 0
            and min(a[0], b[0]) <= c[0] <= max(a[0], b[0])
            and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])
        )

    return (
        on_segment(q1, q2, p1)
        or on_segment(q1, q2, p2)
        or on_segment(p1, p2, q1)
        or on_segment(p1, p2, q2)
    )
