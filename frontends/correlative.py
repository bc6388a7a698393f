"""Correlative scan matching by branch and bound: the best rigid placement of a scan in a map.

ICP (KISS-ICP's or point-to-line) converges to the nearest minimum, so a loop closure whose
prior is metres or tens of degrees off (odometry drift before the loop closes) is lost. Here
every placement of a window is scored, exactly, without visiting most of them (Olson 2009,
"Real-time correlative scan matching"; Cartographer's fast correlative scan matcher):

    grid = CorrelativeGrid(map_xy, resolution_m)      # once per map, its pyramid on demand
    placements = correlative_search(scan_xy, grid, prior, window_m, window_rad)

The map is a likelihood grid (a Gaussian of the distance to the nearest map point, quantised
to a byte). Level h of its pyramid holds, at each cell, the maximum of the 2^h x 2^h block of
fine cells starting there, so a scan scored on level h bounds every placement within that
block from above. For each rotation (stepped so the far points move one cell) the window is
covered by blocks of the top level; blocks whose bound cannot reach the best placement found
are dropped, the others split in four, level by level down to single cells, all blocks of a
level scored at once in numpy. The placements returned are the best one and every distinct
one that scores nearly as well (the aliases a caller's uniqueness test must see).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.se2 import SE2

#: Likelihoods are stored as bytes (Cartographer does the same): 1/255 is far below what a
#: score of a few hundred points resolves, and a map's whole pyramid stays small.
_QUANTUM = 255
#: Cells of zero likelihood around the map: exp(-d²/2) < 1/(2·255) from 3.4 cells on, so the
#: border reads exactly 0 and a point clipped onto it scores nothing.
_BORDER_CELLS = 4
#: The largest squared distance (cells²) whose likelihood byte is not 0:
#: rint(255 exp(-s/2)) >= 1 iff s <= 2 ln(510) = 12.5.
_REACH_SQUARED = int(2.0 * math.log(2 * _QUANTUM))
#: The cell offsets (d², dr, dc) within that reach, farthest first.
_OFFSETS = sorted(
    (
        (dr * dr + dc * dc, dr, dc)
        for dr in range(-4, 5)
        for dc in range(-4, 5)
        if dr * dr + dc * dc <= _REACH_SQUARED
    ),
    reverse=True,
)
#: Blocks scored at once (bounds the temporary (blocks x points) index arrays to ~10 MB).
_CHUNK = 4096


@dataclass(frozen=True)
class Placement:
    """A placement `T_map_scan` and its score: the mean likelihood of the scan's points."""

    T: SE2
    score: float


def _likelihood(cells: NDArray[np.int64], shape: tuple[int, int]) -> NDArray[np.uint8]:
    """The quantised likelihood `rint(255 exp(-d²/2))` of a grid of `shape` (rows, columns),
    d the distance (cells) from each cell to the nearest of `cells` (x = column, y = row).

    Exactly what a Euclidean distance transform of the whole grid gives, computed only where
    it is not zero: beyond `_REACH_SQUARED` the byte is 0, so each cell's squared distance is
    the smallest over the occupied cells within that reach (offsets applied farthest first,
    so the nearest is written last). An 80 m scan's map covers ~10⁶ cells of which a few
    thousand are near a point: the transform of all of them was half of building a grid."""
    rows, columns = shape
    occupied = np.unique(cells[:, 1] * columns + cells[:, 0])
    r, c = np.divmod(occupied, columns)
    squared = np.full(rows * columns, _REACH_SQUARED + 1, dtype=np.uint8)
    for d2, dr, dc in _OFFSETS:
        rr, cc = r + dr, c + dc
        inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < columns)
        squared[rr[inside] * columns + cc[inside]] = d2
    near = np.flatnonzero(squared <= _REACH_SQUARED)
    distance = np.sqrt(squared[near].astype(np.float64))  # as the transform's: √ of an integer
    likelihood = np.zeros(rows * columns, dtype=np.uint8)
    likelihood[near] = np.rint(_QUANTUM * np.exp(-0.5 * distance**2)).astype(np.uint8)
    return likelihood.reshape(rows, columns)


