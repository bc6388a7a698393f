"""Place recognition that needs no estimate: a polar occupancy descriptor of each keyframe's
local map, retrieved by its rotation-invariant ring key.

The estimate's loop candidates are the keyframes near the back-end's estimate, nearest
first, so the right place is looked at only if the estimate puts it among the nearest. Here a
keyframe is described by what it sees (Scan Context, Kim & Kim 2018, on a 2D occupancy grid)
and the candidates come from appearance alone:

    recognizer = PlaceRecognizer(config, ring_m, sector_deg, radius_m, history_m)
    recognizer.add(keyframes)                       # descriptors of the new keyframes
    for match in recognizer.candidates(k, last):    # earlier keyframes that look alike
        match.i, match.heading_rad, match.distance

The descriptor of keyframe k is the polar occupancy (rings x sectors, centred on k, in k's
frame) of its own scan and of the scans of the keyframes before it over `history_m` of
travel, placed by the front-end's odometry (a 180° scan sees ahead; the earlier scans fill in
what is behind). Its ring key (occupied share of each ring) does not change when the robot
turns; candidates are the nearest ring keys (a KD-tree) among keyframes far enough behind,
re-ranked by the descriptor distance at the best sector shift, which also gives the heading
between the two keyframes. Verification is the caller's (`frontends.pipeline.FrontEnd`):
the correlative search and acceptance tests of `frontends.loop_closure` around that heading
and, unless switched off, agreement with the estimate's uncertainty (appearance alone admits
aliases on long corridors: docs/decisions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from frontends.config import PlaceRecognitionConfig
from frontends.keyframes import Keyframe


@dataclass(frozen=True)
class PlaceMatch:
    """Earlier keyframe `i` that looks like keyframe `k`: `heading_rad` is θ_ik, the heading
    of k in i's frame from the best sector shift; `distance` the descriptor distance there
    (0: identical, 1: nothing in common); `other_heading_rad` the best shift at least a
    quarter turn away (`best_shifts`)."""

    i: int
    k: int
    heading_rad: float
    distance: float
    other_heading_rad: float


def polar_occupancy(
    xy: NDArray[np.float64], rings: int, sectors: int, radius_m: float
) -> NDArray[np.bool_]:
    """`(rings, sectors)` occupancy of `(P, 2)` points around the origin: ring r holds the
    points at range [r, r+1)·radius/rings, sector s those at bearing [s, s+1)·2π/sectors
    from -π. Points beyond `radius_m` are left out."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.zeros((rings, sectors), dtype=bool)
    r = np.hypot(xy[:, 0], xy[:, 1])
    inside = r < radius_m
    ring = np.minimum((r[inside] / radius_m * rings).astype(np.int64), rings - 1)
    bearing = np.arctan2(xy[inside, 1], xy[inside, 0])
    sector = np.floor((bearing + math.pi) / (2.0 * math.pi) * sectors).astype(np.int64) % sectors
    out[ring, sector] = True
    return out


def ring_key(descriptor: NDArray[np.bool_]) -> NDArray[np.float64]:
    """The occupied share of each ring: unchanged by any rotation of the scan by a whole
    sector (a cyclic shift of the columns), nearly so by any other."""
    return descriptor.mean(axis=1)


def aligned_distances(a: NDArray[np.bool_], others: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Scan Context's distances of descriptor `a` to each of `others` `(n, rings, sectors)`,
    `(n, shifts)`: for each cyclic shift `s` of the other's sectors, the mean cosine distance
    between a's columns and the other's shifted columns (columns empty in either left out);
    at the best shift a's sector j holds what the other's sector j - s does."""
    a = a.astype(np.float64)
    b = np.asarray(others, dtype=np.float64).reshape(-1, *a.shape)
    sectors = a.shape[1]
    # column products of every pair of sectors at once: M[n, j, l] = a[:, j] · b[n, :, l]
    products = np.matmul(a.T, b)
    na = np.sqrt(a.sum(axis=0))  # binary columns: the norm is √(occupied cells)
    nb = np.sqrt(b.sum(axis=1))  # (n, sectors)
    norms = na[None, :, None] * nb[:, None, :]
    cosine = np.divide(products, norms, out=np.zeros_like(products), where=norms > 0)
    # shift s pairs a's column j with the other's column j - s
    j = np.arange(sectors)
    partner = (j[None, :] - j[:, None]) % sectors  # (shifts, sectors)
    paired = cosine[:, j[None, :], partner]  # (n, shifts, sectors)
    both = (norms > 0)[:, j[None, :], partner]
    count = both.sum(axis=2)
    distance = np.where(count > 0, 1.0 - paired.sum(axis=2) / np.maximum(count, 1), 1.0)
    return distance


def best_shifts(distance: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Per row of `(n, shifts)` distances, the best shift and the best one at least a
    quarter turn from it: a corridor or a symmetric room looks alike turned by half a turn,
    so the second is the heading to try when the first does not register."""
    sectors = distance.shape[1]
    best = np.argmin(distance, axis=1)
    gap = (np.arange(sectors)[None, :] - best[:, None]) % sectors
    far = np.minimum(gap, sectors - gap) >= sectors / 4.0
    second = np.argmin(np.where(far, distance, np.inf), axis=1)
    return best, second


def aligned_distance(a: NDArray[np.bool_], b: NDArray[np.bool_]) -> tuple[float, int]:
    """The smallest of `aligned_distances` of one pair, and its shift."""
    distance = aligned_distances(a, b[None])[0]
    shift = int(np.argmin(distance))
    return float(distance[shift]), shift


class PlaceRecognizer:
    """Descriptors of the keyframes so far and the nearest ones to a new keyframe.

    Args:
        config: how many candidates are retrieved and kept (`PlaceRecognitionConfig`).
        ring_m, sector_deg, radius_m: the descriptor's cells and reach.
        history_m: travel behind each keyframe whose scans join its descriptor.
        spread: candidates closer than this many keyframes to a better one are dropped.
    """

    def __init__(
        self,
        config: PlaceRecognitionConfig,
        ring_m: float,
        sector_deg: float,
        radius_m: float,
        history_m: float,
        spread: int = 0,
    ):
        if not (ring_m > 0 and sector_deg > 0 and radius_m > ring_m and history_m >= 0):
            raise ValueError(
                f"place recognition needs 0 < ring ({ring_m} m) < radius ({radius_m} m), a "
                f"positive sector ({sector_deg}°) and a history ≥ 0 ({history_m} m)"
            )
        self.config = config
        self.rings = max(1, math.ceil(radius_m / ring_m))
        self.sectors = max(4, round(360.0 / sector_deg))
        self.radius_m = self.rings * ring_m
        self.history_m = history_m
        self.spread = spread
        self._descriptors: list[NDArray[np.bool_]] = []
        self._keys = np.zeros((16, self.rings))  # row k: keyframe k's ring key
        self._travel: list[float] = []  # odometry path length up to each keyframe
        # the ring keys of keyframes [0, len) in a tree, rebuilt when those not in it would
        # be as many as those in it (amortised O(n log n)); the rest are searched directly
        self._tree: cKDTree | None = None
        self._tree_size = 0

    @property
    def sector_rad(self) -> float:
        return 2.0 * math.pi / self.sectors

    def add(self, keyframes: list[Keyframe]) -> None:
        """Describe every keyframe of `keyframes` not described yet (in order)."""
        for k in range(len(self._descriptors), len(keyframes)):
            kf = keyframes[k]
            if k == 0:
                self._travel.append(0.0)
            else:
                step = keyframes[k - 1].T_odom_base.inverse() @ kf.T_odom_base
                self._travel.append(self._travel[-1] + math.hypot(step.x, step.y))
            first = k
            while first > 0 and self._travel[k] - self._travel[first - 1] <= self.history_m:
                first -= 1
            to_k = kf.T_odom_base.inverse()
            parts = [
                (to_k @ keyframes[j].T_odom_base) @ keyframes[j].points_map[:, :2]
                for j in range(first, k + 1)
            ]
            descriptor = polar_occupancy(
                np.concatenate(parts), self.rings, self.sectors, self.radius_m
            )
            self._descriptors.append(descriptor)
            if k == len(self._keys):  # room for twice as many ring keys
                self._keys = np.concatenate([self._keys, np.zeros_like(self._keys)])
            self._keys[k] = ring_key(descriptor)

    def _nearest_keys(self, key: NDArray[np.float64], last: int, n: int) -> NDArray[np.intp]:
        """The `n` keyframes `i ≤ last` with the nearest ring keys (fewer if there are not
        that many), nearest first."""
        if last >= 2 * self._tree_size:
            self._tree = cKDTree(self._keys[: last + 1])
            self._tree_size = last + 1
        index = np.zeros(0, dtype=np.intp)
        distance = np.zeros(0)
        if self._tree is not None:
            # the tree may hold keyframes past `last` (a later query for an earlier one):
            # ask for enough to still have n once those are dropped
            extra = max(0, self._tree_size - 1 - last)
            d, i = self._tree.query(key, k=min(n + extra, self._tree_size))
            d, i = np.atleast_1d(d), np.atleast_1d(i)
            keep = i <= last
            index, distance = i[keep], d[keep]
        if last >= self._tree_size:
            tail = self._keys[self._tree_size : last + 1]
            index = np.concatenate([index, np.arange(self._tree_size, last + 1)])
            distance = np.concatenate([distance, np.linalg.norm(tail - key, axis=1)])
        order = np.argsort(distance, kind="stable")[:n]
        return index[order].astype(np.intp)

    def _heading(self, shift: int) -> float:
        return math.remainder(-int(shift) * self.sector_rad, 2.0 * math.pi)

    def candidates(self, k: int, last: int) -> list[PlaceMatch]:
        """Keyframes `i ≤ last` that look like keyframe `k`: the config's `retrieved` nearest
        by ring key, re-ranked by `aligned_distance`, the best `candidates` of them, spread
        out (none within `spread` keyframes of a better one: their local maps overlap)."""
        c = self.config
        if last < 0:
            return []
        nearest = self._nearest_keys(self._keys[k], last, c.retrieved)
        if len(nearest) == 0:
            return []
        distances = aligned_distances(
            self._descriptors[k], np.array([self._descriptors[i] for i in nearest])
        )
        best, second = best_shifts(distances)
        # k's sector j holds what i's sector j - shift does, and a bearing φ in k's frame
        # is φ + θ_ik in i's: θ_ik = -shift sectors
        scored = [
            (float(distances[row, b]), int(i), self._heading(b), self._heading(o))
            for row, (i, b, o) in enumerate(zip(nearest, best, second, strict=True))
        ]
        scored.sort()
        out: list[PlaceMatch] = []
        for distance, i, heading, other in scored:
            if all(abs(i - m.i) > self.spread for m in out):
                out.append(PlaceMatch(i, k, heading, distance, other))
            if len(out) == c.candidates:
                break
        return out