class CorrelativeGrid:
    """A map as a likelihood grid: cell (r, c) holds exp(-d²/2σ²) at `origin + (c, r)·res`,
    d the distance to the nearest map point and σ one cell; with its pyramid of block maxima
    (`level`), computed on first use and kept."""

    def __init__(self, map_xy: NDArray[np.float64], resolution_m: float):
        map_xy = np.asarray(map_xy, dtype=np.float64).reshape(-1, 2)
        if len(map_xy) == 0:
            raise ValueError("a correlative grid needs at least one map point")
        border = _BORDER_CELLS * resolution_m
        lo = map_xy.min(axis=0) - border
        hi = map_xy.max(axis=0) + border
        shape = np.ceil((hi - lo) / resolution_m).astype(int) + 1
        cells = np.floor((map_xy - lo) / resolution_m + 0.5).astype(int)
        likelihood = _likelihood(cells, (int(shape[1]), int(shape[0])))
        self.origin = lo
        self.resolution_m = float(resolution_m)
        self._levels: list[NDArray[np.uint8]] = [likelihood]

    @property
    def shape(self) -> tuple[int, int]:
        return self._levels[0].shape  # type: ignore[return-value]

    @property
    def values(self) -> NDArray[np.float64]:
        """The fine grid's likelihoods in [0, 1]."""
        return self._levels[0] / _QUANTUM

    def level(self, h: int) -> NDArray[np.uint8]:
        """Level h: at (r, c) the maximum of the fine cells [r, r+2^h) x [c, c+2^h) (zero
        beyond the grid). Built from level h-1 by two shifted maxima (rows, then columns)."""
        while len(self._levels) <= h:
            previous = self._levels[-1]
            s = 1 << (len(self._levels) - 1)
            rows = previous.copy()
            rows[:-s] = np.maximum(previous[:-s], previous[s:])
            both = rows.copy()
            both[:, :-s] = np.maximum(rows[:, :-s], rows[:, s:])
            self._levels.append(both)
        return self._levels[h]

    def nbytes(self) -> int:
        return sum(level.nbytes for level in self._levels)


def _rotation_step(scan_xy: NDArray[np.float64], resolution_m: float) -> float:
    """The rotation that moves the scan's far points (90th percentile of range) by one cell:
    finer steps find nothing new at this resolution, coarser ones skip placements."""
    reach = float(np.percentile(np.hypot(scan_xy[:, 0], scan_xy[:, 1]), 90))
    return min(resolution_m / max(reach, resolution_m), math.radians(5.0))


class _Scorer:
    """Sums of a pyramid level over the scan's points, for many blocks at once."""

    def __init__(self, grid: CorrelativeGrid, rows: NDArray[np.int64], cols: NDArray[np.int64]):
        self.grid = grid
        self.rows = rows  # (rotations, points) cell row of each rotated point
        self.cols = cols
        self.evaluated = 0

    def __call__(
        self, h: int, rotation: NDArray[np.intp], dx: NDArray[np.int64], dy: NDArray[np.int64]
    ) -> NDArray[np.int64]:
        G = self.grid.level(h)
        R, C = G.shape
        flat = G.reshape(-1)
        out = np.empty(len(rotation), dtype=np.int64)
        for start in range(0, len(rotation), _CHUNK):
            part = slice(start, start + _CHUNK)
            # a point beyond the grid is clipped onto its edge: the border's zero on the far
            # sides; on the near sides the block maximum there, still an upper bound
            r = np.clip(self.rows[rotation[part]] + dy[part, None], 0, R - 1)
            c = np.clip(self.cols[rotation[part]] + dx[part, None], 0, C - 1)
            out[part] = flat[r * C + c].sum(axis=1, dtype=np.int64)
        self.evaluated += len(rotation)
        return out


def _children(
    rotation: NDArray[np.intp], dx: NDArray[np.int64], dy: NDArray[np.int64], half: int, W: int
) -> tuple[NDArray[np.intp], NDArray[np.int64], NDArray[np.int64]]:
    """The four sub-blocks of each block (its start plus 0 or `half` cells on each axis),
    those starting inside the window `[-W, W]` only."""
    ox = np.array([0, half, 0, half])
    oy = np.array([0, 0, half, half])
    rotation = np.repeat(rotation, 4)
    dx = (dx[:, None] + ox).reshape(-1)
    dy = (dy[:, None] + oy).reshape(-1)
    inside = (dx <= W) & (dy <= W)
    return rotation[inside], dx[inside], dy[inside]


def _descend(
    score: _Scorer, h: int, rotation: int, dx: int, dy: int, W: int
) -> tuple[int, int, int, int]:
    """Greedy descent from one block of level h to a single placement (the best sub-block at
    each level): a placement that exists, whose exact score bounds the search from below."""
    r = np.array([rotation])
    x, y = np.array([dx], dtype=np.int64), np.array([dy], dtype=np.int64)
    value = 0
    while h > 0:
        h -= 1
        r, x, y = _children(r, x, y, 1 << h, W)
        values = score(h, r, x, y)
        best = int(np.argmax(values))
        r, x, y, value = r[best : best + 1], x[best : best + 1], y[best : best + 1], values[best]
    if value == 0:
        value = int(score(0, r, x, y)[0])
    return int(value), int(r[0]), int(x[0]), int(y[0])


def _window(
    scan_xy: NDArray[np.float64],
    grid: CorrelativeGrid,
    prior: SE2,
    window_m: float,
    window_rad: float,
) -> tuple[int, NDArray[np.float64], _Scorer]:
    """The window in cells (±W each axis), its rotations (one cell at the far points apart)
    and the scorer of the scan's points rotated by each, cells relative to `prior`."""
    res = grid.resolution_m
    W = max(1, math.ceil(window_m / res))
    step = _rotation_step(scan_xy, res)
    J = math.ceil(max(window_rad, 0.0) / step)
    thetas = prior.theta + step * np.arange(-J, J + 1)
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    x = c * scan_xy[:, 0] - s * scan_xy[:, 1] + prior.x
    y = s * scan_xy[:, 0] + c * scan_xy[:, 1] + prior.y
    cols = np.floor((x - grid.origin[0]) / res + 0.5).astype(np.int64)
    rows = np.floor((y - grid.origin[1]) / res + 0.5).astype(np.int64)
    return W, thetas, _Scorer(grid, rows, cols)


def correlative_search(
    scan_xy: NDArray[np.float64],
    grid: CorrelativeGrid,
    prior: SE2,
    window_m: float,
    window_rad: float,
    peaks: int = 3,
    separation_m: float = 0.5,
    alias_ratio: float = 0.8,
) -> list[Placement]:
    """The best placement of `(P, 2)` scan points within `±window_m` (each axis) and
    `±window_rad` of `prior`, and up to `peaks - 1` others at least `separation_m` from every
    better one that score at least `alias_ratio` times the best; best first. Exact: every
    placement of the window (cells of the grid, rotations one cell at the far points apart)
    is bounded or scored.
    """
    scan_xy = np.asarray(scan_xy, dtype=np.float64).reshape(-1, 2)
    n = len(scan_xy)
    if n == 0:
        return []
    res = grid.resolution_m
    W, thetas, score = _window(scan_xy, grid, prior, window_m, window_rad)

    # the top level's blocks tile the window [-W, W]² for every rotation
    H = max(0, math.ceil(math.log2(2 * W + 1)))
    starts = np.arange(-W, W + 1, 1 << H, dtype=np.int64)
    rotation = np.repeat(np.arange(len(thetas)), len(starts) ** 2)
    dx = np.tile(np.repeat(starts, len(starts)), len(thetas))
    dy = np.tile(np.tile(starts, len(starts)), len(thetas))
    best = 0
    for h in range(H, -1, -1):
        bounds = score(h, rotation, dx, dy)
        top = int(np.argmax(bounds))
        if h > 0 and alias_ratio * bounds[top] > best:
            # a good placement early prunes most blocks: follow the most promising one down
            # (again whenever the best block could hold a much better one)
            value, *_ = _descend(score, h, int(rotation[top]), int(dx[top]), int(dy[top]), W)
            best = max(best, value)
        if h == 0:
            best = max(best, int(bounds[top]))
        keep = bounds >= alias_ratio * best
        rotation, dx, dy, bounds = rotation[keep], dx[keep], dy[keep], bounds[keep]
        if h > 0:
            rotation, dx, dy = _children(rotation, dx, dy, 1 << (h - 1), W)
    # the leaves: single placements with their exact scores, all within alias_ratio of the best
    inside = (dx >= -W) & (dy >= -W)
    rotation, dx, dy, bounds = rotation[inside], dx[inside], dy[inside], bounds[inside]
    order = np.argsort(-bounds, kind="stable")
    out: list[Placement] = []
    for index in order:
        px = prior.x + float(dx[index]) * res
        py = prior.y + float(dy[index]) * res
        if all(math.hypot(px - p.T.x, py - p.T.y) >= separation_m for p in out):
            placement = SE2(px, py, float(thetas[rotation[index]]))
            out.append(Placement(placement, float(bounds[index]) / (_QUANTUM * n)))
            if len(out) == peaks:
                break
    return out


def exhaustive_search(
    scan_xy: NDArray[np.float64],
    grid: CorrelativeGrid,
    prior: SE2,
    window_m: float,
    window_rad: float,
) -> Placement:
    """The best placement by scoring every one of the window (the reference the branch and
    bound must equal; slow, for tests and measurements)."""
    scan_xy = np.asarray(scan_xy, dtype=np.float64).reshape(-1, 2)
    res = grid.resolution_m
    W, thetas, score = _window(scan_xy, grid, prior, window_m, window_rad)
    offsets = np.arange(-W, W + 1, dtype=np.int64)
    rotation = np.repeat(np.arange(len(thetas)), len(offsets) ** 2)
    dx = np.tile(np.repeat(offsets, len(offsets)), len(thetas))
    dy = np.tile(np.tile(offsets, len(offsets)), len(thetas))
    values = score(0, rotation, dx, dy)
    best = int(np.argmax(values))
    T = SE2(
        prior.x + float(dx[best]) * res,
        prior.y + float(dy[best]) * res,
        float(thetas[rotation[best]]),
    )
    return Placement(T, float(values[best]) / (_QUANTUM * len(scan_xy)))


def score_placement(scan_xy: NDArray[np.float64], grid: CorrelativeGrid, T: SE2) -> float:
    """The score `correlative_search` gives the placement `T` of the scan (its points at
    the nearest fine cells; beyond the grid: zero)."""
    scan_xy = np.asarray(scan_xy, dtype=np.float64).reshape(-1, 2)
    if len(scan_xy) == 0:
        return 0.0
    moved = T @ scan_xy
    cells = np.floor((moved - grid.origin) / grid.resolution_m + 0.5).astype(np.int64)
    rows, cols = grid.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] >= 0) & (cells[:, 1] < rows)
    values = grid.level(0)[cells[inside, 1], cells[inside, 0]]
    return float(values.sum(dtype=np.int64)) / (_QUANTUM * len(scan_xy))
